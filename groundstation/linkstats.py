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


# ------------------------------------------------------------------ two sources on one sysid

SOURCE_MATCH = 24  # a frame continues a stream when its seq is 0..SOURCE_MATCH past the stream's last
SOURCE_CONFIRM = 5  # frames each of two streams must get while the other is live: two sources
SOURCE_STALE_S = 3.0  # a stream unheard this long has ended (a restart, a source switched off)
SOURCE_RESUME_S = 1.5  # a stream unheard this long is not continued by a small gap (a restart numbering past it)
CLOCK_BACKS = 3  # time_boot_ms going back this often within CLOCK_WINDOW_S: two clocks interleave
CLOCK_WINDOW_S = 10.0


@dataclass
class Stream:
    """One sender's frames as told apart by their sequence numbers."""

    last_seq: int
    first_s: float
    last_s: float
    frames: int = 1
    with_other: int = 1  # frames since another stream of the same ids appeared
    time_boot_ms: int | None = None  # its last clock (ATTITUDE, LOCAL_POSITION_NED, ...)
    mode: str | None = None  # its last HEARTBEAT, as the fleet model names it
    last_frame: bytes = b""

    def describe(self) -> str:
        parts = [f"seq {self.last_seq}"]
        if self.time_boot_ms is not None:
            parts.append(f"time_boot_ms {self.time_boot_ms / 1000:.3f} s")
        if self.mode is not None:
            parts.append(self.mode)
        return ", ".join(parts) + f", {self.frames} frames"


class SourceWatch:
    """Frames of one (sysid, compid): one sender, or several claiming the same ids?

    One sender numbers its frames 0..255 in order and its clock (time_boot_ms) only moves
    forward (a restart: once back, then forward again). Two senders interleave: the frames
    fall into two sequence streams that both go on (:data:`SOURCE_CONFIRM` frames each while
    the other lives), or carry the same sequence number with other content, or their clocks
    go back and forth (:data:`CLOCK_BACKS` times within :data:`CLOCK_WINDOW_S`)."""

    def __init__(self):
        self.streams: list[Stream] = []
        self._clock: dict[int, int] = {}  # msgid -> last time_boot_ms
        self._backs: dict[int, deque] = {}  # msgid -> receive times of its clock's steps back
        self._collisions: deque = deque()  # receive times of a sequence number reused with other content
        self.duplicate = False

    def on_frame(self, seq: int, t_s: float, frame: bytes = b"") -> Stream:
        self.streams = [s for s in self.streams if t_s - s.last_s <= SOURCE_STALE_S]
        best, best_key = None, (SOURCE_MATCH + 1, 0.0)
        for s in self.streams:
            gap = (seq - s.last_seq) % 256
            if gap == 0 and frame and s.last_frame and frame != s.last_frame:
                self._collisions.append(t_s)  # another sender's frame with this number
                continue
            if t_s - s.last_s > SOURCE_RESUME_S:
                continue
            key = (gap, -s.last_s)  # the nearest number; on a tie the stream heard last
            if key < best_key:
                best, best_key = s, key
        if best is None:
            for s in self.streams:
                s.with_other = 0
            best = Stream(seq, t_s, t_s)
            if len(self.streams) >= 2:
                self.streams.remove(min(self.streams, key=lambda s: s.last_s))
            self.streams.append(best)
        else:
            best.last_seq, best.last_s = seq, t_s
            best.frames += 1
            best.with_other += 1
        best.last_frame = frame
        self._update(t_s)
        return best

    def on_clock(self, stream: Stream, msgid: int, time_boot_ms: int, t_s: float) -> None:
        stream.time_boot_ms = time_boot_ms
        last = self._clock.get(msgid)
        self._clock[msgid] = time_boot_ms
        if last is not None and time_boot_ms < last:  # one sender: once (a restart); two: again and again
            self._backs.setdefault(msgid, deque()).append(t_s)
        self._update(t_s)

    @property
    def clock_backs(self) -> int:
        """The most steps back of one message's clock within the window."""
        return max((len(d) for d in self._backs.values()), default=0)

    def _update(self, t_s: float) -> None:
        for d in (self._collisions, *self._backs.values()):
            while d and t_s - d[0] > CLOCK_WINDOW_S:
                d.popleft()
        two = len(self.streams) == 2 and all(s.with_other >= SOURCE_CONFIRM for s in self.streams)
        self.duplicate = two or self.clock_backs >= CLOCK_BACKS or len(self._collisions) >= SOURCE_CONFIRM

    def evidence(self) -> str:
        """What tells the sources apart, for the event log."""
        parts = []
        if len(self.streams) == 2:
            a, b = sorted(self.streams, key=lambda s: s.first_s)
            parts.append(f"source A ({a.describe()}) and source B ({b.describe()})")
        elif self.streams:
            parts.append(f"one sequence stream ({self.streams[0].describe()})")
        if self._collisions:
            parts.append(f"{len(self._collisions)} sequence number(s) reused with other content")
        if self.clock_backs:
            parts.append(f"time_boot_ms went back {self.clock_backs} time(s) in {CLOCK_WINDOW_S:g} s")
        return "; ".join(parts)
