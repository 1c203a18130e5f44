"""FleetTable: one row per vehicle; a vehicle unheard for more than ``stale_s`` turns red; a
vehicle flying another formation configuration than the fleet's majority has its ``config``
cell marked; a sysid two sources send as shows ``DUP ID`` in red; the battery cell (percent
/ volts, from the vehicle's SYS_STATUS) is yellow at its low threshold and red at its
critical one (docs/groundstation.md). The border's subtitle shows the wind the simulator
applies, when it reports one (WIND_COV,
:meth:`groundstation.fleet.FleetModel.wind_summary`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from rich.text import Text
from textual.message import Message
from textual.widgets import DataTable

from flightcore import fleetconfig

from ..fleet import FleetModel, Vehicle

COLUMNS = (("sysid", "sys"), ("role", "role"), ("mode", "armed/mode"), ("x", "x m"), ("y", "y m"),
           ("alt", "alt m"), ("hdg", "hdg\N{DEGREE SIGN}"), ("tilt", "tilt\N{DEGREE SIGN}"), ("link", "link%"),
           ("age", "age s"), ("fs", "failsafe"), ("drops", "drop"), ("config", "config"), ("batt", "batt %/V"))
COLUMN_WIDTHS = {"sysid": 3, "role": 8, "mode": 12, "x": 6, "y": 6, "alt": 6, "hdg": 6, "tilt": 5, "link": 5,
                 "age": 5, "fs": 8, "drops": 4, "config": 8,
                 "batt": 8}  # 118 characters with the cell padding: the fleet panel at 120 columns
ARMED_BY_MODE = {"DISARMED": False, "ARMED": True, "FLYING": True, "LANDING": True}  # what each flight state implies
BATTERY_STYLES = {1: "bold yellow", 2: "bold white on red"}  # low, critical
STALE_STYLE = "bold red"
ODD_STYLE = "bold white on magenta"
DUPLICATE_STYLE = "bold white on red"


def _num(v: float | None, fmt: str = "{:+.2f}") -> str:
    return "-" if v is None or not math.isfinite(v) else fmt.format(v)


def _config(v: Vehicle) -> str:
    """``v1 #800a``: version and the first 4 hex digits of the hash (the STATUSTEXTs give 8);
    ``v0 !0678`` when it is not the fleet's majority configuration."""
    if v.config is None:
        return "-"
    return f"v{v.config[0]} {'!' if v.odd else '#'}{fleetconfig.hash_text(v.config[1])[:4]}"


def _battery(v: Vehicle) -> str:
    """``78/11.9``: percent remaining / volts; ``-`` unknown."""
    if v.battery_pct is None and v.battery_v is None:
        return "-"
    pct = "-" if v.battery_pct is None else str(v.battery_pct)
    volts = "-" if v.battery_v is None else f"{v.battery_v:.1f}"
    return f"{pct}/{volts}"


def row_cells(model: FleetModel, v: Vehicle, now_s: float, stale_s: float) -> list[Text]:
    """The row of ``v`` as styled cells, in the order of :data:`COLUMNS`."""
    stale = model.is_stale(v.sysid, now_s, stale_s)
    pos = v.position or (None, None, None)
    armed = "-" if v.armed is None else ("ARMED" if v.armed else "safe")
    q = model.link_quality(v.sysid)
    mode = f"{armed}/{v.mode}"
    if len(mode) > COLUMN_WIDTHS["mode"] and ARMED_BY_MODE.get(v.mode) == v.armed:
        mode = v.mode  # "safe/DISARMED", "ARMED/LANDING" would be cut; the state says the flag
    values = [str(v.sysid), v.role, mode, _num(pos[0]), _num(pos[1]), _num(pos[2]),
              _num(None if v.heading is None else math.degrees(v.heading), "{:+.1f}"),
              _num(None if v.tilt is None else math.degrees(v.tilt), "{:.1f}"),
              "-" if q is None else f"{100 * q:.0f}", f"{model.age_s(v.sysid, now_s):.1f}",
              "FAILSAFE" if v.failsafe else "ok",
              "-" if v.drops is None else str(v.drops),
              _config(v), _battery(v)]
    base = STALE_STYLE if stale else ("bold" if v.role == "leader" else "")
    if v.duplicate:
        values[1] = "DUP ID"  # two sources claim this sysid (the event log names them)
    cells = [Text(s, style=base) for s in values]
    if v.duplicate:
        cells[0], cells[1] = Text(values[0], style=DUPLICATE_STYLE), Text(values[1], style=DUPLICATE_STYLE)
    if v.failsafe:
        cells[-4] = Text("FAILSAFE", style="bold white on red")
    if v.drops:
        cells[-3] = Text(str(v.drops), style="bold yellow")
    if v.odd:
        cells[-2] = Text(values[-2], style=ODD_STYLE)
    batt = model.battery_level(v)
    if batt:
        cells[-1] = Text(values[-1], style=BATTERY_STYLES[batt])
    return cells


class FleetTable(DataTable):
    """The fleet, one row per sysid; the cursor row is the vehicle per-vehicle keys act on."""

    DEFAULT_CSS = """
    FleetTable { height: 1fr; }
    """

    @dataclass
    class VehicleSelected(Message):
        sysid: int

    def __init__(self, stale_s: float = 2.0, **kw):
        super().__init__(cursor_type="row", zebra_stripes=False, **kw)
        self.stale_s = stale_s
        self._shown: dict[int, list[str]] = {}

    def on_mount(self) -> None:
        for key, label in COLUMNS:
            # fixed widths: a column is otherwise as wide as its label and "+10.25",
            # "follower" or "ARMED/FLYING" would be cut
            self.add_column(label, key=key, width=max(len(label), COLUMN_WIDTHS.get(key, 7)))
        self.border_title = "fleet"

    def show(self, model: FleetModel, now_s: float) -> None:
        """Add rows for new vehicles and update the cells that changed; the wind line."""
        wind = model.wind_summary(now_s) or ""
        if self.border_subtitle != wind:
            self.border_subtitle = wind
        if not model.vehicles and self._shown:
            self.clear()
            self._shown.clear()
        for v in model.sorted_vehicles():
            cells = row_cells(model, v, now_s, self.stale_s)
            sig = [f"{c.plain}|{c.style}" for c in cells]
            key = str(v.sysid)
            if v.sysid not in self._shown:
                self.add_row(*cells, key=key)
                if len(self._shown) == 0:
                    self.post_message(self.VehicleSelected(v.sysid))
            else:
                old = self._shown[v.sysid]
                for (col, _), c, s_new, s_old in zip(COLUMNS, cells, sig, old):
                    if s_new != s_old:
                        self.update_cell(key, col, c)
            self._shown[v.sysid] = sig

    def on_data_table_row_highlighted(self, event: DataTable.RowHighlighted) -> None:
        if event.row_key is not None and event.row_key.value is not None:
            self.post_message(self.VehicleSelected(int(event.row_key.value)))
