"""Slot synchronisation in real time with staggered start-up (docs/radio.md, Slot synchronisation).

For 3 and 10 vehicles, `sim-bridge up --realtime --stagger-start S` with
`companion.slot_sync` true and false (collisions modelled: `radio.collisions=true`): each
vehicle's slot phase error against vehicle 1's grid (radio.tlog, after every vehicle booted
and settled), and the radio's counters of summary.json (frames sent, delivered fraction,
CSMA failures, collisions).

    .venv/bin/python benchmarks/bench_slot_sync.py [--duration 20] [--stagger 0.37]
"""

from __future__ import annotations

import argparse
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_sitl import up  # noqa: E402

from sim_bridge import slotphase  # noqa: E402


def one(n: int, sync: bool, duration: float, stagger: float, out: Path) -> dict:
    args = ["--vehicles", str(n), "--scenario", "paper-cyclic", "--realtime", "--duration", repr(duration),
            "--stagger-start", repr(stagger), "--set", f"companion.slot_sync={'true' if sync else 'false'}",
            "--set", "radio.collisions=true"]
    if n != 3:
        args += ["--set", "formation.shape=polygon", "--set", f"formation.radius={max(1.0, n / 4):.2f}",
                 "--set", "topology.kind=complete", "--set", "law.normalise_consensus=true"]
    summ = up(args, out, timeout_s=600)
    settle = (n - 1) * stagger + 3.0  # every vehicle booted, 3 s to lock
    times = slotphase.broadcast_times(out / "radio.tlog", after_s=settle)
    errs = slotphase.summarise(slotphase.phase_errors(times, n, 100))
    nodes = {k: v for k, v in summ["sitl"]["radio"]["nodes"].items() if k != "255"}
    sent = sum(v["sent"] for v in nodes.values())
    delivered = sum(v["delivered"] for v in summ["sitl"]["radio"]["nodes"].values())
    return {"errs": errs, "sent": sent, "delivered": delivered / max(1, sent * n),
            "csma": sum(v["dropped_channel_access"] for v in nodes.values()),
            "collided": sum(v["lost_collision"] for v in summ["sitl"]["radio"]["nodes"].values()),
            "late_ticks": summ["sitl"].get("late_ticks")}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=20.0)
    p.add_argument("--stagger", type=float, default=0.37)
    p.add_argument("--sizes", default="3,10")
    a = p.parse_args(argv)
    print(f"{time.strftime('%Y-%m-%d')}, {platform.node()}, {platform.processor() or platform.machine()}; "
          f"real time, {a.duration:g} s, --stagger-start {a.stagger:g}")
    print("\n| vehicles | slot_sync | phase error median / p90, ms, per vehicle 2..N | worst median | frames sent "
          "| delivered | CSMA failures | collisions |")
    print("|---:|---|---|---:|---:|---:|---:|---:|")
    with tempfile.TemporaryDirectory() as tmp:
        for n in (int(x) for x in a.sizes.split(",")):
            for sync in (False, True):
                r = one(n, sync, a.duration, a.stagger, Path(tmp) / f"n{n}-{sync}")
                per = " ".join(f"{m:.0f}/{q:.0f}" for _, (m, q) in sorted(r["errs"].items()))
                worst = max(m for m, _ in r["errs"].values())
                print(f"| {n} | {str(sync).lower()} | {per} | {worst:.1f} | {r['sent']} | {r['delivered']:.1%} "
                      f"| {r['csma']} | {r['collided']} |", flush=True)


if __name__ == "__main__":
    main()
