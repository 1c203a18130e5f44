"""ErrorPlot: coordination error and CM error (m) against simulated time (textual-plotext)."""

from __future__ import annotations

from ..fleet import Series
from .series_plot import SeriesPlot, finite_pairs


class ErrorPlot(SeriesPlot):
    DEFAULT_CSS = """
    ErrorPlot { height: 1fr; }
    """

    def on_mount(self) -> None:
        super().on_mount()
        self.show(None)

    def show(self, series: Series | None) -> None:
        key = None if series is None or not len(series) else (len(series), series.t[-1])
        if not self.should_redraw(key, series is not None):
            return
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
