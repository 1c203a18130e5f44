"""Lockstep SITL speed of this tree against another checkout, alternated run by run.

Run: ``.venv/bin/python benchmarks/bench_sitl_ab.py --before DIR [--pairs 4] [--duration 60]
[--vehicles 3]``, where DIR is another checkout of the project (``git worktree add DIR REV``).
Each pair flies ``sim-bridge up --lockstep`` once from each tree (the order alternates from
pair to pair), the other tree's modules put first on ``PYTHONPATH`` for every process of its
runs, and numba's cache kept apart for it (``XDG_CACHE_HOME``, compiled by a 1 s flight
first that is not counted). Prints per run and then the medians: sim speed, the bridge's CPU per tick
(summary.json ``sitl.bridge_cpu_s``), a companion's CPU per state (the mean of the
companions' last log lines) and the wall time of ``up``; and the per-pair ratio of the
speeds. On a shared host only alternated pairs compare (docs/performance.md). With more than
3 vehicles the flights use the deadline benchmark's polygon (``bench_sitl.fleet_overrides``).
Not a test.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_sitl  # noqa: E402
from hostspeed import index_text  # noqa: E402


def fly(tree: Path | None, out: Path, n: int, duration_s: float, cache: Path) -> tuple[float, float, float, float]:
    """One lockstep flight from ``tree`` (None: this one); (speed, bridge us/tick, companion
    us/state, wall s)."""
    env = dict(os.environ)
    if tree is not None:
        env["PYTHONPATH"] = str(tree)
        env["XDG_CACHE_HOME"] = str(cache)
    sets = bench_sitl._fleet_args(n)
    cmd = [sys.executable, "-m", "sim_bridge.cli", "up", "--vehicles", str(n), "--scenario", "paper-cyclic",
           "--lockstep", "--duration", f"{duration_s:g}", "--out", str(out), "--gcs-url", bench_sitl.quiet_gcs_url(),
           *bench_sitl.own_ports(), *sets]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=tempfile.gettempdir(), timeout=1800)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {r.returncode}:\n{r.stderr[-2000:]}")
    s = json.loads((out / "summary.json").read_text())["sitl"]
    cpu = []
    for k in range(1, n + 1):
        line = [ln for ln in (out / f"companion-{k}.log").read_text().splitlines() if "CPU " in ln][-1]
        cpu.append(float(line.split("CPU ")[1].split(" s")[0]))
    ticks = s["ticks"]
    return s["sim_speed"], 1e6 * s["bridge_cpu_s"] / ticks, 1e6 * statistics.mean(cpu) / ticks, wall


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="bench_sitl_ab.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--before", required=True, type=Path, help="the other checkout (e.g. a git worktree)")
    ap.add_argument("--pairs", type=int, default=4)
    ap.add_argument("--duration", type=float, default=60.0, help="simulated seconds per flight")
    ap.add_argument("--vehicles", type=int, default=3)
    args = ap.parse_args(argv)
    if not (args.before / "sim_bridge" / "cli.py").is_file():
        ap.error(f"--before {args.before}: not a checkout of this project (no sim_bridge/cli.py)")
    probe = subprocess.run([sys.executable, "-c", "import companion, sim_bridge; print(sim_bridge.__file__)"],
                           env=dict(os.environ, PYTHONPATH=str(args.before)), cwd=tempfile.gettempdir(),
                           capture_output=True, text=True)
    if not Path(probe.stdout.strip()).resolve().is_relative_to(args.before.resolve()):
        ap.error(f"--before {args.before}: its modules are not the ones imported (got {probe.stdout.strip()!r})")
    res: dict[str, list] = {"before": [], "after": []}
    print(f"at the start: {index_text()}", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        cache = Path(tmp) / "cache-before"
        fly(args.before, Path(tmp) / "warm", args.vehicles, 1.0, cache)  # compiles its kernels; not counted
        for i in range(args.pairs):
            for tag in (("before", "after") if i % 2 == 0 else ("after", "before")):
                row = fly(args.before if tag == "before" else None, Path(tmp) / f"{tag}-{i}", args.vehicles,
                          args.duration, cache)
                res[tag].append(row)
                print(f"{tag:6s} speed {row[0]:.2f}x  bridge {row[1]:.0f} us/tick  companion {row[2]:.0f} us/state"
                      f"  wall {row[3]:.1f} s", flush=True)
    print(f"at the end: {index_text()}")
    print(f"\n{args.vehicles} vehicles, {args.duration:g} s lockstep, {args.pairs} pairs alternated\n")
    print("| tree | sim speed, median (range) | bridge CPU per tick | companion CPU per state | `up` wall time |")
    print("|---|---:|---:|---:|---:|")
    for tag in ("before", "after"):
        sp, br, co, wa = zip(*res[tag])
        print(f"| {tag} | {statistics.median(sp):.2f}x ({min(sp):.2f} - {max(sp):.2f}) "
              f"| {statistics.median(br):.0f} us | {statistics.median(co):.0f} us | {statistics.median(wa):.1f} s |")
    ratios = [a[0] / b[0] for a, b in zip(res["after"], res["before"])]
    print(f"\nspeed after / before per pair: median {statistics.median(ratios):.3f} "
          f"({', '.join(f'{r:.2f}' for r in ratios)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
