"""Helpers for the fixed-rate loops of the bridge and the companion.

:func:`settle_gc`: Python's cyclic garbage collector stops the process while it scans every
tracked object. With numba, numpy and pymavlink's dialect loaded a process holds ~128,000
of them, and a full collection stopped the bridge for up to 128 ms and a companion for up
to 218 ms on this machine: 7 to 22 missed 100 Hz deadlines at once, for objects that live
as long as the process. Called once the loop is set up, it collects and then freezes what
is alive (``gc.freeze``), so later collections scan only what the loop itself allocates.

:func:`spin_ready`: waiting on descriptors when the answer is due within a millisecond.

A process asleep in ``select`` costs the process that wakes it, and itself, a wake-up from
an idle CPU. On the 2-core KVM guests we run on, a loopback UDP ping-pong between two
processes takes 87-93 us (median) when the waiter sleeps and 21-30 us when it polls
(``benchmarks/bench_wait.py``). Lockstep SITL is such a ping-pong every control period: the
bridge waits for the companions' answers and each companion for the next state, both well
under a millisecond away. :func:`spin_ready` polls for a short, bounded while, giving the
CPU to any runnable process between looks (``sched_yield``), before the caller falls back to
a sleeping ``select``. A waiter that has nothing due soon should not spin: the callers spin
only in lockstep (the bridge) or while states arrive sooner than the spin window (the
companion), so real-time runs sleep as before.

:func:`set_policy`: ``SCHED_BATCH`` for a lockstep run's processes (``sim-bridge up``
sets it for everything it starts in lockstep, ``SCHED_OTHER`` in real time): a woken
process then waits for the running one to block instead of preempting it at each send.

:class:`CpuLatencyRequest`: a Linux PM QoS request on the CPU wake-up latency
(``/dev/cpu_dma_latency``), held while the request is open, the tuning real-time Linux
uses (cyclictest holds 0 us by default). With 0 us an idle CPU polls instead of halting, so
a process woken at the next control period finds its CPU running, and on a virtual machine
the host sees a busy vCPU rather than a halted one. It costs a polling CPU's power (the
host's cycles on a VM) while it is held; the kernel drops the request when the holder's
descriptor closes, however the process ends. ``sim-bridge serve`` and ``up`` hold one for a
run with ``--cpu-latency US``; docs/performance.md has what it changes on our 2-vCPU guest.
"""

from __future__ import annotations

import gc
import os
import select
import struct
import time
from collections.abc import Callable

from flightcore.errors import RunError

_yield = getattr(os, "sched_yield", lambda: None)


MAX_SPIN_S = 0.1  # the longest polling window a loop accepts, wall seconds


def spin_window_ok(spin_s: float) -> bool:
    """A polling window is 0 (always sleep) to MAX_SPIN_S wall seconds (NaN is not)."""
    return 0.0 <= spin_s <= MAX_SPIN_S


def check_spin_window(spin_s: float, name: str = "spin_s") -> float:
    """``spin_s`` as a float; ValueError naming ``name`` if it is no polling window."""
    if not spin_window_ok(spin_s):
        raise ValueError(f"{name}={spin_s!r} must be in [0, {MAX_SPIN_S:g}] seconds")
    return float(spin_s)


def spin_ready(fds: list[int], spin_s: float) -> list[int]:
    """The readable descriptors among ``fds``, polling for at most ``spin_s`` wall seconds
    (yielding the CPU between looks); an empty list if none became readable in time."""
    end = time.monotonic() + spin_s
    while True:
        r, _, _ = select.select(fds, [], [], 0)
        if r or time.monotonic() >= end:
            return r
        _yield()


def settle_gc() -> None:
    """Collect, then move every object alive now to the collector's permanent generation."""
    gc.collect()
    gc.freeze()


POLICIES = ("batch", "normal")  # the scheduling policies a run's processes may be put under


def batch_policy_available() -> bool:
    """Does this platform have ``SCHED_BATCH`` for a process to put itself under (Linux; no
    privilege needed)? A sandbox may still refuse the call: :func:`scheduling_policy` of the
    process tells what it got."""
    return hasattr(os, "sched_setscheduler") and hasattr(os, "SCHED_BATCH")


def set_policy(name: str) -> None:
    """Put this process (and what it execs and forks) under ``name``: "batch"
    (``SCHED_BATCH``: the scheduler no longer lets a process it wakes preempt this one; in a
    lockstep run, where every step is a message that wakes another process, a sender then
    finishes its step before the receiver runs instead of being switched out at each send;
    docs/performance.md, Scheduling) or "normal" (``SCHED_OTHER``). Runs between fork and
    exec, so it never raises: a refusal (a sandbox) leaves the policy as it was, and the
    caller checks :func:`scheduling_policy` of the child."""
    try:
        os.sched_setscheduler(0, os.SCHED_BATCH if name == "batch" else os.SCHED_OTHER, os.sched_param(0))
    except OSError:  # pragma: no cover - a seccomp filter
        pass


def scheduling_policy(pid: int = 0) -> str:
    """The scheduling policy of process ``pid`` (0: this one): "batch", "normal", "idle",
    "fifo", "rr", or "unknown" where the platform cannot tell."""
    if not hasattr(os, "sched_getscheduler"):  # pragma: no cover - not Linux
        return "unknown"
    policy = os.sched_getscheduler(pid) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
    return _POLICY_NAMES.get(policy, str(policy))


_POLICY_NAMES = {getattr(os, k): ("normal" if k == "SCHED_OTHER" else k[6:].lower())
                 for k in ("SCHED_OTHER", "SCHED_BATCH", "SCHED_IDLE", "SCHED_FIFO", "SCHED_RR") if hasattr(os, k)}


CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"  # Linux PM QoS: the CPU wake-up latency a process asks for
MAX_CPU_LATENCY_US = 2_000_000_000  # the largest request the kernel takes (a signed 32-bit number of us)


def cpu_latency_ok(max_us) -> bool:
    """A CPU latency request is a whole number of microseconds in [0, MAX_CPU_LATENCY_US]."""
    return not isinstance(max_us, bool) and isinstance(max_us, int) and 0 <= max_us <= MAX_CPU_LATENCY_US


def check_cpu_latency(max_us, name: str = "--cpu-latency") -> int:
    """``max_us`` if :func:`cpu_latency_ok`; ValueError naming ``name`` otherwise (a bool, a
    fraction, a negative or too large number)."""
    if not cpu_latency_ok(max_us):
        raise ValueError(f"{name} {max_us!r} must be a whole number of microseconds in [0, {MAX_CPU_LATENCY_US}]")
    return max_us


class CpuLatencyRequest:
    """A PM QoS request that no CPU take longer than ``max_us`` microseconds to wake up,
    held from :meth:`open` until :meth:`close` (or the end of the process). ``path`` is
    the kernel's device; tests pass a plain file. OSError from :meth:`open` names the path:
    on Linux the device is writable by root only, elsewhere it does not exist."""

    def __init__(self, max_us: int, path: str = CPU_LATENCY_DEVICE) -> None:
        self.max_us = check_cpu_latency(max_us)
        self.path = path
        self._fd: int | None = None

    @staticmethod
    def available(path: str = CPU_LATENCY_DEVICE) -> str | None:
        """None if this process may hold a request at ``path``, else why not (opening the
        device and closing it again adds no constraint)."""
        try:
            os.close(_open_device(path))
        except OSError as exc:
            return str(exc.strerror)
        return None

    def open(self) -> "CpuLatencyRequest":
        if self._fd is None:
            fd = _open_device(self.path)
            try:
                os.write(fd, struct.pack("=i", self.max_us))  # the kernel takes a binary s32
            except OSError as exc:
                os.close(fd)
                raise OSError(exc.errno, f"{self.path}: {exc.strerror or exc}") from exc
            self._fd = fd
        return self

    @property
    def held(self) -> bool:
        return self._fd is not None

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def hold(self, flag: str = "--cpu-latency") -> "CpuLatencyRequest":
        """:meth:`open`, or RunError refusing ``flag`` by name with the reason."""
        try:
            return self.open()
        except OSError as exc:
            raise cpu_latency_refused(self.max_us, str(exc.strerror), flag) from exc

    def __enter__(self) -> "CpuLatencyRequest":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()


def hold_cpu_latency(max_us: int | None, note: Callable[[int, str], object]) -> CpuLatencyRequest | None:
    """The request of a process's ``--cpu-latency``, held (None when none was asked for);
    ``note(max_us, path)`` reports it. RunError refusing the flag by name when it cannot
    be held. The caller closes it at the end of its run."""
    if max_us is None:
        return None
    qos = CpuLatencyRequest(max_us).hold()
    note(qos.max_us, qos.path)
    return qos


def cpu_latency_hint(lockstep: bool, held_us: int | None, path: str = CPU_LATENCY_DEVICE) -> str | None:
    """The line that tells the user of a lockstep run held without a CPU latency request
    that this host would let it hold one (None otherwise: real time, a request held, or
    one that could not be held here)."""
    if not lockstep or held_us is not None or CpuLatencyRequest.available(path) is not None:
        return None
    return ("on this host `--cpu-latency 0` may run lockstep faster: every tick waits on wake-ups (idle CPUs "
            "poll while it is held; docs/sitl.md, CPU wake-up latency)")


def _open_device(path: str) -> int:
    """``path`` opened for writing; OSError whose text names the path."""
    try:
        return os.open(path, os.O_WRONLY)
    except OSError as exc:
        raise OSError(exc.errno, f"{path}: {exc.strerror or exc}") from exc


def cpu_latency_refused(max_us: int, why: str, flag: str = "--cpu-latency") -> RunError:
    """``flag`` refused by name, with the reason its request cannot be held."""
    return RunError(f"{flag} {max_us}: cannot hold a CPU wake-up latency request: {why} "
                    f"(Linux, root only; leave {flag} out)")
