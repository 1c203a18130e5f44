"""StatusBar: source, simulated time, message count, radio, tlog and replay state in one line."""

from __future__ import annotations

from dataclasses import dataclass

from rich.text import Text
from textual.widgets import Static

from ..fleet import FleetModel


@dataclass(frozen=True)
class SourceState:
    """What the status bar says about the source (filled in by the app)."""

    label: str
    tlog: str | None = None
    replay_pos_s: float | None = None
    replay_len_s: float | None = None
    speed: float | None = None
    paused: bool = False
    ended: bool = False
    sig_dropped: int = 0  # frames the console's signing dropped as unsigned or signed with another key
    silent_s: float | None = None  # a live link with nothing heard yet: seconds since it was opened
    silent_limit_s: float = 5.0  # ... from how long that is said (NOTHING_HEARD_S; longer under --sitl)
    silent_hint: str = "does the bridge's --gcs-url send to this machine and port?"  # ... and what to check


NOTHING_HEARD_S = 5.0  # a --connect link silent this long from its start says what to check
SITL_NOTHING_HEARD_S = 30.0  # --sitl: the console's own stack starts first (the bridge's startup timeout)


def status_text(model: FleetModel, src: SourceState) -> Text:
    sim = "-" if model.sim_time_s is None else f"{model.sim_time_s:.1f}"
    t = Text()
    t.append(f" {src.label} ", style="bold reverse")
    if src.replay_pos_s is not None:
        state = "ENDED" if src.ended else ("PAUSED" if src.paused else f"x{src.speed:g}")
        t.append(f" {src.replay_pos_s:.1f}/{src.replay_len_s:.1f} s {state} ", style="bold yellow")
    t.append(f" sim {sim} s  msgs {model.messages}  vehicles {len(model.vehicles)}  leader {model.leader_sysid}")
    r = model.radio
    if r.t_s is not None:
        t.append(f"  radio rssi {r.rssi} rem {r.remrssi} txbuf {r.txbuf}% rxerr {r.rxerrors}")
    if src.sig_dropped:  # with no vehicle heard, the likely cause: --key is not the run's signing.key
        t.append(f"  {src.sig_dropped} frames dropped: not signed with the console's key", style="bold white on red")
    elif src.silent_s is not None and src.silent_s >= src.silent_limit_s:  # the wrong address or port, a firewall
        t.append(f"  nothing heard on {src.label} for {src.silent_s:.0f} s: {src.silent_hint}",
                 style="bold white on red")
    if src.tlog:
        t.append(f"  tlog {src.tlog}", style="dim")
    return t


class StatusBar(Static):
    DEFAULT_CSS = """
    StatusBar { height: 1; background: $panel; }
    """

    _shown: str | None = None

    def show(self, model: FleetModel, src: SourceState) -> None:
        text = status_text(model, src)
        if text.markup != self._shown:  # one line: no layout needed
            self._shown = text.markup
            self.update(text, layout=False)
