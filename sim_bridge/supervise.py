"""Child processes that cannot outlive their parent, and stopping them with their groups.

What ``sim-bridge up`` (:mod:`sim_bridge.launcher`) does with the bridge and the
companions, and the ground station (:mod:`groundstation.sitl`) with ``sim-bridge up``:
:func:`spawn` starts a child in its own session (so a terminal's Ctrl-C reaches only the
parent, and the child's process group can be signalled as a whole) with, on Linux, a
parent-death signal (so it cannot outlive a killed parent); :func:`terminate` stops it:
SIGTERM to its group, then SIGKILL after a timeout; :func:`terminate_all` stops several at
once (each signalled first, then waited for: the stop takes the slowest child's time, not
the sum).
"""

from __future__ import annotations

import ctypes
import functools
import os
import signal
import subprocess
import sys
import time
from typing import IO, Callable

from mavio.loop import POLICIES, batch_policy_available, set_policy

PR_SET_PDEATHSIG = 1


def set_pdeathsig() -> None:
    """SIGTERM this process when its parent dies (runs in the child between fork and exec)."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:  # pragma: no cover - not glibc: the parent's own clean-up still runs
        pass


def _child_setup(policy: str | None) -> None:
    """What runs in a Linux :func:`spawn` child between fork and exec."""
    set_pdeathsig()
    if policy is not None:
        set_policy(policy)


def spawn(argv: list[str], stdout: IO | int | None = None, stderr: IO | int | None = None,
          pass_fds: tuple = (), policy: str | None = None) -> subprocess.Popen:
    """Start ``argv`` in a session of its own, stdin closed, output unbuffered, and a
    parent-death signal on Linux; ``stdout``/``stderr`` as for ``subprocess.Popen``;
    ``policy``: its scheduling policy, "batch" or "normal" (:func:`mavio.loop.set_policy`;
    None: this process's)."""
    if policy is not None and (policy not in POLICIES or not batch_policy_available()):
        raise ValueError(f"scheduling policy {policy!r}: " + (
            f"one of {', '.join(POLICIES)}" if policy not in POLICIES else "not on this platform (Linux only)"))
    # (a policy implies Linux: refused above elsewhere)
    setup = functools.partial(_child_setup, policy) if sys.platform.startswith("linux") else None
    return subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=stdout, stderr=stderr,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"), start_new_session=True,
                            pass_fds=pass_fds, preexec_fn=setup)


def signal_group(pid: int, sig: int) -> None:
    """Signal the process group ``pid`` leads (a :func:`spawn` child's id is its group's);
    a group that is gone is no error, one we may not signal gets ``sig`` on ``pid`` alone."""
    try:
        os.killpg(pid, sig)
    except ProcessLookupError:
        pass
    except PermissionError:  # pragma: no cover
        try:
            os.kill(pid, sig)
        except (ProcessLookupError, PermissionError):
            pass


def terminate(p: subprocess.Popen, timeout_s: float, kill_wait_s: float,
              on_kill: Callable[[], None] | None = None, progress: Callable[[], object] | None = None,
              max_s: float | None = None) -> None:
    """Stop a running child and its group: SIGTERM, ``timeout_s`` to exit, then SIGKILL
    (``on_kill`` is told first) and ``kill_wait_s`` more. A child that has exited is left.

    ``progress``: a value that changes while the stopping child is still doing its work (for
    a bridge, :func:`output_progress` of its run directory: the files it writes on its way
    out). Each change gives it ``timeout_s`` more, at most ``max_s`` in all (default
    :data:`WRITING_MAX_S`): a long run's files are not cut short, a hung child is still killed
    ``timeout_s`` after it last moved."""
    if progress is None:
        terminate_all([p], timeout_s, kill_wait_s, on_kill=None if on_kill is None else lambda _p: on_kill())
        return
    if p.poll() is not None:
        return
    max_s = WRITING_MAX_S if max_s is None else max_s
    signal_group(p.pid, signal.SIGTERM)
    start = quiet_since = time.monotonic()
    last = progress()
    while True:
        try:
            p.wait(PROGRESS_POLL_S)
            return
        except subprocess.TimeoutExpired:
            pass
        now = time.monotonic()
        seen = progress()
        if seen != last:
            last, quiet_since = seen, now
        if now - quiet_since >= timeout_s or now - start >= max_s:
            break
    if on_kill is not None:
        on_kill()
    signal_group(p.pid, signal.SIGKILL)
    p.wait(kill_wait_s)


PROGRESS_POLL_S = 0.25
WRITING_MAX_S = 600.0  # a stopping child that keeps writing is killed this long after SIGTERM all the same


def output_progress(run_dir) -> tuple:
    """What changes while a stopping bridge writes its run files: the name, size and
    modification time of every ``*.part`` file in ``run_dir`` (each file is written as one and
    renamed when whole, so the end of each shows too). Not the files themselves: a bridge that
    missed the signal and flies on appends to trajectory.csv every second, and would look busy.
    The companions' logs beside them do not count either. () when it cannot be read."""
    try:
        with os.scandir(run_dir) as it:
            found = []
            for e in it:
                if e.name.endswith(".part"):
                    try:
                        st = e.stat(follow_symlinks=False)
                    except OSError:  # renamed meanwhile (.part -> final): the next look sees it gone
                        continue
                    found.append((e.name, st.st_size, st.st_mtime_ns))
            return tuple(sorted(found))
    except OSError:
        return ()


def terminate_all(procs: list[subprocess.Popen], timeout_s: float, kill_wait_s: float,
                  on_kill: Callable[[subprocess.Popen], None] | None = None) -> None:
    """:func:`terminate` for several children at once: SIGTERM to every running group, then
    up to ``timeout_s`` in all for them to exit; any still running is told to ``on_kill`` and
    gets SIGKILL, with ``kill_wait_s`` more."""
    running = [p for p in procs if p.poll() is None]
    for p in running:
        signal_group(p.pid, signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    stuck = []
    for p in running:
        try:
            p.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            stuck.append(p)
    for p in stuck:
        if on_kill is not None:
            on_kill(p)
        signal_group(p.pid, signal.SIGKILL)
    for p in stuck:
        p.wait(kill_wait_s)
