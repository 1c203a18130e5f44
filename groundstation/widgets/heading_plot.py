"""HeadingPlot: the heading (rad) of the leader and of each follower against simulated time."""

from __future__ import annotations

from ..fleet import Series
from .series_plot import SeriesPlot, finite_pairs

MAX_LINES = 8  # more vehicles than this: the leader and the first followers


class HeadingPlot(SeriesPlot):
    DEFAULT_CSS = """
    HeadingPlot { height: 1fr; }
    """

    def on_mount(self) -> None:
        super().on_mount()
        self.show(None, 1)

    def show(self, series: Series | None, leader: int) -> None:
        key = None if series is None or not len(series) else (len(series), series.t[-1], leader)
        if not self.should_redraw(key, series is not None):
            return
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
