"""argparse value types shared by the command-line apps: convert, check, name the bad value.

``checked(convert, ok, not_a, bad)`` makes a ``type=`` callable: ``convert(text)`` (a
``ValueError`` gives the message ``not_a``), then ``ok(value)`` (False gives ``bad``). The
messages are format strings with ``{text}`` (what the user typed) and ``{v}`` (the
converted value), so every flag's error names the value that was refused.
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
from pathlib import Path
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


# ------------------------------------------------------------------ ports and seeds

MAX_PORT = 65535
MAX_SEED = 2**63 - 1  # numpy's generators take any whole number >= 0; the run records keep 64-bit ints

# a UDP/TCP port: --base-port, --radio-base-port (the fleet's block above it is checked once N is known)
port_number = checked(int, lambda v: 0 < v <= MAX_PORT, "{text!r} is not a whole port number",
                      f"{{text!r}} must be a port in 1..{MAX_PORT}")

# --seed of batch, serve, radio and up: sim.seed's range
seed_number = checked(int, lambda v: 0 <= v <= MAX_SEED, "{text!r} is not a whole number",
                      "{text!r} must be a whole number in 0..2**63-1")


# ------------------------------------------------------------------ output paths

def _nearest_existing(path: Path) -> Path:
    """``path`` or its nearest ancestor that exists (``.`` for a relative path with none)."""
    p = path
    while not os.path.lexists(p):
        parent = p.parent
        if parent == p:
            break
        p = parent
    return p


def _probe_creatable(text: str, path: Path) -> None:
    """Refuse (ArgumentTypeError naming ``text``) unless directories can be made at ``path``:
    its nearest existing ancestor is a directory we can create a directory in (tried with a
    temporary one, removed at once: root passes every permission check but /proc, a
    read-only mount or a full quota still refuse)."""
    base = _nearest_existing(path)
    if not base.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r}: {str(base)!r} is not a directory")
    try:
        probe = tempfile.mkdtemp(prefix=".probe-", dir=base)
    except OSError as exc:
        raise argparse.ArgumentTypeError(f"{text!r}: cannot write in {str(base)!r} "
                                         f"({exc.strerror or exc})") from None
    os.rmdir(probe)


def output_dir(text: str) -> str:
    """An argparse ``type=`` for an output directory: one that exists (as a directory) or can
    be created, checked when the flags are parsed (nothing is created then). Returns ``text``."""
    if not text:
        raise argparse.ArgumentTypeError("an empty path is not a directory")
    path = Path(text)
    if os.path.lexists(path) and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} exists and is not a directory")
    _probe_creatable(text, path)
    return text


def output_file(text: str) -> str:
    """An argparse ``type=`` for a file to write: not a directory, in a directory that exists
    or can be created; an existing file must be writable (it is replaced). Nothing is created
    or truncated when the flags are parsed. Returns ``text``."""
    if not text:
        raise argparse.ArgumentTypeError("an empty path is not a file")
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a directory, not a file")
    if os.path.lexists(path):
        try:
            with open(path, "ab"):
                pass
        except OSError as exc:
            raise argparse.ArgumentTypeError(f"{text!r}: cannot write it ({exc.strerror or exc})") from None
        return text
    _probe_creatable(text, path.parent)
    return text


def output_file_or_stdout(text: str) -> str:
    """:func:`output_file`, or ``-`` for standard output."""
    return text if text == "-" else output_file(text)


def not_a_directory(kind: str):
    """An argparse ``type=`` refusing an existing directory where a ``kind`` (a scenario, a
    tlog) is named, e.g. ``not_a_directory("scenario (a built-in name or a .toml file)")``."""

    def parse(text: str) -> str:
        if text and os.path.isdir(text):
            raise argparse.ArgumentTypeError(f"{text!r} is a directory, not a {kind}")
        return text

    return parse


def scenario_ref(text: str) -> str:
    """A ``--scenario``: a built-in name (whatever the working directory holds of that
    name), else not a directory (the scenario loader names a missing file)."""
    from flightcore.scenario import builtin_names

    if text in builtin_names():
        return text
    return _not_a_scenario_dir(text)


_not_a_scenario_dir = not_a_directory("scenario (a built-in name or a .toml file)")
