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

    python benchmarks/bench_startup.py [--repeats 7]

Prints a Markdown table of medians and ranges (docs/performance.md). Run it with the disk
cache warm (any earlier run of the law fills it).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys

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


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="bench_startup.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=7, help="fresh processes per variant (default 7)")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error(f"--repeats {args.repeats}: must be at least 1")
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


if __name__ == "__main__":
    main()
