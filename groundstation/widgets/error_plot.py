"""ErrorPlot: coordination error and CM error (m) against simulated time (textual-plotext)."""

from __future__ import annotations

import math

import time

from textual_plotext import PlotextPlot

from ..fleet import Series


def finite_pairs(t, y) -> tuple[list[float], list[float]]:
    """(t, y) with the NaN samples dropped (plotext draws NaN as garbage)."""
    pairs = [(a, b) for a, b in zip(t, y) if b is not None and math.isfinite(b)]
    return [p[0] for p in pairs], [p[1] for p in pairs]


class ErrorPlot(PlotextPlot):
    min_redraw_s = 1.0  # plotext is slow (tens of ms a frame): a plot redraws at most 1 Hz

    DEFAULT_CSS = """
    ErrorPlot { height: 1fr; }
    """

    def __init__(self, **kw):
        super().__init__(**kw)
        self._drawn: tuple | None = None
        self._drawn_at = -1e9

    def on_mount(self) -> None:
        super().on_mount()
        self.show(None)

    def show(self, series: Series | None) -> None:
        key = None if series is None or not len(series) else (len(series), series.t[-1])
        if series is not None and self._drawn is not None and (
                key == self._drawn or time.monotonic() - self._drawn_at < self.min_redraw_s):
            return
        self._drawn, self._drawn_at = key, time.monotonic()
        p = self.plt
        p.clear_data()
        p.title("errors (m) vs sim s")
        if series is not None and len(series):
            t = list(series.t)
            for y, label in ((series.coordination_m, "coordination"), (series.cm_error_m, "CM")):
                tt, yy = finite_pairs(t, y)
                if tt:
                    p.plot(tt, yy, label=label, marker="braille")
        self.refresh()
