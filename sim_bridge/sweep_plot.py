"""PNG figures of a sweep directory: each metric against each swept key.

For every swept key K and metric M, ``sweep_<K>__<M>.png`` shows, at each value of K, the
median of M over every run with that value (all seeds and all values of the other keys)
and the 10-90% band. Numeric keys get a numeric axis and a shaded band, other keys one
position per value and error bars. Runs where M is nan (a formation that never settled)
are left out of the statistics and counted in the legend. Without swept keys the x axis
is the seed.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .plotting import DPI, FIGSIZE_IN, RunDirError  # noqa: E402
from .sweep_io import RUNS_FILE, SWEEP_FILE, read_runs  # noqa: E402

PLOT_METRICS = ("distance_error_end", "cm_error_end", "settling_s", "min_separation_m",
                "max_tilt_rad", "max_abs_tau", "slot_error_end", "distance_error_max")
UNITS = {"settling_s": "s", "max_tilt_rad": "rad", "max_abs_tau": "normalised"}


def is_sweep_dir(path: str | Path) -> bool:
    return (Path(path) / SWEEP_FILE).is_file()


def _number(text: str) -> float:
    if text == "":
        return math.nan
    try:
        return float(text)
    except ValueError:
        return {"true": 1.0, "false": 0.0}.get(text, math.nan)


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_-]+", "_", name)


def _stats(values: np.ndarray) -> tuple[float, float, float, int]:
    ok = values[np.isfinite(values)]
    if ok.size == 0:
        return math.nan, math.nan, math.nan, int(values.size)
    lo, med, hi = np.quantile(ok, [0.1, 0.5, 0.9])
    return float(med), float(lo), float(hi), int(values.size - ok.size)


def _figure(key: str, metric: str, xs: list[str], col: np.ndarray, keycol: list[str], title: str) -> plt.Figure:
    numeric = all(not math.isnan(_number(x)) and x not in ("true", "false") for x in xs)
    order = sorted(xs, key=_number) if numeric else xs
    pos = np.array([_number(x) for x in order]) if numeric else np.arange(len(order), dtype=float)
    stats = [_stats(col[np.array([k == x for k in keycol])]) for x in order]
    med, lo, hi = (np.array([s[i] for s in stats]) for i in range(3))
    missing = sum(s[3] for s in stats)
    fig, ax = plt.subplots(figsize=FIGSIZE_IN)
    label = "median" + (f" ({missing} runs with no value left out)" if missing else "")
    if numeric:
        ax.fill_between(pos, lo, hi, color="C0", alpha=0.25, label="10-90% of runs")
        ax.plot(pos, med, "o-", color="C0", lw=1.5, label=label)
        if len(pos) <= 12:
            ax.set_xticks(pos, order)  # every swept value, also where no run has a value
    else:
        ax.errorbar(pos, med, yerr=[med - lo, hi - med], fmt="o", color="C0", capsize=5,
                    label=f"{label}, bars 10-90%")
        ax.set_xticks(pos, order)
    unit = UNITS.get(metric, "m")
    ax.set_xlabel(key)
    ax.set_ylabel(f"{metric} [{unit}]")
    ax.set_title(title, fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def plot_sweep(sweep_dir: str | Path, out_dir: str | Path | None = None) -> list[Path]:
    """Write one PNG per (swept key, metric); return their paths."""
    sweep_dir = Path(sweep_dir)
    try:
        doc = json.loads((sweep_dir / SWEEP_FILE).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise RunDirError(f"{sweep_dir / SWEEP_FILE}: cannot read the sweep description ({exc})") from None
    runs = sweep_dir / RUNS_FILE
    if not runs.is_file():
        raise RunDirError(f"{runs}: file not found (a sweep directory needs {RUNS_FILE})")
    header, rows = read_runs(runs)
    if not rows:
        raise RunDirError(f"{runs}: no runs after the header")
    keys = [k for k in doc.get("grid", {}) if k in header] or ["seed"]
    metrics = [m for m in PLOT_METRICS if m in header] + sorted(
        h for h in header if h.startswith("distance_error_at_"))
    out = sweep_dir if out_dir is None else Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    seeds = len(doc.get("seeds", [])) or "?"
    paths = []
    for key in keys:
        kc = header.index(key)
        keycol = [r[kc] for r in rows]
        xs = list(dict.fromkeys(keycol))
        others = [k for k in keys if k != key and k != "seed"]
        title = (f"{doc.get('scenario', '')}: {len(rows)} runs, {seeds} seeds"
                 + (f", over {', '.join(others)}" if others else ""))
        for metric in metrics:
            col = np.array([_number(r[header.index(metric)]) for r in rows])
            fig = _figure(key, metric, xs, col, keycol, title)
            path = out / f"sweep_{_safe(key)}__{_safe(metric)}.png"
            fig.savefig(path, dpi=DPI)
            plt.close(fig)
            paths.append(path)
    return paths
