"""The companion's own cost per state, in process, against fleet size.

Run: ``.venv/bin/python benchmarks/bench_companion_step.py [--sizes 3 20] [--repeats 5]``.
Flies the in-process fleet of tests/fleet_harness.py (every vehicle's ``Companion``, the
frames between them encoded and decoded as on the wire, no loss, 100 Hz lockstep; for more
than 3 vehicles the deadline benchmark's polygon on a complete, normalised graph) for 2 s,
then times ``Companion.receive`` over 5 s: every message a vehicle receives (its state and
its neighbours' broadcasts), per state. No sockets, no processes: the figure a SITL
companion adds its links, wake-ups and the other processes' cache traffic to. Prints a
Markdown table (median of the repeats, with the range). Not a test: nothing asserts.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_sitl  # noqa: E402
from companion.config import Setup  # noqa: E402
from companion.model import Port  # noqa: E402
from fleet_harness import RadioFleet  # noqa: E402


def setup_for(n: int) -> Setup:
    """The deadline benchmark's scenario for ``n`` vehicles (paper-cyclic itself for 3)."""
    return Setup.load("paper-cyclic", bench_sitl.fleet_overrides(n) + ([f"vehicles.count={n}"] if n != 3 else []))


def per_state_us(n: int, warm_s: float = 2.0, timed_s: float = 5.0) -> float:
    """Microseconds of ``Companion.receive`` per state, summed over every message."""
    f = RadioFleet(setup_for(n), seed=0)
    f.run(warm_s)
    spent = [0.0]
    states = [0]

    def timed(fn):
        def receive(port, msg):
            t0 = time.perf_counter()
            out = fn(port, msg)
            spent[0] += time.perf_counter() - t0
            if port == Port.AUTOPILOT and msg.get_type() == "LOCAL_POSITION_NED":
                states[0] += 1
            return out
        return receive

    for c in f.comps:
        c.receive = timed(c.receive)
    f.run(timed_s)
    return 1e6 * spent[0] / states[0]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[3, 20])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    print("| vehicles | `Companion.receive` per state (us), median | range |")
    print("|---:|---:|---|")
    for n in args.sizes:
        runs = [per_state_us(n) for _ in range(args.repeats)]
        print(f"| {n} | {statistics.median(runs):.0f} | {min(runs):.0f} - {max(runs):.0f} |")


if __name__ == "__main__":
    main()
