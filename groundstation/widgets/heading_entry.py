"""HeadingEntry: the leader's absolute heading reference in degrees; posts Submitted (rad)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from textual import on
from textual.app import ComposeResult
from textual.containers import Horizontal
from textual.message import Message
from textual.widgets import Button, Input, Label

from .waypoint_entry import WaypointEntry, parse_float

MAX_HEADING_DEG = 360.0  # beyond a turn a typed heading is a slip (1e30 deg wraps to noise)


class HeadingEntry(Horizontal):
    DEFAULT_CSS = """
    HeadingEntry { height: 1; width: auto; margin-left: 1; }
    HeadingEntry Label { padding: 0 1 0 0; }
    HeadingEntry Input { width: 6; margin-right: 1; }
    HeadingEntry Button { min-width: 4; }
    """

    @dataclass
    class Submitted(Message):
        yaw_rad: float

    Invalid = WaypointEntry.Invalid

    def compose(self) -> ComposeResult:
        yield Label("heading")
        yield Input("", placeholder="deg", compact=True, id="hd-deg")
        yield Button("Set", compact=True, id="hd-set")

    @on(Button.Pressed, "#hd-set")
    @on(Input.Submitted)
    def _submit(self, event) -> None:
        event.stop()
        try:
            text = self.query_one("#hd-deg", Input).value
            deg = parse_float(text, "heading")
            if abs(deg) > MAX_HEADING_DEG:
                raise ValueError(f"heading {text.strip()!r} deg is beyond a turn: give -{MAX_HEADING_DEG:g} .. "
                                 f"{MAX_HEADING_DEG:g} degrees")
        except ValueError as exc:
            self.post_message(self.Invalid(str(exc)))
            return
        self.post_message(self.Submitted(math.radians(deg)))
