"""Markdown table of a sweep's runs.csv: median (10-90%) of metrics per grid point.

    .venv/bin/python benchmarks/sweep_table.py DIR [METRIC ...]

Default metrics: distance_error_at_60s, distance_error_end, settling_s, max_tilt_rad.
A nan settling (never settled) counts as +inf in the median.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

import numpy as np

DEFAULT = ("distance_error_at_60s", "distance_error_end", "settling_s", "max_tilt_rad")


def _num(v: str) -> float:
    try:
        return float(v)
    except ValueError:
        return math.nan


def table(run_dir: Path, metrics=DEFAULT) -> str:
    spec = json.loads((run_dir / "sweep.json").read_text())
    keys = list(spec["spec"]["grid"]) if "spec" in spec else list(spec["grid"])
    rows = list(csv.DictReader(open(run_dir / "runs.csv")))
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault(tuple(r[k] for k in keys), []).append(r)
    head = "| " + " | ".join(keys + [f"{m}: median (10-90%)" for m in metrics]) + " | runs |"
    out = [head, "|" + "---|" * (len(keys) + len(metrics) + 1)]
    for g, rs in groups.items():
        cells = list(g)
        for m in metrics:
            v = np.array([_num(r[m]) for r in rs])
            if m == "settling_s":
                v = np.where(np.isnan(v), np.inf, v)
            with np.errstate(invalid="ignore"):
                lo, med, hi = np.percentile(v, [10, 50, 90])
            cells.append(f"{med:.4g} ({lo:.4g}-{hi:.4g})")
        out.append("| " + " | ".join(cells + [str(len(rs))]) + " |")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir")
    ap.add_argument("metrics", nargs="*", default=list(DEFAULT))
    a = ap.parse_args(argv)
    print(table(Path(a.dir), a.metrics))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
