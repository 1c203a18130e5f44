"""Start-up cost of a process that flies the law: imports and the first load of the compiled law.

Every process of a SITL fleet (the bridge, each companion, the console's preview) and every
``sim-bridge batch`` pays this once: at 20 vehicles, 21 processes pay it together on two
cores. Each sample is a fresh interpreter that imports what a companion imports, then
loads the compiled law from numba's disk cache (what ``Companion.warm_up`` does), and
reports its CPU and wall time for each phase.

Two variants, alternated run by run:

* ``as shipped``: ``flightcore._compile`` spares the process numba's BLAS probe (the import
  of ``scipy.linalg`` at the first compile or cache load);
* ``numba's probe``: the same with ``numba.np.arraymath`` imported first, so numba's own
  probe runs as it would without that step.

With ``--up N`` it also times ``sim-bridge up --vehicles N --lockstep --duration 1`` end to
end, by phase from its output lines: the start (``up`` itself, the bridge and the
companions loading, the bridge's simulated check: to ``serve``'s banner), the flight with
its files, and the stop (the last file written to ``up``'s exit: every process stopped).
N > 3 flies the deadline benchmark's polygon (benchmarks/bench_sitl.py).

    python benchmarks/bench_startup.py [--repeats 7] [--up 3 --up 20]

Prints Markdown tables of medians and ranges (docs/performance.md). Run it with the disk
cache warm (any earlier run of the law fills it).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_sitl  # noqa: E402  (the deadline scenario, the stack's ports)

PROBE = r"""
import json, sys, time
c0, w0 = time.process_time(), time.perf_counter()
if {numba_probe}:
    import numba.np.arraymath  # numba's BLAS probe runs now (scipy.linalg imported)
import numpy as np
from companion import cli, runner, vehicle  # what a companion process imports
from flightcore import law, step
c1, w1 = time.process_time(), time.perf_counter()
law.wrap_pi(7.0)  # the first call loads the compiled law from the disk cache
table = np.full((1, step.NB_LEN), np.nan)
step.entry_fresh(table, 0, 0.0, 1.0)
c2, w2 = time.process_time(), time.perf_counter()
print(json.dumps({{"import_cpu": c1 - c0, "load_cpu": c2 - c1, "wall": w2 - w0,
                  "linalg": "scipy.linalg" in sys.modules}}))
"""

VARIANTS = (("as shipped", False), ("numba's probe", True))


def sample(numba_probe: bool) -> dict:
    p = subprocess.run([sys.executable, "-c", PROBE.format(numba_probe=numba_probe)], capture_output=True,
                       text=True, timeout=300)
    if p.returncode != 0:
        raise RuntimeError(p.stderr[-2000:])
    return json.loads(p.stdout.strip().splitlines()[-1])


def up_phases(n: int, out: Path) -> dict:
    """One ``sim-bridge up`` of n vehicles, 1 s lockstep: wall seconds per phase."""
    exe = Path(sys.executable).with_name("sim-bridge")
    cmd = [str(exe), "up", "--vehicles", str(n), "--scenario", "paper-cyclic", "--lockstep", "--duration", "1",
           "--out", str(out), "--gcs-url", bench_sitl.quiet_gcs_url(), *bench_sitl.own_ports(),
           *bench_sitl._fleet_args(n)]
    t0 = time.monotonic()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    marks: dict[str, float] = {}
    assert p.stdout is not None
    for line in p.stdout:
        now = time.monotonic() - t0
        if line.startswith("sim-bridge serve:") and f"{n} vehicles, lockstep" in line:
            marks["flight"] = now
        elif line.lstrip().startswith("wrote "):
            marks["written"] = now
    rc = p.wait(600)
    end = time.monotonic() - t0
    if rc != 0 or len(marks) != 2:
        raise RuntimeError(f"{' '.join(cmd)}: exit {rc}, phases seen {sorted(marks)}")
    return {"start": marks["flight"], "flight (1 s) and files": marks["written"] - marks["flight"],
            "stop": end - marks["written"], "end to end": end}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="bench_startup.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=7, help="fresh processes per variant (default 7)")
    ap.add_argument("--up", type=int, action="append", default=[], metavar="N",
                    help="also time `sim-bridge up` of N vehicles by phase (repeatable)")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error(f"--repeats {args.repeats}: must be at least 1")
    if any(n < 1 for n in args.up):
        ap.error(f"--up {min(args.up)}: must be at least 1 vehicle")
    sample(False)  # the disk cache filled, the files in the page cache
    runs: dict[str, list[dict]] = {name: [] for name, _ in VARIANTS}
    for _ in range(args.repeats):
        for name, probe in VARIANTS:
            runs[name].append(sample(probe))

    def cell(rows, key):
        v = sorted(r[key] for r in rows)
        return f"{statistics.median(v):.3f} s ({v[0]:.3f} - {v[-1]:.3f})"

    print(f"{args.repeats} fresh processes per variant, alternated; median (range)\n")
    print("| variant | imports, CPU | first law load, CPU | whole, wall | scipy.linalg imported |")
    print("|---|---:|---:|---:|---|")
    for name, _ in VARIANTS:
        rows = runs[name]
        linalg = {r["linalg"] for r in rows}
        print(f"| {name} | {cell(rows, 'import_cpu')} | {cell(rows, 'load_cpu')} | {cell(rows, 'wall')} "
              f"| {'yes' if linalg == {True} else 'no' if linalg == {False} else 'mixed'} |")
    for n in args.up:
        with tempfile.TemporaryDirectory() as tmp:
            rows = [up_phases(n, Path(tmp) / f"up-{k}") for k in range(args.repeats)]
        keys = list(rows[0])
        print(f"\n`sim-bridge up --vehicles {n} --lockstep --duration 1`, {args.repeats} runs; wall seconds, "
              "median (range)\n")
        print("| " + " | ".join(keys) + " |")
        print("|" + "---:|" * len(keys))
        print("| " + " | ".join(cell(rows, k) for k in keys) + " |")


if __name__ == "__main__":
    main()
