"""A sweep directory: runs.csv (one row per run) and sweep.json (spec, grid, versions, timing).

runs.csv columns: one per swept key, named by the key (``radio.loss``), then ``seed``,
then the metrics of :data:`sim_bridge.runmetrics.DEFINITIONS` in that order (a
``distance_error_at_<T>s`` and ``cm_error_at_<T>s`` column per reference change inside the
runs). Numbers are
written with ``repr`` (they read back exactly), booleans as true/false, lists and tables
as JSON, a metric a run does not have as an empty cell.
"""

from __future__ import annotations

import csv
import io
import json
import math
import platform
import re
from importlib import metadata
from pathlib import Path
from typing import Sequence

from flightcore import metrics as fm

from . import runmetrics
from .output import remove_stale
from .sweep import Plan

RUNS_FILE = "runs.csv"
SWEEP_FILE = "sweep.json"
SWEEP_FIGURES = ("sweep_*.png", "table_by_*.md")  # what ``sim-bridge plot`` writes in a sweep directory
_AT = {"distance_error_at_<T>s": re.compile(r"^distance_error_at_(.+)s$"),
       "cm_error_at_<T>s": re.compile(r"^cm_error_at_(.+)s$")}


def _definition(column: str) -> str:
    for name, rx in _AT.items():
        if rx.match(column):
            return runmetrics.DEFINITIONS[name]
    return runmetrics.DEFINITIONS.get(column, "")


def metric_columns(rows: list[dict]) -> list[str]:
    """Metric names present in ``rows``, in DEFINITIONS order, checkpoints by time."""
    present = {k for r in rows for k in r}
    out = []
    for k in runmetrics.DEFINITIONS:
        if k in _AT:
            rx = _AT[k]
            at = {c: float(m.group(1)) for c in present if (m := rx.match(c))}
            out.extend(sorted(at, key=at.__getitem__))
        elif k in present:
            out.append(k)
    return out + sorted(present - set(out))


def cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if math.isnan(v) else ("inf" if v > 0 else "-inf"))
    if isinstance(v, (int, str)):
        return str(v)
    return json.dumps(v)


def runs_csv(plan: Plan, metrics: Sequence[dict | None]) -> str:
    """The header and a row per finished run (a None in ``metrics``: a run a stopped sweep
    did not finish, left out)."""
    cols = metric_columns([m for m in metrics if m is not None])
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([*plan.spec.keys, "seed", *cols])
    for (p, seed), m in zip(plan.rows, metrics):
        if m is not None:
            w.writerow([*(cell(v) for v in plan.points[p]), seed, *(cell(m.get(c)) for c in cols)])
    return buf.getvalue()


def versions() -> dict:
    out: dict[str, str | None] = {"python": platform.python_version()}
    for dist in ("quadformation", "numpy", "numba", "scipy", "dask", "distributed"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = None
    return out


def _atomic(path: Path, text: str) -> None:
    tmp = path.with_suffix(path.suffix + ".part")
    tmp.write_text(text)
    tmp.replace(path)


def write_sweep(out_dir: Path, plan: Plan, metrics: Sequence[dict | None], info: dict,
                spec_path: str | None) -> dict:
    """Write runs.csv and sweep.json into ``out_dir``; return the sweep.json content. A
    stopped sweep (None for the runs it did not finish, ``info["stopped"]``) writes the runs
    it finished; sweep.json's ``complete`` is false and ``n_runs_done`` counts them."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    done = [m for m in metrics if m is not None]
    cols = metric_columns(done)
    doc = {
        "spec_file": spec_path,
        "spec": plan.spec.as_dict(),
        "scenario": plan.spec.scenario,
        "grid": {k: list(v) for k, v in plan.spec.grid},
        "seeds": list(plan.spec.seeds),
        "n_points": len(plan.points),
        "n_runs": len(plan.rows),
        "n_runs_done": len(done),
        "complete": len(done) == len(plan.rows),
        "groups": [{"points": len(g), "runs": len(g) * len(plan.spec.seeds)} for g in plan.groups],
        "columns": [*plan.spec.keys, "seed", *cols],
        "metrics": {c: _definition(c) for c in cols},
        "metric_pairs": {"all_pairs_up_to_n": fm.ALL_PAIRS_MAX_N, "above": "graph edges + k nearest slots",
                         "k": fm.KNN_K, "settling_tolerance_m": runmetrics.SETTLING_TOL_M},
        "versions": versions(),
        **info,
    }
    remove_stale(out_dir, patterns=SWEEP_FIGURES)  # drawn from the runs.csv about to be replaced
    _atomic(out_dir / RUNS_FILE, runs_csv(plan, metrics))
    _atomic(out_dir / SWEEP_FILE, json.dumps(doc, indent=2))
    return doc


def read_runs(path: Path) -> tuple[list[str], list[list[str]]]:
    with open(path, newline="") as fh:
        r = csv.reader(fh)
        header = next(r, None)
        return header or [], [row for row in r]
