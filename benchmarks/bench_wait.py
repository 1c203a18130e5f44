"""What the machine allows a loop on it: wake-up cost and scheduling jitter.

Run: ``.venv/bin/python benchmarks/bench_wait.py [pingpong] [jitter] [gaps]``. Prints the
Markdown that docs/performance.md quotes. Not a test. ``bench_wait.py probe --out FILE`` runs
the jitter loop until SIGTERM / SIGINT and saves every wake-up (``benchmarks/bench_sitl.py
deadline`` runs it beside each real-time flight).

pingpong
    A loopback UDP round trip between two processes, 3,000 times, with the waiter asleep in
    ``select`` and with it polling (:func:`mavio.loop.spin_ready`), the two pinned to
    different CPUs and to the same one: the wake-up cost that lockstep SITL pays twice per
    control period (the scheduler decides where our processes run; both cases happen).
jitter
    A bare 100 Hz loop (``select`` timeouts to each 10 ms deadline) for 20 s: how late the
    wake-ups come. Nothing else runs in it, so it bounds the real-time deadline figures of
    any process on this machine.
gaps
    A busy loop for 10 s, recording every jump of the monotonic clock longer than 2 ms
    between two iterations: time the process did not get the CPU although it never slept
    (on a virtual machine, mostly the hypervisor running something else).
probe
    The jitter loop until SIGTERM or SIGINT, then ``--out FILE`` (.npy) gets one row per
    wake-up: its deadline (``time.monotonic()``, the system-wide CLOCK_MONOTONIC, so another
    process can cut out a window) and how late it woke, s.
"""

from __future__ import annotations

import argparse
import os
import select
import signal
import socket
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mavio.loop import spin_ready  # noqa: E402


def _echo(sock: socket.socket) -> None:
    while True:
        r, _, _ = select.select([sock], [], [], 1.0)
        if not r:
            os._exit(0)
        data, src = sock.recvfrom(2048)
        if not data:  # the waiter is done
            os._exit(0)
        sock.sendto(data, src)


def round_trips(n: int, cpu_a: int | None = None, cpu_b: int | None = None, poll: bool = False) -> list[float]:
    """``n`` loopback UDP round trips (s, sorted) between this process and a forked echo,
    each pinned to its CPU if given (else where the scheduler puts them), the waiter asleep
    in ``select`` or first polling (:func:`mavio.loop.spin_ready`, 2 ms)."""
    a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    a.bind(("127.0.0.1", 0))
    b.bind(("127.0.0.1", 0))
    cpus = sorted(os.sched_getaffinity(0))
    pid = os.fork()
    if pid == 0:
        if cpu_b is not None:
            os.sched_setaffinity(0, {cpu_b})
        a.close()
        _echo(b)
    if cpu_a is not None:
        os.sched_setaffinity(0, {cpu_a})
    b_addr = b.getsockname()
    b.close()
    rtt = []
    try:
        for _ in range(n):
            t0 = time.perf_counter()
            a.sendto(b"x" * 64, b_addr)
            if poll:
                spin_ready([a.fileno()], 0.002)
            if not select.select([a], [], [], 1.0)[0]:
                raise RuntimeError("the echo process did not answer within 1 s")
            a.recv(2048)
            rtt.append(time.perf_counter() - t0)
    finally:
        a.sendto(b"", b_addr)  # the echo exits on an empty datagram, or after 1 s without one
        a.close()
        os.waitpid(pid, 0)
        os.sched_setaffinity(0, set(cpus))
    return sorted(rtt)


def pingpong(n: int = 3000) -> None:
    print("\n### Loopback UDP round trip between two processes (3,000 each)\n")
    print("| processes on | waiter | median | p90 |")
    print("|---|---|---:|---:|")
    cpus = sorted(os.sched_getaffinity(0))
    placements = [("different CPUs", cpus[0], cpus[-1]), ("the same CPU", cpus[0], cpus[0])]
    for where, cpu_a, cpu_b in (placements if len(cpus) > 1 else placements[1:]):
        for mode in ("sleeps in select", "polls (spin_ready, 2 ms)"):
            rtt = round_trips(n, cpu_a, cpu_b, poll=mode.startswith("polls"))
            print(f"| {where} | {mode} | {rtt[n // 2] * 1e6:.0f} us | {rtt[int(n * 0.9)] * 1e6:.0f} us |")


def wake_ups(period: float, stop) -> list[tuple[float, float]]:
    """The bare loop: wait (``select`` timeouts) for each deadline ``period`` apart until
    ``stop(wake-ups so far)``; (deadline, lateness) of every wake-up, monotonic seconds."""
    t0 = time.monotonic()
    out: list[tuple[float, float]] = []
    while not stop(len(out)):
        target = t0 + (len(out) + 1) * period
        while (now := time.monotonic()) < target:
            select.select([], [], [], target - now)
        out.append((target, time.monotonic() - target))
    return out


def late_fraction(late, period: float = 0.01) -> float:
    """Share of the wake-ups more than one period late."""
    return sum(x > period for x in late) / max(1, len(late))


def jitter(seconds: float = 20.0, period: float = 0.01) -> None:
    print(f"\n### A bare {1 / period:.0f} Hz loop for {seconds:g} s (select to each deadline)\n")
    n = int(seconds / period)
    late = sorted(x for _, x in wake_ups(period, lambda k: k >= n))
    over = sum(x > period for x in late)
    print("| wake-ups | median lateness | p99 | max | later than one period |")
    print("|---:|---:|---:|---:|---:|")
    print(f"| {n} | {late[n // 2] * 1e3:.2f} ms | {late[int(n * 0.99)] * 1e3:.1f} ms | {late[-1] * 1e3:.1f} ms "
          f"| {over} ({over / n:.1%}) |")


def probe(out: Path, period: float = 0.01) -> None:
    """The jitter loop until SIGTERM / SIGINT; every wake-up saved to ``out`` (.npy, rows of
    deadline, lateness)."""
    import numpy as np

    stopped: list[int] = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda signum, _frame: stopped.append(signum))
    rows = wake_ups(period, lambda _k: bool(stopped))
    np.save(out, np.array(rows, dtype=float).reshape(-1, 2))


def gaps(seconds: float = 10.0, threshold: float = 0.002) -> None:
    print(f"\n### A busy loop for {seconds:g} s: clock jumps > {threshold * 1e3:g} ms between iterations\n")
    end = time.monotonic() + seconds
    last = time.monotonic()
    found = []
    while (now := time.monotonic()) < end:
        if now - last > threshold:
            found.append(now - last)
        last = now
    found.sort()
    print("| jumps > 2 ms | jumps > 10 ms | longest | CPU time lost |")
    print("|---:|---:|---:|---:|")
    print(f"| {len(found)} | {sum(g > 0.01 for g in found)} | {(found[-1] if found else 0) * 1e3:.1f} ms "
          f"| {sum(found) / seconds:.1%} |")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="bench_wait.py", description=__doc__.split("\n\n")[0],
                                 epilog=__doc__.split("\n\n", 1)[1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("which", nargs="*", metavar="BENCH", help="pingpong, jitter, gaps (default: all three), or probe")
    ap.add_argument("--out", type=Path, metavar="FILE", help="probe only: where the wake-ups go (.npy)")
    a = ap.parse_args(argv)
    which = a.which or ["pingpong", "jitter", "gaps"]
    for w in which:
        if w not in ("pingpong", "jitter", "gaps", "probe"):
            ap.error(f"unknown benchmark {w!r}; choose from pingpong, jitter, gaps, probe")
    if "probe" in which:
        if which != ["probe"]:
            ap.error(f"probe runs alone (until SIGTERM), not with {', '.join(w for w in which if w != 'probe')}")
        if a.out is None:
            ap.error("probe needs --out FILE")
        probe(a.out)
        return
    if a.out is not None:
        ap.error(f"--out {a.out} is for probe only; {', '.join(which)} print their tables")
    print(f"machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f} at start")
    for name in which:
        {"pingpong": pingpong, "jitter": jitter, "gaps": gaps}[name]()


if __name__ == "__main__":
    main()
