"""Telemetry logs (.tlog): each record is an 8-byte big-endian microsecond UNIX timestamp
followed by one raw MAVLink frame, as MAVProxy, QGroundControl and pymavlink's
``mavlogdump.py`` write and read them.
"""

from __future__ import annotations

import struct
import time
from pathlib import Path


class TlogWriter:
    """Append frames to a .tlog, flushing at least every ``flush_s`` seconds.

    ``clock`` returns the timestamp to stamp (s since the UNIX epoch); by default the wall
    clock. A lockstep run may pass a simulated clock anchored at its start time.

    A crash of the writing process loses at most the last ``flush_s`` of records (what
    was flushed is in the kernel's hands). A write error (a full disk: ENOSPC) never
    raises: it is counted in ``errors``, and ``on_error(text)`` is called once with a
    message naming the file and the error (again when writes recover and fail anew).
    """

    def __init__(self, path: str | Path, flush_s: float = 1.0, clock=time.time, on_error=None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "ab", buffering=64 * 1024)
        self._flush_s = flush_s
        self._last_flush = time.monotonic()
        self._clock = clock
        self.on_error = on_error
        self.records = 0
        self.errors = 0
        self.last_error: str | None = None
        self._failing = False

    def _failed(self, exc: OSError) -> None:
        self.errors += 1
        self.last_error = f"{self.path}: write failed: {exc.strerror or exc}"
        if not self._failing:
            self._failing = True
            if self.on_error is not None:
                self.on_error(f"{self.last_error}; the flight goes on, the log is incomplete")

    def write(self, frame: bytes, t_s: float | None = None) -> None:
        stamp = int((self._clock() if t_s is None else t_s) * 1e6)
        try:
            self._fh.write(struct.pack(">Q", stamp) + bytes(frame))
            self.records += 1
        except OSError as exc:
            self._failed(exc)  # e.g. a full disk: count, warn once, keep flying
        self.maybe_flush()

    def maybe_flush(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= self._flush_s:
            self.flush()

    def flush(self) -> None:
        try:
            self._fh.flush()
            self._failing = False
        except OSError as exc:
            self._failed(exc)
        self._last_flush = time.monotonic()

    def close(self) -> None:
        try:
            self._fh.flush()
        except OSError as exc:
            self._failed(exc)
        try:
            self._fh.close()
        except OSError as exc:
            self._failed(exc)


def read_tlog(path: str | Path):
    """Yield (timestamp_s, frame bytes) from a .tlog, using pymavlink to find frame ends."""
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(path), dialect="common")
    while True:
        m = log.recv_match()
        if m is None:
            break
        yield getattr(m, "_timestamp", 0.0), m
