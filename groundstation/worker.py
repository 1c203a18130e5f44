"""LinkWorker: reads a source off the UI thread, records the tlog, sends the heartbeat.

``run()`` loops until ``stop()``: it waits on the source at most ``poll_s`` at a time,
collects what arrived for up to ``batch_s`` and posts one :class:`LinkWorker.Received`
to ``target`` (a Textual app; ``post_message`` is thread-safe). Every frame received and
every frame sent (the console's own commands included) goes to the tlog, flushed at least
once a second. ``send`` may be called from any thread; sends are serialised by a lock, so
the MAVLink sequence numbers and the tlog stay in order. A kill (:meth:`LinkWorker.run_kill`)
is repeated from this thread and sees each HEARTBEAT as it arrives (at most ~100 ms apart,
poll + batch), so a busy UI does not slow it.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

from textual.message import Message

from mavio.tlog import TlogWriter

from . import commands


class LinkWorker:
    """The console's only reader of its source. ``tlog`` may be None (a replay)."""

    @dataclass
    class Received(Message):
        """Messages as (receive time s, pymavlink message), in arrival order."""

        items: list = field(default_factory=list)
        reset: bool = False

    @dataclass
    class Stopped(Message):
        """The worker ended; ``error`` says why if it failed."""

        error: str | None = None

    def __init__(self, source, target=None, tlog: TlogWriter | None = None, heartbeat_period_s: float | None = 1.0,
                 poll_s: float = 0.05, batch_s: float = 0.05):
        self.source = source
        self.target = target
        self.tlog = tlog
        self.heartbeat_period_s = heartbeat_period_s
        self.poll_s = poll_s
        self.batch_s = batch_s
        self.sent = 0
        self.received = 0
        self.send_errors = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._next_heartbeat = 0.0
        self.kill = None  # a controls.Kill under way: repeated from this thread, fed every HEARTBEAT

    def run_kill(self, kill) -> None:
        """Run ``kill`` (:class:`groundstation.controls.Kill`) here: every loop feeds it the
        HEARTBEATs received and sends the copies it says are due, whatever the UI is doing."""
        self.kill = kill

    def _kill_step(self, items) -> None:
        k = self.kill
        if k is None:
            return
        if items:
            k.observe_frames(items)
        for m in k.due(self.source.now()):
            self.send(m)
        if k.finished:
            self.kill = None

    # ------------------------------------------------------------------ sending
    def send(self, msg) -> bool:
        """Send ``msg`` on the source and record it; False when the source cannot send."""
        with self._lock:
            try:
                frame = self.source.send(msg)
            except OSError:
                self.send_errors += 1
                return False
            if frame is None:
                return False
            self.sent += 1
            if self.tlog is not None:
                self.tlog.write(frame, self.source.now())
            return True

    def _heartbeat(self) -> None:
        if self.heartbeat_period_s is None or not getattr(self.source, "live", False):
            return
        now = time.monotonic()
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + self.heartbeat_period_s
            self.send(commands.heartbeat())

    # ------------------------------------------------------------------ receiving
    def poll(self) -> tuple[list, bool]:
        """One batch: wait up to ``poll_s``, then keep collecting for ``batch_s``."""
        batch = self.source.recv(self.poll_s)
        items, reset = list(batch.items), batch.reset
        if items:
            end = time.monotonic() + self.batch_s
            while time.monotonic() < end and not self._stop.is_set():
                more = self.source.recv(max(0.0, min(self.poll_s, end - time.monotonic())))
                if more.reset:
                    items, reset = list(more.items), True
                else:
                    items.extend(more.items)
        if items and self.tlog is not None:
            with self._lock:
                for t, m in items:
                    self.tlog.write(m.get_msgbuf(), t)
        self.received += len(items)
        return items, reset

    def run(self) -> None:
        """The loop (run it in a thread / Textual thread worker)."""
        error = None
        try:
            while not self._stop.is_set():
                self._heartbeat()
                items, reset = self.poll()
                self._kill_step(items)
                if (items or reset) and self.target is not None:
                    self.target.post_message(self.Received(items, reset))
                if self.tlog is not None:
                    with self._lock:
                        self.tlog.maybe_flush()
        except Exception as exc:  # noqa: BLE001 - reported to the UI, then re-raised
            error = f"{type(exc).__name__}: {exc}"
            raise
        finally:
            if self.tlog is not None:
                with self._lock:
                    self.tlog.flush()
            if self.target is not None:
                self.target.post_message(self.Stopped(error))

    def stop(self) -> None:
        self._stop.set()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def close(self) -> None:
        """Stop and close the tlog (after the thread has ended)."""
        self.stop()
        if self.tlog is not None:
            with self._lock:
                self.tlog.close()
