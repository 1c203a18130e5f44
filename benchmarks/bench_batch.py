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


RADIO = ["radio.loss=0.1", "radio.range_m=5.0"]  # 10% loss; at 2 m spacing ~20 nodes share a domain


def throughput(n: int, duration: float, repeats: int, kind: str = "cyclic", radio: bool = False,
               runs: int = 1, extra=()) -> tuple[float, float, float]:
    """(median vehicle-steps/s of simulate() on the wall clock, its median wall s, and
    vehicle-steps per CPU second of this process) for n vehicles x runs (setup included)."""
    ov = [f"vehicles.count={n}", "formation.shape='grid'", "formation.spacing=2.0",
          f"topology.kind='{kind}'", "topology.force=true", f"duration={duration}"]
    if n == 3:
        ov = [f"duration={duration}"]
    ov += (RADIO if radio else ([] if extra else ["sim.link='ideal'"])) + list(extra)
    m = scenario.load("paper-cyclic", ov).resolve()
    batch.simulate(m, duration=0.05, runs=runs, record=False)  # load the kernel for this shape
    walls, cpus = [], []
    steps = 0
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        m = scenario.load("paper-cyclic", ov).resolve()
        r = batch.simulate(m, record=False, runs=runs)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
        steps = r.vehicle_steps
    w = statistics.median(walls)
    return steps / w, w, steps / statistics.median(cpus)


def sweep_end_to_end(runs: int) -> float:
    """Wall time of `sim-bridge sweep` over ``runs`` seeds of paper-cyclic with 30% loss."""
    exe = Path(sys.executable).with_name("sim-bridge")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "sim_bridge.cli"]
    with tempfile.TemporaryDirectory() as d:
        spec = Path(d) / "spec.toml"
        spec.write_text(f'scenario = "paper-cyclic"\nseeds = {runs}\n[set]\n"radio.loss" = 0.3\n')
        t0 = time.perf_counter()
        subprocess.run(cmd + ["sweep", str(spec), "--out", str(Path(d) / "out")], check=True, capture_output=True)
        return time.perf_counter() - t0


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
    print("| vehicles | link | simulated s | wall s (median) | vehicle-steps/s | per CPU second |")
    print("|---:|---|---:|---:|---:|---:|")
    plan = [(3, 120.0), (100, 60.0), (1000, 20.0), (10_000, 5.0)]
    if args.quick:
        plan = [(3, 30.0), (100, 10.0), (1000, 2.0), (10_000, 1.0)]
    for n, dur in plan:
        for radio in (False, True):
            vps, wall, cpu = throughput(n, dur, rep, radio=radio)
            link = "radio (10% loss, range 5 m)" if radio else "ideal"
            print(f"| {n:,} | {link} | {dur:g} | {wall:.3f} | {vps / 1e6:.2f} M | {cpu / 1e6:.2f} M |", flush=True)
    n_runs = 100 if args.quick else 1000
    vps, wall, cpu = throughput(3, 120.0, 1, runs=n_runs, extra=["radio.loss=0.3"])
    print(f"\n{n_runs} runs of paper-cyclic (120 s, radio.loss=0.3) in one simulate(): {wall:.1f} s "
          f"({vps / 1e6:.1f} M vehicle-steps/s)")
    print(f"the same as `sim-bridge sweep` (seeds = {n_runs}, local Dask), process start to runs.csv: "
          f"{sweep_end_to_end(n_runs):.1f} s")
    e2e = paper_end_to_end(3 if args.quick else 5)
    print(f"\npaper-cyclic `sim-bridge batch` end to end (120 s at 1 kHz, files written): "
          f"median {statistics.median(e2e):.2f} s over {len(e2e)} runs (min {min(e2e):.2f}, max {max(e2e):.2f})")


if __name__ == "__main__":
    main()
