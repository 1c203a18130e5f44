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
"""

from __future__ import annotations

import gc
import os
import select
import time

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
