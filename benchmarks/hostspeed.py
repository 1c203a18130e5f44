"""How fast this host runs our kind of code right now: two fixed workloads, timed.

The SITL's cost is Python per state and per tick, and a shared guest's speed for it can
move by 2x within an hour with nothing else of ours running (2026-12-24: a 3-vehicle
lockstep flight cost 0.062 CPU s per simulated s at 16:33 UTC and 0.132 at 17:21; the
guest's steal time stayed near zero, so neither the load average nor ``/proc/stat`` showed
it). The SITL benchmarks print these figures at the start and the end of a table, so that a
table from one hour or host can be set beside another's with what the host was doing.

- The Python index: a single-threaded loop of the kind of work a companion does per
  message (attribute reads and writes, small tuples, a dict lookup, float arithmetic,
  calls), in millions of its steps per second (median of 5, with the range).
- A loopback UDP round trip between two processes asleep in ``select``, where the
  scheduler puts them (``bench_wait.py pingpong``): a lockstep tick is a chain of such
  wake-ups, and on a virtual machine their cost is partly the hypervisor's.

Run alone: ``python benchmarks/hostspeed.py [--repeats 5]``. Not a test.
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


class _State:
    __slots__ = ("x", "y", "vx", "vy", "seen")

    def __init__(self):
        self.x = self.y = self.vx = self.vy = 0.0
        self.seen = {}


def _step(s: _State, k: int, dt: float) -> tuple[float, float]:
    ax = -0.5 * s.x - 0.1 * s.vx + (k % 7) * 1e-3
    ay = -0.5 * s.y - 0.1 * s.vy - (k % 5) * 1e-3
    s.vx += ax * dt
    s.vy += ay * dt
    s.x += s.vx * dt
    s.y += s.vy * dt
    s.seen[k & 31] = (s.x, s.y)
    return s.seen.get((k + 1) & 31, (0.0, 0.0))


def _workload(n: int) -> float:
    s = _State()
    acc = 0.0
    for k in range(n):
        a, b = _step(s, k, 0.01)
        acc += a - b
    return acc


def python_index(repeats: int = 5, n: int = 100_000) -> tuple[float, float, float]:
    """Millions of workload steps per second: (median, min, max) of ``repeats`` timings."""
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        _workload(n)
        rates.append(n / (time.perf_counter() - t0) / 1e6)
    return statistics.median(rates), min(rates), max(rates)


def wake_us(n: int = 1000) -> tuple[float, float]:
    """A loopback UDP round trip between two processes, the waiter asleep in ``select`` and
    both where the scheduler puts them (``bench_wait.py pingpong``): (median, p90) in us.
    Lockstep pays about two such wake-ups per vehicle and tick."""
    from bench_wait import round_trips

    rtt = round_trips(n)
    return rtt[n // 2] * 1e6, rtt[int(n * 0.9)] * 1e6


def index_text(repeats: int = 5) -> str:
    med, lo, hi = python_index(repeats)
    rt, rt90 = wake_us()
    return (f"host: Python index {med:.2f} M steps/s ({lo:.2f} - {hi:.2f}), loopback round trip between "
            f"two processes {rt:.0f} us (p90 {rt90:.0f}) (benchmarks/hostspeed.py)")


def main(argv=None) -> int:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5, help="timings of the Python workload (default 5)")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error(f"--repeats {args.repeats}: must be at least 1")
    print(index_text(args.repeats))
    return 0


if __name__ == "__main__":
    sys.exit(main())
