"""SeriesPlot: base of the live plots, redrawing at most once per ``min_redraw_s``."""

from __future__ import annotations

import math
import time

from textual_plotext import PlotextPlot


def finite_pairs(t, y) -> tuple[list[float], list[float]]:
    """(t, y) with the NaN samples dropped (plotext draws NaN as garbage)."""
    pairs = [(a, b) for a, b in zip(t, y) if b is not None and math.isfinite(b)]
    return [p[0] for p in pairs], [p[1] for p in pairs]


class SeriesPlot(PlotextPlot):
    """A plotext plot of a time series that skips unchanged or too-frequent redraws."""

    min_redraw_s = 1.0  # plotext is slow (tens of ms a frame): a plot redraws at most 1 Hz

    def __init__(self, **kw):
        super().__init__(**kw)
        self._drawn: tuple | None = None
        self._drawn_at = -1e9

    def should_redraw(self, key, has_series: bool) -> bool:
        """False when ``key`` (what would be drawn) is unchanged or the last redraw is too
        recent; otherwise records the redraw and returns True."""
        if has_series and self._drawn is not None and (
                key == self._drawn or time.monotonic() - self._drawn_at < self.min_redraw_s):
            return False
        self._drawn, self._drawn_at = key, time.monotonic()
        return True
