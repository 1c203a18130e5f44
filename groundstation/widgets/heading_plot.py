"""HeadingPlot: the heading (rad) of the leader and of each follower against simulated time."""

from __future__ import annotations

import time

from textual_plotext import PlotextPlot

from ..fleet import Series
from .error_plot import finite_pairs

MAX_LINES = 8  # more vehicles than this: the leader and the first followers


class HeadingPlot(PlotextPlot):
    min_redraw_s = 1.0  # plotext is slow (tens of ms a frame): a plot redraws at most 1 Hz

    DEFAULT_CSS = """
    HeadingPlot { height: 1fr; }
    """

    def __init__(self, **kw):
        super().__init__(**kw)
        self._drawn: tuple | None = None
        self._drawn_at = -1e9

    def on_mount(self) -> None:
        super().on_mount()
        self.show(None, 1)

    def show(self, series: Series | None, leader: int) -> None:
        key = None if series is None or not len(series) else (len(series), series.t[-1], leader)
        if series is not None and self._drawn is not None and (
                key == self._drawn or time.monotonic() - self._drawn_at < self.min_redraw_s):
            return
        self._drawn, self._drawn_at = key, time.monotonic()
        p = self.plt
        p.clear_data()
        p.title("heading (rad) vs sim s")
        if series is not None and len(series):
            t = list(series.t)
            order = sorted(series.heading, key=lambda s: (s != leader, s))[:MAX_LINES]
            for sysid in order:
                tt, yy = finite_pairs(t, series.heading[sysid])
                if tt:
                    p.plot(tt, yy, label=f"{'L' if sysid == leader else 'F'}{sysid}", marker="braille")
        self.refresh()
