"""MapView: top-down character map, north up, east right (paper frame x, y).

Vehicles are drawn as their sysid (1-9, then a-z, then #), desired slots (each vehicle's
POSITION_TARGET) as ``o``, the CM reference as ``+``, the fleet's CM as ``x`` and the
geofence's boundary (the scenario's ``[geofence]``, when it is on) as red ``:``. One
column is half as many metres as one row so the map is not stretched (a terminal cell is
about twice as tall as it is wide).
"""

from __future__ import annotations

import math

from rich.text import Text
from textual.widget import Widget

from ..fleet import FleetModel

MIN_SPAN_M = 2.0
MARGIN = 0.15
ROW_TO_COL = 2.0  # columns per row for the same distance
LEGEND = "digits: vehicles  o: slots  +: CM ref  x: CM"
LEGEND_FENCE = "digits: vehicles  o: slots  +: ref  x: CM  :: fence"


def glyph(sysid: int) -> str:
    if 1 <= sysid <= 9:
        return str(sysid)
    if 10 <= sysid <= 35:
        return chr(ord("a") + sysid - 10)
    return "#"


def render_map(model: FleetModel, width: int, height: int, now_s: float, stale_s: float = 2.0) -> Text:
    """The map as ``height`` lines of ``width`` characters (plus a scale line at the bottom)."""
    rows, cols = max(1, height - 1), max(1, width)
    marks: list[tuple[float, float, str, str]] = []  # x north, y east, char, style
    for v in model.sorted_vehicles():
        if v.target is not None:
            marks.append((v.target[0], v.target[1], "o", "dim"))
    ref = model.cm_reference()
    if ref is not None:
        marks.append((ref[0], ref[1], "+", "bold yellow"))
    cm = model.centre_of_mass()
    if cm is not None:
        marks.append((cm[0], cm[1], "x", "magenta"))
    for v in model.sorted_vehicles():
        if v.position is not None:
            stale = model.is_stale(v.sysid, now_s, stale_s)
            style = "bold red" if stale or v.failsafe else ("bold cyan" if v.role == "leader" else "bold green")
            marks.append((v.position[0], v.position[1], glyph(v.sysid), style))
    if not marks:
        return Text("\n".join([" " * cols] * (rows // 2) + ["no positions yet".center(cols)]))
    fence = list(model.fence_xy or ())
    xs, ys = [m[0] for m in marks] + [f[0] for f in fence], [m[1] for m in marks] + [f[1] for f in fence]
    xc, yc = (max(xs) + min(xs)) / 2, (max(ys) + min(ys)) / 2
    span_x = max(max(xs) - min(xs), MIN_SPAN_M) * (1 + 2 * MARGIN)
    span_y = max(max(ys) - min(ys), MIN_SPAN_M) * (1 + 2 * MARGIN)
    m_per_row = max(span_x / rows, span_y / (cols / ROW_TO_COL))
    m_per_col = m_per_row / ROW_TO_COL
    grid = [[(" ", "")] * cols for _ in range(rows)]
    edge: list[tuple[float, float, str, str]] = []
    for k, (x1, y1) in enumerate(fence):  # the boundary, a mark every half cell, under the rest
        x2, y2 = fence[(k + 1) % len(fence)]
        steps = max(1, int(2 * max(abs(x2 - x1) / m_per_row, abs(y2 - y1) / m_per_col)))
        edge += [(x1 + (x2 - x1) * j / steps, y1 + (y2 - y1) * j / steps, ":", "red") for j in range(steps)]
    for x, y, ch, style in edge + marks:
        r = int(math.floor(rows / 2 - (x - xc) / m_per_row))
        c = int(math.floor(cols / 2 + (y - yc) / m_per_col))
        if 0 <= r < rows and 0 <= c < cols:
            grid[r][c] = (ch, style)
    out = Text()
    for r, line in enumerate(grid):
        for ch, style in line:
            out.append(ch, style=style or None)
        out.append("\n")
    out.append(f"N up, E right; 1 row = {m_per_row:.2f} m; centre ({xc:+.1f}, {yc:+.1f})"[:cols], style="dim")
    return out


class MapView(Widget):
    """The map; call :meth:`show` with the model to redraw."""

    DEFAULT_CSS = """
    MapView { height: 1fr; border: round $primary; }
    """

    def __init__(self, stale_s: float = 2.0, **kw):
        super().__init__(**kw)
        self.stale_s = stale_s
        self._model: FleetModel | None = None
        self._now = 0.0

    def on_mount(self) -> None:
        self.border_title = "map"
        self.border_subtitle = LEGEND

    def show(self, model: FleetModel, now_s: float) -> None:
        stale = tuple(model.is_stale(s, now_s, self.stale_s) for s in sorted(model.vehicles))
        key = (id(model), model.revision, stale)
        self._model, self._now = model, now_s
        legend = LEGEND_FENCE if model.fence_xy else LEGEND
        if self.border_subtitle != legend:
            self.border_subtitle = legend
        if key != getattr(self, "_shown", None):
            self._shown = key
            self.refresh()

    def render(self) -> Text:
        if self._model is None:
            return Text("")
        return render_map(self._model, self.content_size.width, self.content_size.height, self._now, self.stale_s)
