"""Where the console's messages come from: a live link, a tlog replay, or memory (tests).

Every source has the same small interface, used only by :class:`~groundstation.worker.LinkWorker`:

* ``recv(timeout_s) -> Batch``: messages received by now with their receive times (s on
  the source's clock), waiting at most ``timeout_s`` when there are none;
* ``send(msg) -> bytes | None``: send one message, returning the frame as sent (for the
  tlog) or None when this source cannot send (a replay);
* ``now() -> float``: the source's clock (wall time live, the tlog's time in a replay);
* ``close()``.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from flightcore.errors import UsageError
from mavio.link import GCS_SYSID, Link, mavlink2
from mavio.tlog import read_tlog

from .replay_speed import MAX_SPEED, MIN_SPEED

GCS_COMPID = mavlink2.MAV_COMP_ID_MISSIONPLANNER  # 190
GCS_LINK_ID = 0  # the link id in the console's signatures (streams are also keyed by sysid, compid)


def sign_link(link: Link, key: bytes | None) -> None:
    """MAVLink 2 signing on ``link`` with ``key`` (None: leave it unsigned): every frame
    sent is signed, frames not signed with the key are dropped (RADIO_STATUS excepted, a
    radio modem cannot sign, and only from the link's own modem: a serial radio, or over UDP
    the peer that sends signed frames, :meth:`mavio.link.Link.restrict_unsigned_to_modem`)."""
    if key is not None:
        from mavio.signing import Signer

        link.enable_signing(Signer(key, GCS_LINK_ID))
        try:
            link.restrict_unsigned_to_modem()
        except ValueError:  # a UDP link parsed as one stream cannot tell its senders apart
            pass


@dataclass
class Batch:
    """Messages as (receive time s, message); ``reset``: forget what came before (a seek back)."""

    items: list = field(default_factory=list)
    reset: bool = False


class LinkSource:
    """A live :class:`mavio.link.Link` opened by the caller as (255, 190)."""

    live = True
    label = "link"

    def __init__(self, link: Link, clock=time.time):
        self.link = link
        self.clock = clock
        self.label = link.url

    def now(self) -> float:
        return self.clock()

    def recv(self, timeout_s: float) -> Batch:
        first = self.link.recv(timeout_s)
        if first is None:
            return Batch()
        t = self.clock()
        items = [(t, first)] + [(t, m) for m in self.link.drain(limit=5000)]
        return Batch(items)

    def send(self, msg) -> bytes | None:
        self.link.send(msg)
        return bytes(msg.get_msgbuf())

    def close(self) -> None:
        self.link.close()


class MemorySource:
    """An in-memory source for tests and benchmarks: ``push`` messages, read ``sent``.

    Pushed messages are taken as they are (pymavlink objects built by the test, with their
    source ids set by packing through a ``mavlink2.MAVLink`` of that id, see
    :func:`stamp`). The clock is the fixed time ``t`` (tests move it) unless ``clock`` is
    given (e.g. ``time.time`` to test rates)."""

    live = True

    def __init__(self, t0: float = 1_700_000_000.0, label: str = "memory", clock=None):
        self.t = t0
        self.label = label
        self._clock = clock
        self.sent: list = []
        self._queue: deque = deque()
        self._cv = threading.Condition()
        self._mav = mavlink2.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)

    def now(self) -> float:
        return self.t if self._clock is None else self._clock()

    def push(self, msg, t_s: float | None = None) -> None:
        with self._cv:
            self._queue.append((self.now() if t_s is None else t_s, msg))
            self._cv.notify()

    def push_many(self, items) -> None:
        with self._cv:
            self._queue.extend(items)
            self._cv.notify()

    def recv(self, timeout_s: float) -> Batch:
        with self._cv:
            if not self._queue and timeout_s > 0:
                self._cv.wait(timeout_s)
            items = list(self._queue)
            self._queue.clear()
        return Batch(items)

    def send(self, msg) -> bytes | None:
        frame = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        self.sent.append(msg)
        return frame

    def sent_of(self, kind: str) -> list:
        return [m for m in list(self.sent) if m.get_type() == kind]

    def close(self) -> None:
        pass


def stamp(msg, sysid: int, compid: int = 191, seq: int = 0):
    """``msg`` as received from (sysid, compid): packed and decoded again (float32 and all)."""
    enc = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    enc.seq = seq % 256
    frame = msg.pack(enc)
    dec = mavlink2.MAVLink(None)
    return dec.parse_char(frame)


END_GAP_LIMIT_S = 60.0  # a first or last record further than this from its one neighbour has a corrupted stamp


def _in_order(records: list) -> list:
    """``records`` with each timestamp clamped between its neighbours' (the previous one as
    clamped): a stamp corrupted in the file (a flipped byte: year 500 000) would otherwise hold
    every later record back for ever. The first and the last record have one neighbour: a
    stamp more than ``END_GAP_LIMIT_S`` from it takes the neighbour's. An ordered log whose
    ends follow their neighbours within that is unchanged."""
    n = len(records)
    if n > 1:
        records = list(records)
        (t0, m0), (t1, _) = records[0], records[1]
        if not t1 - END_GAP_LIMIT_S <= t0:
            records[0] = (t1, m0)
        (tp, _), (tl, ml) = records[-2], records[-1]
        if not tl <= tp + END_GAP_LIMIT_S:
            records[-1] = (tp, ml)
    out, prev_s = [], -math.inf
    for k, (t_s, msg) in enumerate(records):
        next_s = records[k + 1][0] if k + 1 < n else math.inf
        prev_s = max(prev_s, min(t_s, next_s))
        out.append((prev_s, msg))
    return out


class ReplaySource:
    """Plays a .tlog on its own time line: ``speed`` x real time, pause, seek.

    The replay clock starts at the first record's timestamp. ``recv`` returns every record
    stamped at or before the clock; seeking backwards returns everything from the start up
    to the new position with ``reset`` set, so the console rebuilds its state."""

    live = False

    def __init__(self, path: str | Path, speed: float = 1.0, wall=time.monotonic):
        self.path = Path(path)
        self.label = f"replay {self.path.name}"
        # BAD_DATA is not a record: the 8 bytes before it are no timestamp (any file that is
        # not a tlog yields only these, stamped centuries apart; the model skips them anyway)
        self.records = _in_order([(t, m) for t, m in read_tlog(self.path) if m.get_type() != "BAD_DATA"])
        if not self.records:
            raise UsageError(f"{self.path} holds no MAVLink records")
        self.t_start = self.records[0][0]
        self.t_end = self.records[-1][0]
        self.speed = float(speed)
        self.paused = False
        self._wall = wall
        self._anchor_wall = wall()
        self._anchor_pos = self.t_start
        self._cursor = 0
        self._reset = False
        self._lock = threading.Lock()

    # -- controls (any thread)
    def position(self) -> float:
        if self.paused:
            return self._anchor_pos
        return min(self.t_end, self._anchor_pos + (self._wall() - self._anchor_wall) * self.speed)

    def now(self) -> float:
        return self.position()

    def _reanchor(self, pos: float) -> None:
        self._anchor_pos = max(self.t_start, min(self.t_end, pos))
        self._anchor_wall = self._wall()

    def set_speed(self, speed: float) -> None:
        with self._lock:
            self._reanchor(self.position())
            self.speed = max(MIN_SPEED, min(MAX_SPEED, float(speed)))

    def toggle_pause(self) -> None:
        with self._lock:
            self._reanchor(self.position())
            self.paused = not self.paused

    def seek(self, delta_s: float) -> None:
        with self._lock:
            pos = self.position() + delta_s
            self._reanchor(pos)
            if delta_s < 0:
                self._cursor = 0
                self._reset = True

    @property
    def finished(self) -> bool:
        return self._cursor >= len(self.records) and self.position() >= self.t_end

    @property
    def elapsed_s(self) -> float:
        return self.position() - self.t_start

    @property
    def duration_s(self) -> float:
        return self.t_end - self.t_start

    # -- source interface
    def recv(self, timeout_s: float) -> Batch:
        with self._lock:
            pos = self.position()
            reset, self._reset = self._reset, False
            start = self._cursor
            end = start
            while end < len(self.records) and self.records[end][0] <= pos:
                end += 1
            self._cursor = end
            nxt = self.records[end][0] if end < len(self.records) else None
            speed, paused = self.speed, self.paused
        if end == start and not reset and timeout_s > 0:
            wait = timeout_s if (paused or nxt is None) else min(timeout_s, (nxt - pos) / speed)
            time.sleep(max(0.0, wait))
        return Batch(self.records[start:end], reset)

    def send(self, msg) -> bytes | None:
        return None  # a replay sends nothing

    def close(self) -> None:
        pass
