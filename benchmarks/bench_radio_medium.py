"""The emulated radio medium's cost per 10 ms tick against fleet size, alone.

Run: ``.venv/bin/python benchmarks/bench_radio_medium.py [--vehicles 3 20] [--repeats 5]``.
Drives ``sim_bridge.radio.RadioMedium`` (paper-cyclic's ``[radio]`` settings, plus a
ground-station node) as the bridge does at each lockstep tick: every vehicle's position, then
each vehicle's two-frame broadcast every tenth tick (in its own tick of the ten, 80-byte
frames), then the deliveries due. Prints the wall time per tick (best of the repeats of 500
ticks, after 200 ticks of warm-up) and the deliveries per tick. No sockets; inside the bridge
the same work costs more (its other work runs between the ticks). Not a test.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flightcore import scenario  # noqa: E402
from sim_bridge.radio import RadioConfig, RadioMedium  # noqa: E402

FRAME = bytes(range(80))


def per_tick_us(n: int, repeats: int, ticks: int = 500) -> tuple[float, float]:
    cfg = RadioConfig.from_dict(scenario.load("paper-cyclic").radio)
    medium = RadioMedium(cfg, [*range(1, n + 1), 255], seed=1)
    k0 = 0

    def run(count: int) -> int:
        nonlocal k0
        delivered = 0
        for k in range(k0, k0 + count):
            t = k * 0.01
            for i in range(1, n + 1):
                medium.set_position(i, [float(i), 0.0, 1.0])
            for i in range(1, n + 1):
                if (k + i) % 10 == 0:
                    medium.send(i, FRAME, t)
                    medium.send(i, FRAME, t)
            delivered += len(medium.poll(t))
        k0 += count
        return delivered

    run(200)
    best, delivered = float("inf"), 0
    for _ in range(repeats):
        t0 = time.perf_counter()
        delivered = run(ticks)
        best = min(best, time.perf_counter() - t0)
    return 1e6 * best / ticks, delivered / ticks


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="bench_radio_medium.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicles", type=int, nargs="+", default=[3, 20])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    print("| vehicles | medium, us per tick (best of repeats) | deliveries per tick |")
    print("|---:|---:|---:|")
    for n in args.vehicles:
        us, d = per_tick_us(n, args.repeats)
        print(f"| {n} | {us:.0f} | {d:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
