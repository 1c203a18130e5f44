"""Re-measure the acceptance figures the docs quote, from the commands a user runs.

Not a test (it asserts nothing): it runs, from a fresh process each,

* ``sim-bridge batch`` on paper-cyclic and paper-chain, with the defaults (collision
  avoidance, no integrators on the paper model) and with ``--set safety.min_separation=0``
  (the paper's law, which docs/reproduction.md's claims table was measured with);
* ``sim-bridge up --lockstep`` (bridge + radio + 3 companion processes) on paper-cyclic
  for 120 s, with the defaults and with ``--set safety.min_separation=0`` (as
  docs/performance.md's SITL tables were measured);

and prints, per run, the figures docs/reproduction.md and docs/sitl.md quote: CM error and
distance error at the checkpoints (t = 59.95 s and 119.95 s), when the CM comes within
0.05 m of each reference, the largest |roll|, |pitch| and |tau|, the closest approach and
the settling time. ``--json FILE`` writes them too. The soak is benchmarks/soak.py.

    python benchmarks/acceptance.py --out runs/acceptance --json runs/acceptance.json
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from flightcore import metrics
from sim_bridge.plotting import load_run

CM_TOL_M = 0.05


def cm_entry_times(run: Path) -> list[float | None]:
    """For each reference leg of ``run``: the first sample time from which the CM stays
    within CM_TOL_M of that leg's (x, y) until the leg ends (None: never)."""
    d = load_run(run)
    refs = d.summary["references"]
    cx, cy = d.states["x"].mean(axis=1), d.states["y"].mean(axis=1)
    out: list[float | None] = []
    for k, ref in enumerate(refs):
        t_end = refs[k + 1]["t"] if k + 1 < len(refs) else None
        t_in = metrics.settling_time(d.t, np.hypot(cx - ref["x"], cy - ref["y"]), CM_TOL_M, ref["t"], t_end)
        out.append(None if math.isnan(t_in) else t_in)
    return out


def figures(run: Path) -> dict:
    s = json.loads((run / "summary.json").read_text())
    cps = {round(c["t"], 2): c for c in s["checkpoints"]}
    out = {"wall_s": None}
    for t in (59.95, 119.95):
        c = cps.get(t)
        out[f"cm_error_{t}"] = None if c is None else c["cm_error_m"]
        out[f"distance_error_{t}"] = None if c is None else c["distance_error_m"]
    out["cm_within_0.05_from_s"] = cm_entry_times(run)
    for k in ("max_abs_roll_rad", "max_abs_pitch_rad", "max_abs_tau_roll", "max_abs_tau_pitch",
              "min_separation_m", "settling_s", "max_tilt_rad"):
        out[k] = s.get(k)
    return out


def run(cmd: list[str], out: Path) -> dict:
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} exited {p.returncode}:\n{p.stderr[-2000:]}")
    f = figures(out)
    f["wall_s"] = wall
    return f


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="runs/acceptance", help="run directories go under here")
    ap.add_argument("--json", help="write the figures to this file")
    ap.add_argument("--no-sitl", action="store_true", help="batch runs only")
    args = ap.parse_args(argv)
    root = Path(args.out)
    bindir = Path(sys.executable).parent
    cases: list[tuple[str, list[str], Path]] = []
    for sc in ("paper-cyclic", "paper-chain"):
        for label, sets in (("defaults", []), ("min_separation=0", ["--set", "safety.min_separation=0"])):
            out = root / f"batch-{sc}-{label.replace('=', '')}"
            cases.append((f"batch {sc} {label}",
                          [str(bindir / "sim-bridge"), "batch", "--scenario", sc, "--out", str(out), *sets], out))
    if not args.no_sitl:
        for label, sets in (("defaults", []), ("min_separation=0", ["--set", "safety.min_separation=0"])):
            out = root / f"sitl-paper-cyclic-{label.replace('=', '')}"
            cases.append((f"sitl lockstep paper-cyclic {label}",
                          [str(bindir / "sim-bridge"), "up", "--vehicles", "3", "--scenario", "paper-cyclic",
                           "--lockstep", "--duration", "120", "--out", str(out), *sets], out))
    results = {}
    for name, cmd, out in cases:
        results[name] = r = run(cmd, out)
        legs = ", ".join("never" if t is None else f"{t:.2f} s" for t in r["cm_within_0.05_from_s"])
        print(f"{name}: CM error {r['cm_error_59.95']:.2g} / {r['cm_error_119.95']:.2g} m, "
              f"distance error {r['distance_error_59.95']:.4f} / {r['distance_error_119.95']:.4f} m "
              f"(t = 59.95 / 119.95 s); CM within 0.05 m from {legs}; "
              f"|roll| {r['max_abs_roll_rad']:.3f}, |pitch| {r['max_abs_pitch_rad']:.3f} rad; "
              f"|tau_roll| {r['max_abs_tau_roll']:.3f}, |tau_pitch| {r['max_abs_tau_pitch']:.3f}; "
              f"closest {r['min_separation_m']:.3f} m; settling {r['settling_s']:.2f} s; wall {r['wall_s']:.1f} s",
              flush=True)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
