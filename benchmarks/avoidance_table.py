"""The collision-avoidance table of docs/reproduction.md (Collision avoidance).

Runs ``sim-bridge batch`` on each case with the avoidance (the default) and with
``--set safety.min_separation=0``, and prints one markdown row per run from its
summary.json: the closest approach (3-D, every sample), the CM and distance errors at the
checkpoints, the peak |roll|, |pitch| and tilt, the settling time (summary.json's ``settling_s``: the distance
error below 0.05 m for good, after the last reference change) and the simulated check's.

    python benchmarks/avoidance_table.py [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
from pathlib import Path

from sim_bridge import cli

HERE = Path(__file__).resolve().parent
CASES = [("paper-chain", "paper-chain"), ("paper-cyclic", "paper-cyclic"),
         ("triangle -> line-y", str(HERE / "avoidance" / "triangle-to-line.toml")),
         ("line-y of 4 reversing", str(HERE / "avoidance" / "line-reversal.toml")),
         ("10-gon from a random start", str(HERE / "avoidance" / "polygon10-random.toml"))]


def _f(v, fmt):
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt)


def row(label: str, scenario: str, on: bool, out: Path) -> str:
    d = out / f"{label.replace(' ', '_').replace('>', '')}_{'on' if on else 'off'}"
    argv = ["batch", "--scenario", scenario, "--out", str(d)] + ([] if on else ["--set", "safety.min_separation=0"])
    assert cli.main(argv) == 0, argv
    s = json.loads((d / "summary.json").read_text())
    cps = s["checkpoints"]
    cp = "; ".join(f"{c['t']:.2f} s: {_f(c.get('cm_error_m'), '.4f')} / {_f(c.get('distance_error_m'), '.4f')}"
                   for c in cps)
    sim = s.get("simulated_check") or {}
    angle = max(s["max_abs_roll_rad"], s["max_abs_pitch_rad"])
    return (f"| {label} | {'on' if on else 'off'} | {s['min_separation_m']:.3f} | {cp} | {angle:.3f} | "
            f"{s['max_tilt_rad']:.3f} | {_f(s.get('settling_s'), '.1f')} | {_f(sim.get('settling_s'), '.1f')} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None, help="where the runs go (default: a temporary directory)")
    args = ap.parse_args(argv)
    out = args.out or Path(tempfile.mkdtemp(prefix="avoid-"))
    rows = [row(label, sc, on, out) for label, sc in CASES for on in (True, False)]
    print("| case | avoidance | min separation m | checkpoints: CM error m / distance error m | "
          "peak \\|roll\\|, \\|pitch\\| rad | peak tilt rad | settling s | simulated check settling s |")
    print("|---|---|---:|---|---:|---:|---:|---:|")
    print("\n".join(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
