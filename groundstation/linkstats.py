"""Link quality from MAVLink 2 sequence numbers, per (sysid, compid) stream.

Every sender numbers its frames 0..255 and wraps; a receiver that sees ``seq`` after
``last`` infers ``(seq - last - 1) mod 256`` frames lost in between. A forward jump of more
than ``REORDER_LIMIT`` is a frame from the past (a duplicate or one overtaken): it counts as
received, not as a loss, and ``last`` stays; ``RESYNC_AFTER`` of those in a row mean the
sender restarted its numbering, and counting follows it. Quality is
received / (received + lost) over the last ``window`` received frames.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

REORDER_LIMIT = 200  # a larger forward gap is a frame from the past, not a loss
RESYNC_AFTER = 3  # frames from the past in a row: the sender restarted


@dataclass
class StreamStats:
    """One (sysid, compid) stream: totals since the first frame and a sliding window."""

    window: int = 100
    last_seq: int | None = None
    received: int = 0
    lost: int = 0
    _recent: deque = field(default_factory=deque)  # lost count before each recent frame
    _recent_lost: int = 0
    _behind: int = 0

    def on_frame(self, seq: int) -> int:
        """Count one frame with sequence number ``seq``; returns frames lost before it."""
        gap = 0
        if self.last_seq is not None:
            gap = (seq - self.last_seq - 1) % 256
            if gap > REORDER_LIMIT:
                gap = 0
                self._behind += 1
                if self._behind >= RESYNC_AFTER:
                    self.last_seq, self._behind = seq, 0
            else:
                self.last_seq, self._behind = seq, 0
        else:
            self.last_seq = seq
        self.received += 1
        self.lost += gap
        self._recent.append(gap)
        self._recent_lost += gap
        if len(self._recent) > self.window:
            self._recent_lost -= self._recent.popleft()
        return gap

    @property
    def quality(self) -> float:
        """Fraction of frames received over the window, 0..1 (1.0 before any frame)."""
        n = len(self._recent)
        return 1.0 if n == 0 else n / (n + self._recent_lost)


class LinkStats:
    """Every stream heard, keyed by (sysid, compid)."""

    def __init__(self, window: int = 100):
        self.window = window
        self.streams: dict[tuple[int, int], StreamStats] = {}

    def on_frame(self, sysid: int, compid: int, seq: int) -> int:
        s = self.streams.get((sysid, compid))
        if s is None:
            s = self.streams[(sysid, compid)] = StreamStats(window=self.window)
        return s.on_frame(seq)

    def quality(self, sysid: int) -> float | None:
        """Received fraction over every stream of ``sysid`` (recent window), None if unheard."""
        got = lost = 0
        for (sid, _), s in self.streams.items():
            if sid == sysid:
                got += len(s._recent)
                lost += s._recent_lost
        if got == 0:
            return None
        return got / (got + lost)

    def clear(self) -> None:
        self.streams.clear()
