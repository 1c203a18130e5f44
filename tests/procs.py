"""Process and run-directory helpers shared by the multi-process tests."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from mavio.loop import CpuLatencyRequest, batch_policy_available, scheduling_policy, set_policy


def alive(pid: int) -> bool:
    """True while ``pid`` exists and is not a zombie."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    return not (stat.exists() and stat.read_text().split(")")[-1].split()[0] == "Z")


def reap(popens, wait_s: float = 10.0) -> None:
    """Kill every process of ``popens`` still running and wait for it."""
    for p in popens:
        if p.poll() is None:
            p.kill()
            p.wait(wait_s)


def kill_run(out: Path) -> None:
    """SIGKILL every process of ``out/endpoints.json`` that is still alive."""
    ep = Path(out) / "endpoints.json"
    if ep.exists():
        for rec in json.loads(ep.read_text()):
            if rec["pid"] and alive(rec["pid"]):
                os.kill(rec["pid"], signal.SIGKILL)


def stop_groups(popens, wait_s: float = 15.0) -> None:
    """SIGTERM the process group of every process of ``popens`` still running (each started
    with ``start_new_session=True``), then SIGKILL the groups not gone within ``wait_s``."""
    procs = [p for p in popens if p is not None]
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
    deadline = time.monotonic() + wait_s
    for p in procs:
        try:
            p.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(10)


def stop_run(proc, out: Path) -> None:
    """Stop a ``sim-bridge up`` process: SIGTERM, SIGKILL after 30 s, then every process of
    ``out/endpoints.json`` still alive (companions it could not reap)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
    kill_run(out)


def open_fds() -> set[str]:
    """This process's open file descriptors (names in /proc/self/fd)."""
    return set(os.listdir("/proc/self/fd"))


def positions_at(out: Path, t: float, n: int | None = None) -> np.ndarray:
    """(N, 3) positions (x, y, z) of the vehicles in sysid order at the sample of
    ``out/trajectory.csv`` nearest ``t`` (within 0.06 s); with ``n``, exactly vehicles 1..n."""
    d = np.loadtxt(Path(out) / "trajectory.csv", delimiter=",", skiprows=1)
    ts = np.unique(d[:, 0])
    tk = ts[np.argmin(np.abs(ts - t))]
    assert abs(tk - t) < 0.06, f"no sample near t={t} (nearest {tk})"
    rows = d[d[:, 0] == tk]
    rows = rows[np.argsort(rows[:, 1])]
    if n is not None:
        assert rows[:, 1].tolist() == list(range(1, n + 1))
    return rows[:, 2:5]


def wait_for_flight(out: Path, t_s: float, timeout_s: float = 60.0) -> None:
    """Until the bridge's streamed trajectory.csv (flushed every second) has a row past ``t_s``."""
    end = time.monotonic() + timeout_s
    path = out / "trajectory.csv"
    while True:
        try:
            rows = path.read_text().splitlines()[1:]
            if rows and rows[-1].count(",") == 10 and float(rows[-1].split(",")[0]) > t_s:
                return
        except (OSError, ValueError):
            pass
        assert time.monotonic() < end, f"the run did not reach t = {t_s} s within {timeout_s} s"
        time.sleep(0.1)


@contextlib.contextmanager
def under_policy(name: str):
    """This process under the scheduling policy ``name`` ("batch" or "normal") inside the
    block (what it starts there inherits it), its own policy again after. Skips the test
    where the platform or a sandbox does not allow it."""
    import pytest

    if not batch_policy_available():
        pytest.skip("SCHED_BATCH is Linux's")
    saved = (os.sched_getscheduler(0), os.sched_getparam(0))
    set_policy(name)
    if scheduling_policy() != name:
        os.sched_setscheduler(0, *saved)
        pytest.skip(f"this host refuses the {name} scheduling policy")
    try:
        yield
    finally:
        os.sched_setscheduler(0, *saved)


def batch_allowed() -> bool:
    """Can a process here put itself under SCHED_BATCH (platform and sandbox)? Probed in a
    child, so this process keeps its policy."""
    if not batch_policy_available():
        return False
    probe = ("from mavio.loop import scheduling_policy, set_policy; set_policy('batch'); "
             "raise SystemExit(scheduling_policy() != 'batch')")
    return subprocess.run([sys.executable, "-c", probe], capture_output=True, timeout=30).returncode == 0


def cpu_latency_allowed() -> bool:
    """May this process hold a PM QoS CPU latency request (Linux, root)?"""
    return CpuLatencyRequest.available() is None


needs_cpu_latency = pytest.mark.skipif(not cpu_latency_allowed(), reason="this host lets us hold no PM QoS request "
                                                                        "(/dev/cpu_dma_latency: Linux, root)")


_PROBE_LOOP = """
import select, sys, time
period, threshold, out = float(sys.argv[1]), float(sys.argv[2]), open(sys.argv[3], "a", buffering=1)
print("ready", flush=True)
t0 = time.time()
k = 0
while True:
    k += 1
    target = t0 + k * period
    while (now := time.time()) < target:
        select.select([], [], [], target - now)
    late = time.time() - target
    if late > threshold:
        out.write(f"{target!r} {late!r}\\n")
        k = int((time.time() - t0) / period)  # the next deadline after the stall, not a burst of late ones
"""


class HostProbe:
    """A bare loop in its own process waking every ``period_s``: a wake-up later than
    ``threshold_s`` is time the host gave no process here (a descheduled vCPU, a saturated
    machine), not something the code under test did. Use as a context manager (or
    :meth:`start` / :meth:`stop`); :meth:`longest_stall` is the longest lateness of a
    wake-up due in a wall-clock window, read while it runs or after."""

    def __init__(self, period_s: float = 0.01, threshold_s: float = 0.05):
        self.period_s, self.threshold_s = period_s, threshold_s
        fd, name = tempfile.mkstemp(prefix="host-probe-", suffix=".txt")
        os.close(fd)
        self.path = Path(name)
        self._proc: subprocess.Popen | None = None
        self._kept: list[tuple[float, float]] | None = None  # what the file had when stopped

    def start(self) -> HostProbe:
        self._proc = subprocess.Popen([sys.executable, "-c", _PROBE_LOOP, repr(self.period_s), repr(self.threshold_s),
                                       str(self.path)], stdout=subprocess.PIPE, text=True)
        assert self._proc.stdout is not None and self._proc.stdout.readline().strip() == "ready"
        return self

    def stop(self) -> None:
        proc, self._proc = self._proc, None
        if proc is not None:
            proc.terminate()
            proc.communicate(timeout=10)
            self._kept = self.stalls
            self.path.unlink(missing_ok=True)

    def __enter__(self) -> HostProbe:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def stalls(self) -> list[tuple[float, float]]:
        """(deadline wall s, lateness s) of every wake-up later than ``threshold_s`` so far."""
        if self._kept is not None:
            return list(self._kept)
        rows = []
        for line in self.path.read_text().splitlines():
            parts = line.split()
            if len(parts) == 2:  # (a line being written is skipped)
                rows.append((float(parts[0]), float(parts[1])))
        return rows

    def longest_stall(self, t0: float, t1: float) -> float:
        """The longest lateness (s) of a wake-up due in [t0, t1) or late into it; 0 if none
        passed ``threshold_s``."""
        return max((late for deadline, late in self.stalls if deadline < t1 and deadline + late > t0), default=0.0)
