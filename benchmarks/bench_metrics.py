"""Fleet-scale batch runs end to end: `sim-bridge batch` beside `simulate()`, and peak memory.

Run: ``.venv/bin/python benchmarks/bench_metrics.py [--repeats 5] [--big 100000]``.

1. The 10,000-vehicle command of issue 10 (grid, chain, forced, 5 s at 1 kHz, output at
   1 Hz): the wall time of the whole process (start to files written) against the wall
   time of ``batch.simulate()`` on the same mission in a warm process, interleaved run
   by run so that a busy host slows both alike. Rate = vehicle-steps per wall second;
   the ratio end-to-end / simulate() is what the issue's 80% target is about.
2. 100,000 vehicles for 1 s: peak resident memory of the command (``ru_maxrss``).
3. ``--sweep``: a sweep of paper-cyclic (120 s, position noise, ``radio.loss`` x seeds)
   through each executor (in-process, a local Dask cluster of 2 workers), wall time of
   the whole command.

Prints medians and ratios (docs/performance.md quotes them). Not a test: nothing asserts.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_batch import machine  # noqa: E402

FLEET = ["--set", "formation.shape=grid", "--set", "formation.spacing=2", "--set", "topology.kind=chain",
         "--set", "topology.force=true", "--set", "sim.dt=0.001", "--set", "output.rate_hz=1"]


def command(n: int, duration: float, out: str) -> list[str]:
    exe = Path(sys.executable).with_name("sim-bridge")
    head = [str(exe)] if exe.exists() else [sys.executable, "-m", "sim_bridge.cli"]
    return head + ["batch", "--scenario", "paper-cyclic", "--set", f"vehicles.count={n}",
                   "--set", f"duration={duration}", *FLEET, "--out", out]


def run_command(cmd: list[str]) -> tuple[float, int]:
    """(wall s, peak RSS kB of that child) of one command."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return wall, after if after > before else -1  # ru_maxrss of children is a running max


SIMULATE = """
import sys, time
from flightcore import scenario
from sim_bridge import batch
ov = sys.argv[1:]
m = scenario.load('paper-cyclic', ov).resolve()
batch.simulate(m, duration=0.05)  # load the compiled kernel
for line in sys.stdin:
    t0 = time.perf_counter()
    r = batch.simulate(m)
    print(time.perf_counter() - t0, r.vehicle_steps, flush=True)
"""


def interleaved(n: int, duration: float, repeats: int) -> tuple[list[float], list[float], list[float], int]:
    """Alternate one simulate() in a warm helper process and one end-to-end command; also
    return simulate()'s own wall time inside each command (summary.json wall_time_s)."""
    sets = [a for a in FLEET if a != "--set"] + [f"vehicles.count={n}", f"duration={duration}"]
    helper = subprocess.Popen([sys.executable, "-c", SIMULATE, *sets], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True, cwd=ROOT)
    sims, e2e, inside, steps = [], [], [], 0
    try:
        with tempfile.TemporaryDirectory() as d:
            run_command(command(n, duration, d))  # warm the page cache and numba's cache
            for _ in range(repeats):
                helper.stdin.write("go\n")
                helper.stdin.flush()
                wall, steps_s = helper.stdout.readline().split()
                sims.append(float(wall))
                steps = int(steps_s)
                e2e.append(run_command(command(n, duration, d))[0])
                inside.append(json.loads((Path(d) / "summary.json").read_text())["wall_time_s"])
    finally:
        helper.stdin.close()
        helper.wait(timeout=60)
    return sims, e2e, inside, steps


SWEEP_SPEC = """
scenario = "paper-cyclic"
seeds = {seeds}
[set]
"noise.position_m" = 0.01
[grid]
"radio.loss" = [0.0, 0.1, 0.3, 0.5]
"""


def sweep_timings(seeds: int, repeats: int) -> None:
    exe = Path(sys.executable).with_name("sim-bridge")
    head = [str(exe)] if exe.exists() else [sys.executable, "-m", "sim_bridge.cli"]
    with tempfile.TemporaryDirectory() as d:
        spec = Path(d) / "spec.toml"
        spec.write_text(SWEEP_SPEC.format(seeds=seeds))
        for label, flags in (("in-process (--workers 0)", ["--workers", "0"]),
                             ("local Dask, 2 workers", ["--workers", "2"])):
            walls, inner = [], []
            for _ in range(repeats):
                t0 = time.perf_counter()
                subprocess.run(head + ["sweep", str(spec), "--out", d, *flags], check=True, capture_output=True)
                walls.append(time.perf_counter() - t0)
                inner.append(json.loads((Path(d) / "sweep.json").read_text())["timing"]["run_s"])
            runs = 4 * seeds
            print(f"  {label}: {runs} runs, command median {statistics.median(walls):.2f} s, running the runs "
                  f"median {statistics.median(inner):.2f} s ({runs / statistics.median(inner):.1f} runs/s)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--repeats-e2e", type=int, default=None, help="repeats of the end-to-end comparison "
                    "(default --repeats; 0 skips it and the memory run)")
    ap.add_argument("--n", type=int, default=10_000, help="vehicles of the end-to-end comparison")
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--big", type=int, default=100_000, help="vehicles of the memory run (0: skip)")
    ap.add_argument("--sweep", type=int, default=0, metavar="SEEDS", help="also time a sweep of 4 x SEEDS runs")
    args = ap.parse_args()
    args.repeats_e2e = args.repeats if args.repeats_e2e is None else args.repeats_e2e
    print(f"machine: {machine()}\n")
    if args.repeats_e2e == 0:
        return sweep_timings(args.sweep, args.repeats) if args.sweep else None
    sims, e2e, inside, steps = interleaved(args.n, args.duration, args.repeats_e2e)
    ms, me, mi = statistics.median(sims), statistics.median(e2e), statistics.median(inside)
    print(f"{args.n:,} vehicles, {args.duration:g} s at 1 kHz ({steps:,} vehicle-steps), "
          f"{args.repeats_e2e} interleaved runs:")
    print(f"  simulate() warm:     median {ms:.3f} s  ({steps / ms / 1e6:.2f} M vehicle-steps/s)  "
          f"runs {', '.join(f'{x:.2f}' for x in sims)}")
    print(f"  simulate() in the command (cold: loads the compiled kernel): median {mi:.3f} s "
          f"({steps / mi / 1e6:.2f} M vehicle-steps/s)  runs {', '.join(f'{x:.2f}' for x in inside)}")
    print(f"  sim-bridge batch:    median {me:.3f} s  ({steps / me / 1e6:.2f} M vehicle-steps/s)  "
          f"runs {', '.join(f'{x:.2f}' for x in e2e)}")
    ratios = [s / e for s, e in zip(sims, e2e)]
    print(f"  end to end / warm simulate() rate: {ms / me:.1%} of medians; per pair median "
          f"{statistics.median(ratios):.1%}; overhead median "
          f"{statistics.median(e - s for s, e in zip(sims, e2e)):.3f} s")
    own = [i / e for i, e in zip(inside, e2e)]
    print(f"  end to end / the command's own simulate() rate: per run median {statistics.median(own):.1%}; "
          f"time outside simulate() median {statistics.median(e - i for i, e in zip(inside, e2e)):.3f} s")
    if args.big:
        with tempfile.TemporaryDirectory() as d:
            wall, rss = run_command(command(args.big, 1.0, d))
        print(f"\n{args.big:,} vehicles, 1 s: wall {wall:.1f} s, peak RSS {rss / 1024:.0f} MiB")
    if args.sweep:
        print(f"\nsweep of paper-cyclic (120 s) over radio.loss x {args.sweep} seeds, {args.repeats} repeats:")
        sweep_timings(args.sweep, args.repeats)


if __name__ == "__main__":
    main()
