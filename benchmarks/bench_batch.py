"""Batch-engine benchmarks: vehicle-steps per second, and the paper scenario end to end.

Run: ``.venv/bin/python benchmarks/bench_batch.py [--quick]``. Prints a Markdown table
(median of repeats) that docs/performance.md quotes. Not a test: nothing here asserts.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from flightcore import scenario  # noqa: E402
from sim_bridge import batch  # noqa: E402


def throughput(n: int, duration: float, repeats: int, kind: str = "cyclic") -> tuple[float, float]:
    """Median vehicle-steps/s and wall s of simulate() for n vehicles (setup included)."""
    ov = [f"vehicles.count={n}", "formation.shape='grid'", "formation.spacing=2.0",
          f"topology.kind='{kind}'", "topology.force=true", f"duration={duration}"]
    if n == 3:
        ov = [f"duration={duration}"]
    walls = []
    steps = 0
    for _ in range(repeats):
        t0 = time.perf_counter()
        m = scenario.load("paper-cyclic", ov).resolve()
        r = batch.simulate(m, record=False)
        walls.append(time.perf_counter() - t0)
        steps = r.vehicle_steps
    w = statistics.median(walls)
    return steps / w, w


def paper_end_to_end(repeats: int) -> list[float]:
    """Wall time of the `sim-bridge batch` command for paper-cyclic, files written."""
    exe = Path(sys.executable).with_name("sim-bridge")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "sim_bridge.cli"]
    out = []
    with tempfile.TemporaryDirectory() as d:
        for _ in range(repeats):
            t0 = time.perf_counter()
            subprocess.run(cmd + ["batch", "--scenario", "paper-cyclic", "--out", d], check=True,
                           capture_output=True)
            out.append(time.perf_counter() - t0)
    return out


def machine() -> str:
    cpu = "unknown CPU"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import numba
    import numpy

    return (f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy {numpy.__version__}, "
            f"numba {numba.__version__} ({numba.get_num_threads()} threads)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="shorter runs, 1 repeat")
    args = ap.parse_args()
    rep = 1 if args.quick else 3
    print(f"machine: {machine()}\n")
    # warm the JIT cache so compile time is not measured
    batch.simulate(scenario.load("paper-cyclic", ["duration=0.1"]).resolve())
    print("| vehicles | simulated s | physics steps (1 kHz) | wall s (median) | vehicle-steps/s |")
    print("|---:|---:|---:|---:|---:|")
    plan = [(3, 120.0), (100, 60.0), (1000, 20.0), (10_000, 5.0)]
    if args.quick:
        plan = [(3, 30.0), (100, 10.0), (1000, 2.0), (10_000, 1.0)]
    for n, dur in plan:
        vps, wall = throughput(n, dur, rep)
        print(f"| {n:,} | {dur:g} | {int(dur * 1000):,} | {wall:.3f} | {vps / 1e6:.2f} M |")
    e2e = paper_end_to_end(3 if args.quick else 5)
    print(f"\npaper-cyclic `sim-bridge batch` end to end (120 s at 1 kHz, files written): "
          f"median {statistics.median(e2e):.2f} s over {len(e2e)} runs (min {min(e2e):.2f}, max {max(e2e):.2f})")


if __name__ == "__main__":
    main()
