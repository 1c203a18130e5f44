"""argparse value types shared by the command-line apps: convert, check, name the bad value.

``checked(convert, ok, not_a, bad)`` makes a ``type=`` callable: ``convert(text)`` (a
``ValueError`` gives the message ``not_a``), then ``ok(value)`` (False gives ``bad``). The
messages are format strings with ``{text}`` (what the user typed) and ``{v}`` (the
converted value), so every flag's error names the value that was refused.
"""

from __future__ import annotations

import argparse
import math
from typing import Any, Callable

from .loop import MAX_CPU_LATENCY_US, MAX_SPIN_S, cpu_latency_ok, spin_window_ok


def checked(convert: Callable[[str], Any], ok: Callable[[Any], bool], not_a: str, bad: str):
    """An argparse ``type=`` converting with ``convert`` and accepting what ``ok`` accepts."""

    def parse(text: str):
        try:
            v = convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(not_a.format(text=text)) from None
        if not ok(v):
            raise argparse.ArgumentTypeError(bad.format(text=text, v=v))
        return v

    return parse


def positive_number(kind: str):
    """A finite float > 0, e.g. ``positive_number("seconds")``."""
    return checked(float, lambda v: v > 0 and math.isfinite(v), f"{{text!r}} is not a number of {kind}",
                   f"{{text!r}} must be a positive number of {kind}")


# --spin-wait of the bridge, the launcher and the companion (mavio.loop.spin_window_ok)
spin_seconds = checked(float, spin_window_ok, "{text!r} is not a number of seconds",
                       f"{{text!r}} must be in [0, {MAX_SPIN_S:g}] seconds")

# --cpu-latency of the bridge, the launcher and the companion (mavio.loop.CpuLatencyRequest)
cpu_latency_us = checked(int, cpu_latency_ok, "{text!r} is not a whole number of microseconds",
                         f"{{text!r}} must be in [0, {MAX_CPU_LATENCY_US}] microseconds")
