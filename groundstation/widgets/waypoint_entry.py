"""WaypointEntry: CM reference x, y (paper frame, m) and optional altitude; posts Submitted."""

from __future__ import annotations

import math
from dataclasses import dataclass

from textual import on
from textual.app import ComposeResult
from textual.containers import Horizontal
from textual.message import Message
from textual.widgets import Button, Input, Label


FLOAT32_MAX = 3.4028234663852886e38  # a MAVLink float field: a larger value cannot be packed


def parse_float(text: str, name: str) -> float:
    """A finite number that a MAVLink float can carry from ``text``; ValueError naming ``name`` otherwise."""
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"{name} {text!r} is not a number") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} {text!r} must be finite")
    if abs(v) > FLOAT32_MAX:
        raise ValueError(f"{name} {text!r} is too large for a MAVLink float (|{name}| <= {FLOAT32_MAX:.3g})")
    return v


class WaypointEntry(Horizontal):
    DEFAULT_CSS = """
    WaypointEntry { height: 1; width: auto; }
    WaypointEntry Label { padding: 0 1 0 0; }
    WaypointEntry Input { width: 6; margin-right: 1; }
    WaypointEntry Button { min-width: 4; }
    """

    @dataclass
    class Submitted(Message):
        """CM waypoint (x north, y east) m, altitude m up or None to keep the current one."""

        x_m: float
        y_m: float
        altitude_m: float | None

    @dataclass
    class Invalid(Message):
        error: str

    def compose(self) -> ComposeResult:
        yield Label("CM x")
        yield Input("", compact=True, id="wp-x")
        yield Label("y")
        yield Input("", compact=True, id="wp-y")
        yield Label("alt")
        yield Input("", placeholder="keep", compact=True, id="wp-alt")
        yield Button("Go", compact=True, id="wp-go")

    @on(Button.Pressed, "#wp-go")
    @on(Input.Submitted)
    def _submit(self, event) -> None:
        event.stop()
        try:
            x = parse_float(self.query_one("#wp-x", Input).value, "x")
            y = parse_float(self.query_one("#wp-y", Input).value, "y")
            alt_text = self.query_one("#wp-alt", Input).value
            alt = parse_float(alt_text, "altitude") if alt_text.strip() else None
            if alt is not None and alt <= 0:
                raise ValueError(f"altitude {alt:g} must be positive (metres above ground)")
        except ValueError as exc:
            self.post_message(self.Invalid(str(exc)))
            return
        self.post_message(self.Submitted(x, y, alt))
