"""Batch ``simulate()`` throughput of this tree against another checkout, alternated run by run.

Run: ``.venv/bin/python benchmarks/bench_batch_ab.py --before DIR [--pairs 3] [--cases
chain10k paper ...]``, where DIR is another checkout of the project (``git worktree add DIR
REV``). Each pair runs a fresh process from each tree (the other tree's modules first on
``PYTHONPATH``; numba's cache is keyed by the compiled sources, so each tree loads its own),
which loads the kernel with a short ``simulate()`` and then takes the best of two timed
``simulate()`` calls of the case (``record=False``: no trajectory kept; its set-up included,
some 40 ms at 10,000 vehicles). Prints vehicle-steps
per second per run, then per case the medians and the median of the per-pair ratios. On a
shared host only alternated pairs compare (docs/performance.md). Not a test.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

GRID = ["formation.shape=grid", "formation.spacing=2", "topology.force=true", "sim.link=ideal"]
CASES = {  # name: (overrides of paper-cyclic, runs)
    "chain10k": (["vehicles.count=10000", "topology.kind=chain", "duration=3", *GRID], 1),
    "cyclic10k": (["vehicles.count=10000", "topology.kind=cyclic", "duration=3", *GRID], 1),
    "cyclic1k": (["vehicles.count=1000", "topology.kind=cyclic", "duration=10", *GRID], 1),
    "paper": (["sim.link=ideal"], 1),
    "radio64": (["radio.loss=0.3", "duration=30"], 64),
}

CHILD = """
import sys, time
from flightcore import scenario
from sim_bridge import batch
runs = int(sys.argv[1])
m = scenario.load("paper-cyclic", sys.argv[2:]).resolve()
batch.simulate(m, duration=0.05, record=False, runs=runs)  # load (or compile) the kernel
best = float("inf")
for _ in range(2):
    t0 = time.perf_counter()
    r = batch.simulate(m, record=False, runs=runs)
    best = min(best, time.perf_counter() - t0)
print(r.vehicle_steps / best)
"""


def rate(tree: Path, case: str) -> float:
    """Vehicle-steps per second of one case in a fresh process running ``tree``'s code."""
    overrides, runs = CASES[case]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(tree), os.environ.get("PYTHONPATH")])))
    out = subprocess.run([sys.executable, "-c", CHILD, str(runs), *overrides], cwd=tree, env=env,
                         capture_output=True, text=True, check=True, timeout=900)
    return float(out.stdout.split()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--before", required=True, type=Path, help="the other checkout")
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    a = ap.parse_args()
    if a.pairs < 1:
        ap.error(f"--pairs {a.pairs}: at least 1")
    before = a.before.resolve()
    if not (before / "sim_bridge" / "kernel.py").is_file():
        ap.error(f"--before {a.before}: no checkout of this project there (no sim_bridge/kernel.py)")
    rows = []
    for case in a.cases:
        b_rates: list[float] = []
        a_rates: list[float] = []
        for k in range(a.pairs):
            order = [(before, b_rates), (ROOT, a_rates)]
            if k % 2:
                order.reverse()
            for tree, sink in order:
                sink.append(rate(tree, case))
            print(f"{case} pair {k + 1}: before {b_rates[-1] / 1e6:.2f} M, after {a_rates[-1] / 1e6:.2f} M "
                  "vehicle-steps/s", flush=True)
        ratio = statistics.median(x / y for x, y in zip(a_rates, b_rates))
        rows.append((case, statistics.median(b_rates), statistics.median(a_rates), ratio))
    print("\n| case | before (median) | after (median) | after / before (median of pairs) |")
    print("|---|---:|---:|---:|")
    for case, b, af, ratio in rows:
        print(f"| {case} | {b / 1e6:.2f} M | {af / 1e6:.2f} M | {ratio:.2f}x |")


if __name__ == "__main__":
    main()
