"""What the machine allows a loop on it: wake-up cost and scheduling jitter.

Run: ``.venv/bin/python benchmarks/bench_wait.py [pingpong] [jitter] [gaps]``. Prints the
Markdown that docs/performance.md quotes. Not a test.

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
"""

from __future__ import annotations

import argparse
import os
import select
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
        sock.sendto(data, src)


def pingpong(n: int = 3000) -> None:
    print("\n### Loopback UDP round trip between two processes (3,000 each)\n")
    print("| processes on | waiter | median | p90 |")
    print("|---|---|---:|---:|")
    cpus = sorted(os.sched_getaffinity(0))
    placements = [("different CPUs", cpus[0], cpus[-1]), ("the same CPU", cpus[0], cpus[0])]
    for where, cpu_a, cpu_b in (placements if len(cpus) > 1 else placements[1:]):
        for mode in ("sleeps in select", "polls (spin_ready, 2 ms)"):
            a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            a.bind(("127.0.0.1", 0))
            b.bind(("127.0.0.1", 0))
            pid = os.fork()
            if pid == 0:
                os.sched_setaffinity(0, {cpu_b})
                a.close()
                _echo(b)
            os.sched_setaffinity(0, {cpu_a})
            b_addr = b.getsockname()
            b.close()
            rtt = []
            for _ in range(n):
                t0 = time.perf_counter()
                a.sendto(b"x" * 64, b_addr)
                if mode.startswith("polls"):
                    spin_ready([a.fileno()], 0.002)
                select.select([a], [], [], 1.0)
                a.recv(2048)
                rtt.append(time.perf_counter() - t0)
            a.close()
            os.waitpid(pid, 0)
            os.sched_setaffinity(0, set(cpus))
            rtt.sort()
            print(f"| {where} | {mode} | {rtt[n // 2] * 1e6:.0f} us | {rtt[int(n * 0.9)] * 1e6:.0f} us |")


def jitter(seconds: float = 20.0, period: float = 0.01) -> None:
    print(f"\n### A bare {1 / period:.0f} Hz loop for {seconds:g} s (select to each deadline)\n")
    n = int(seconds / period)
    t0 = time.monotonic()
    late = []
    for k in range(1, n + 1):
        target = t0 + k * period
        while (now := time.monotonic()) < target:
            select.select([], [], [], target - now)
        late.append(time.monotonic() - target)
    late.sort()
    over = sum(x > period for x in late)
    print("| wake-ups | median lateness | p99 | max | later than one period |")
    print("|---:|---:|---:|---:|---:|")
    print(f"| {n} | {late[n // 2] * 1e3:.2f} ms | {late[int(n * 0.99)] * 1e3:.1f} ms | {late[-1] * 1e3:.1f} ms "
          f"| {over} ({over / n:.1%}) |")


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
    ap.add_argument("which", nargs="*", metavar="BENCH", help="pingpong, jitter, gaps (default: all three)")
    which = ap.parse_args(argv).which or ["pingpong", "jitter", "gaps"]
    for w in which:
        if w not in ("pingpong", "jitter", "gaps"):
            ap.error(f"unknown benchmark {w!r}; choose from pingpong, jitter, gaps")
    print(f"machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f} at start")
    for name in which:
        {"pingpong": pingpong, "jitter": jitter, "gaps": gaps}[name]()


if __name__ == "__main__":
    main()
