"""MAVProxy, a ground station nobody here wrote, as a test peer: started on a stack's
ground-station node, its output read on a thread, its stdin ours (tests/test_mavproxy.py,
tests/test_fleet_config_sitl.py)."""

from __future__ import annotations

import math
import queue
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

from procs import stop_groups

MAVPROXY = shutil.which("mavproxy.py") or str(Path(sys.executable).with_name("mavproxy.py"))
HOST = "127.0.0.1"


class MavProxy:
    """``mavproxy.py --master udpin:HOST:PORT ARGS``, its output read on a thread, its stdin
    ours: ``type`` a command line, ``wait_for`` a line of its output."""

    def __init__(self, port: int, workdir: Path, *args: str):
        workdir.mkdir()
        self.dir = workdir
        self.proc = subprocess.Popen([MAVPROXY, "--master", f"udpin:{HOST}:{port}", *args,
                                      "--state-basedir", str(workdir)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, cwd=workdir, start_new_session=True)
        self.lines: list[tuple[float, str]] = []
        self._q: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._q.put((time.monotonic(), line.rstrip()))
        self._q.put((time.monotonic(), None))

    @property
    def text(self) -> str:
        return "\n".join(s for _, s in self.lines)

    def type(self, command: str) -> float:
        assert self.proc.stdin is not None
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()
        return time.monotonic()

    def wait_for(self, text: str, timeout_s: float, count: int = 1) -> float:
        """Until the ``count``-th line containing ``text``; its time (monotonic)."""
        t = self._hit(text, timeout_s, count)
        assert t is not None, f"no {text!r} (x{count}) within {timeout_s} s:\n{self.text}"
        return t

    def wait_for_any(self, texts: tuple[str, ...], timeout_s: float) -> str:
        """Until a line containing one of ``texts``; returns the line. For one STATUSTEXT of
        several a vehicle sends in a sequence: each crosses the emulated air once, and a frame
        the channel access gives up on (dropped_channel_access) is lost, as on a real radio."""
        t = self._hit(texts, timeout_s)
        assert t is not None, f"none of {texts!r} within {timeout_s} s:\n{self.text}"
        return next(s for u, s in self.lines if u == t and any(x in s for x in texts))

    def seen(self, text: str, timeout_s: float, since: float = -math.inf) -> bool:
        """Does a line containing ``text`` come (after monotonic time ``since``) within ``timeout_s``?"""
        return self._hit(text, timeout_s, 1, since) is not None

    def _hit(self, text: str | tuple[str, ...], timeout_s: float, count: int = 1,
             since: float = -math.inf) -> float | None:
        texts = (text,) if isinstance(text, str) else text
        end = time.monotonic() + timeout_s
        while True:
            hits = [t for t, s in self.lines if t >= since and any(x in s for x in texts)]
            if len(hits) >= count:
                return hits[count - 1]
            left = end - time.monotonic()
            if left <= 0:
                return None
            try:
                t, line = self._q.get(timeout=min(left, 0.2))
            except queue.Empty:
                continue
            assert line is not None, f"MAVProxy exited ({self.proc.poll()}) waiting for {text!r}:\n{self.text}"
            self.lines.append((t, line))

    def stop(self) -> str:
        """Stop it now (a ``--non-interactive`` one reads no stdin) and return all it printed."""
        stop_groups((self.proc,))
        end = time.monotonic() + 5.0
        while time.monotonic() < end:
            try:
                t, line = self._q.get(timeout=0.2)
            except queue.Empty:
                continue
            if line is None:
                break
            self.lines.append((t, line))
        return self.text

    def close(self) -> None:
        if self.proc.stdin is not None and not self.proc.stdin.closed:
            self.proc.stdin.close()  # end of input: MAVProxy stops
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            pass
        stop_groups((self.proc,))

    def tlog(self, types: list[str]) -> list:
        from pymavlink import mavutil

        log = mavutil.mavlink_connection(str(self.dir / "mav.tlog"))
        out = []
        while (m := log.recv_match(type=types)) is not None:
            out.append(m)
        return out
