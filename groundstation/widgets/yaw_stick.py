"""YawStick: shows the virtual R/C yaw stick and the heading rate it commands."""

from __future__ import annotations

from rich.text import Text
from textual.widgets import Static

BAR_HALF = 8


def stick_text(r: float, rate_radps: float, leader: int) -> Text:
    """``yaw [####|    ] r=-0.50 -> -0.250 rad/s, leader 1`` for stick ``r`` in [-1, 1]."""
    k = int(round(abs(r) * BAR_HALF))
    left = " " * (BAR_HALF - k) + "#" * k if r < 0 else " " * BAR_HALF
    right = "#" * k + " " * (BAR_HALF - k) if r > 0 else " " * BAR_HALF
    t = Text("yaw [")
    t.append(left, style="bold yellow")
    t.append("|")
    t.append(right, style="bold yellow")
    t.append(f"] r={r:+.2f} -> {r * rate_radps:+.3f} rad/s, leader {leader}")
    return t


class YawStick(Static):
    DEFAULT_CSS = """
    YawStick { height: 1; }
    """

    _shown: tuple | None = None

    def show(self, r: float, rate_radps: float, leader: int) -> None:
        key = (r, rate_radps, leader)
        if key != self._shown:
            self._shown = key
            self.update(stick_text(r, rate_radps, leader), layout=False)
