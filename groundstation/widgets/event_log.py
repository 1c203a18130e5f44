"""EventLog: STATUSTEXT, COMMAND_ACK and the console's own actions, newest at the bottom."""

from __future__ import annotations

from rich.text import Text
from textual.widgets import RichLog

from mavio.link import GCS_SYSID, mavlink2 as mav

from ..fleet import SEVERITY_NAMES, Event, FleetModel


def event_text(ev: Event, t0_s: float) -> Text:
    """``+12.3s  veh 2  WARNING  TOPO_KIND refused: ...`` (time since the first message)."""
    who = "gcs  " if ev.sysid == GCS_SYSID else f"veh {ev.sysid}"
    sev = SEVERITY_NAMES.get(ev.severity, str(ev.severity))
    style = ("bold red" if ev.severity <= mav.MAV_SEVERITY_ERROR else
             "yellow" if ev.severity == mav.MAV_SEVERITY_WARNING else
             "cyan" if ev.sysid == GCS_SYSID else "")
    t = Text(f"{ev.t_s - t0_s:+8.1f}s {who} {sev:<8} ", style="dim")
    t.append(ev.text, style=style or None)
    return t


class EventLog(RichLog):
    DEFAULT_CSS = """
    EventLog { height: 1fr; border: round $primary; }
    """

    def __init__(self, **kw):
        # min_width=1: wrap at the panel's width (RichLog's default 78 is wider than the panel,
        # whose right edge then cut the middle of every long event)
        super().__init__(max_lines=1000, wrap=True, min_width=1, markup=False, highlight=False, **kw)
        self._seen = 0
        self._epoch = None

    def on_mount(self) -> None:
        self.border_title = "events"

    def show(self, model: FleetModel) -> None:
        if model.epoch != self._epoch:
            self.clear()
            self._epoch, self._seen = model.epoch, 0
        new = model.new_events(self._seen)
        self._seen = model.events_total
        t0 = model.t0_s if model.t0_s is not None else 0.0
        for ev in new:
            self.write(event_text(ev, t0))
