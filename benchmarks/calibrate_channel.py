"""Measure the batch engine's channel-access curves on the event-driven 802.15.4 medium.

    .venv/bin/python benchmarks/calibrate_channel.py [--duration S] [--seeds K]

Runs :func:`sim_bridge.channel.calibrate` (the companion's message set and slots on a 10 ms
control clock, signed MAVLink 2) for 2-30 nodes at 5, 10 and 20 Hz, with broadcast slots
(staggered) and without (synchronised), and prints (load, access probability) and
(nodes, access probability): the tables ``STAGGERED`` and ``SYNCHRONISED`` of
``sim_bridge/channel.py`` were taken from this output (docs/radio.md, Batch).
"""

from __future__ import annotations

import argparse
import statistics

from sim_bridge import channel

NODES = (2, 3, 4, 6, 8, 10, 12, 15, 20, 30)
RATES = (5.0, 10.0, 20.0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0, help="simulated seconds per point (default 20)")
    ap.add_argument("--seeds", type=int, default=1, help="medium seeds per point (default 1)")
    a = ap.parse_args(argv)
    for slots in (True, False):
        print(f"\nbroadcast slots {'on (staggered)' if slots else 'off (synchronised)'}")
        print("| nodes | rate Hz | offered load | access (medium) | access (batch curve) |")
        print("|---:|---:|---:|---:|---:|")
        for rate in RATES:
            for n in NODES:
                runs = [channel.calibrate(n, rate, slots, a.duration, seed) for seed in range(a.seeds)]
                load = runs[0][0]
                acc = statistics.mean(r[1] for r in runs)
                model = (channel.access_staggered(load) if slots else channel.access_synchronised(n, load))
                print(f"| {n} | {rate:g} | {load:.2f} | {acc:.4f} | {float(model):.4f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
