"""PNG figures of a sweep directory: each metric against each swept key.

For every swept key K and metric M, ``sweep_<K>__<M>.png`` shows, at each value of K, the
median of M over every run with that value (all seeds and all values of the other keys)
and the 10-90% band. Numeric keys get a numeric axis and a shaded band, other keys one
position per value and error bars. Runs where M is nan (a formation that never settled)
are left out of the statistics and counted in the legend. Without swept keys the x axis
is the seed.

``by=KEY`` (``sim-bridge plot DIR --by KEY``): for every other swept key, one curve per
value of KEY in each figure (``sweep_<K>__<M>__by_<KEY>.png``), an overview of the CM and
distance errors at every checkpoint, the settling time and the peak tilt in one figure
(``sweep_<K>__by_<KEY>.png``), and ``table_by_<KEY>.md``: a Markdown table of each metric's
median (10-90%) per grid point. A key whose values are vectors (``wind.mean_mps``) is
drawn against their length.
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

from .output import refuse_non_files  # noqa: E402
from .plotting import DPI, FIGSIZE_IN, RunDirError, utf8_text  # noqa: E402
from .sweep_io import RUNS_FILE, SWEEP_FIGURES, SWEEP_FILE, read_runs  # noqa: E402

PLOT_METRICS = ("distance_error_end", "cm_error_end", "settling_s", "min_separation_m",
                "max_tilt_rad", "max_abs_tau", "slot_error_end", "distance_error_max", "coordination_error_end",
                "altitude_error_end")
AT_PREFIXES = ("distance_error_at_", "cm_error_at_")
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


def _vector_norm(text: str) -> float:
    """The length of a JSON list of numbers (a vector-valued key), else nan."""
    try:
        v = json.loads(text)
    except (ValueError, TypeError):
        return math.nan
    if isinstance(v, list) and v and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
        return float(np.linalg.norm(v))
    return math.nan


def _axis(xs: list[str]) -> tuple[list[str], np.ndarray | None, str]:
    """Order, numeric positions (None: categorical) and the kind ('', 'norm') of key values."""
    if all(not math.isnan(_number(x)) and x not in ("true", "false") for x in xs):
        order = sorted(xs, key=_number)
        return order, np.array([_number(x) for x in order]), ""
    norms = [_vector_norm(x) for x in xs]
    if all(not math.isnan(n) for n in norms) and len(set(norms)) == len(norms):
        order = sorted(xs, key=_vector_norm)
        return order, np.array([_vector_norm(x) for x in order]), "norm"
    return xs, None, ""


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


def _curves_by(ax, key: str, metric: str, by: str, keycol: list[str], bycol: list[str],
               col: np.ndarray) -> int:
    """Draw ``metric`` against ``key`` on ``ax``, one curve (median, 10-90% band) per value of
    ``by``; returns the runs without a value (left out)."""
    order, pos, kind = _axis(list(dict.fromkeys(keycol)))
    if pos is None:
        pos = np.arange(len(order), dtype=float)
    border, _, _ = _axis(list(dict.fromkeys(bycol)))
    missing = 0
    for c, bv in enumerate(border):
        sel = np.array([b == bv for b in bycol])
        stats = [_stats(col[sel & np.array([k == x for k in keycol])]) for x in order]
        med, lo, hi = (np.array([s[i] for s in stats]) for i in range(3))
        missing += sum(s[3] for s in stats)
        colour = f"C{c % 10}"
        ax.fill_between(pos, lo, hi, color=colour, alpha=0.2)
        ax.plot(pos, med, "o-", color=colour, lw=1.5, label=f"{by} = {bv}: median, 10-90% band")
    if len(pos) <= 12:
        ax.set_xticks(pos, [f"{p:g}" for p in pos] if kind == "norm" else order)
    ax.set_xlabel(f"|{key}| (length)" if kind == "norm" else key)
    ax.set_ylabel(f"{metric} [{UNITS.get(metric, 'm')}]")
    ax.grid(True, alpha=0.3)
    return missing


def _figure_by(key: str, metric: str, by: str, keycol: list[str], bycol: list[str], col: np.ndarray,
               title: str) -> plt.Figure:
    """``metric`` against ``key``, one curve (median, 10-90% band) per value of ``by``."""
    fig, ax = plt.subplots(figsize=FIGSIZE_IN)
    missing = _curves_by(ax, key, metric, by, keycol, bycol, col)
    ax.set_title(title + (f"; {missing} runs with no value left out" if missing else ""), fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def _overview_by(key: str, metrics: list[str], by: str, keycol: list[str], bycol: list[str],
                 cols: dict, title: str) -> plt.Figure:
    """Several metrics against ``key`` in one figure (2 columns), curves by ``by``."""
    nrows = (len(metrics) + 1) // 2
    fig, axes = plt.subplots(nrows, 2, figsize=(FIGSIZE_IN[0] * 1.6, FIGSIZE_IN[1] * 0.75 * nrows), squeeze=False)
    for ax, metric in zip(axes.flat, metrics):
        missing = _curves_by(ax, key, metric, by, keycol, bycol, cols[metric])
        ax.set_title(metric + (f" ({missing} runs: never)" if missing else ""), fontsize=9)
        if "tilt" not in metric and "settling" not in metric:
            ax.set_yscale("symlog", linthresh=0.01)  # errors: mm to metres on one axis
            ax.set_ylim(bottom=0.0)
    for ax in list(axes.flat)[len(metrics):]:
        ax.set_visible(False)
    axes.flat[0].legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def _table_by(keys: list[str], by: str, header: list[str], rows: list[list[str]], metrics: list[str]) -> str:
    """Markdown: one row per grid point (values of ``keys``), each metric's median (10-90%)."""
    kc = [header.index(k) for k in keys]
    points = list(dict.fromkeys(tuple(r[c] for c in kc) for r in rows))
    order = {k: _axis(list(dict.fromkeys(r[header.index(k)] for r in rows)))[0] for k in keys}
    points.sort(key=lambda p: [order[k].index(v) for k, v in zip(keys, p)])
    lines = ["| " + " | ".join(keys + [f"{m}" for m in metrics]) + " |",
             "|" + "---|" * (len(keys) + len(metrics))]
    for p in points:
        sel = [r for r in rows if tuple(r[c] for c in kc) == p]
        cells = []
        for m in metrics:
            med, lo, hi, miss = _stats(np.array([_number(r[header.index(m)]) for r in sel]))
            if math.isnan(med):
                cells.append("- (never)" if miss else "-")
            else:
                cells.append(f"{med:.3g} ({lo:.3g}-{hi:.3g})" + (f", {miss} never" if miss else ""))
        lines.append("| " + " | ".join(list(p) + cells) + " |")
    return "\n".join(lines) + "\n"


def plot_sweep(sweep_dir: str | Path, out_dir: str | Path | None = None, by: str | None = None) -> list[Path]:
    """Write one PNG per (swept key, metric); return their paths. With ``by`` (a swept key):
    one curve per value of ``by`` in each figure, and ``table_by_<by>.md`` (module docstring)."""
    sweep_dir = Path(sweep_dir)
    try:
        doc = json.loads((sweep_dir / SWEEP_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:  # (not JSON, or not UTF-8 text)
        raise RunDirError(f"{sweep_dir / SWEEP_FILE}: cannot read the sweep description ({exc})") from None
    if not isinstance(doc, dict):
        raise RunDirError(f"{sweep_dir / SWEEP_FILE}: expected a JSON object, got {type(doc).__name__}")
    for name, kind, noun in (("grid", dict, "object"), ("seeds", list, "list")):
        if name in doc and not isinstance(doc[name], kind):
            raise RunDirError(f"{sweep_dir / SWEEP_FILE}: {name!r} = {doc[name]!r}, expected a JSON {noun}")
    runs = sweep_dir / RUNS_FILE
    if not runs.is_file():
        raise RunDirError(f"{runs}: file not found (a sweep directory needs {RUNS_FILE})")
    with utf8_text(runs, "a CSV file"):
        header, rows = read_runs(runs)
    if not header:
        raise RunDirError(f"{runs}: empty file, expected a CSV header line")
    absent = [k for k in [*doc.get("grid", {}), "seed"] if k not in header]
    if absent:  # (a swept key's column missing: its figures would silently not be drawn)
        raise RunDirError(f"{runs}: no column {', '.join(absent)} (header {','.join(header)}): "
                          f"{RUNS_FILE} has a column per swept key of {SWEEP_FILE} and the seed")
    if not rows:
        raise RunDirError(f"{runs}: no runs after the header")
    ragged = next((k for k, r in enumerate(rows) if len(r) != len(header)), None)
    if ragged is not None:
        raise RunDirError(f"{runs}: row {ragged + 1} has {len(rows[ragged])} fields where the header has "
                          f"{len(header)} (a truncated or edited file?)")
    n_runs = doc.get("n_runs_done", doc.get("n_runs"))  # (a stopped sweep wrote the runs it finished)
    if isinstance(n_runs, int) and len(rows) != n_runs:
        raise RunDirError(f"{runs}: {len(rows)} runs where {SWEEP_FILE} says {n_runs} (a truncated or "
                          "edited file?)")
    keys = [k for k in doc.get("grid", {}) if k in header] or ["seed"]
    metrics = [m for m in PLOT_METRICS if m in header] + sorted(
        h for h in header if h.startswith(AT_PREFIXES))
    if by is not None and by not in keys:
        raise RunDirError(f"--by {by}: not a swept key of this sweep (swept: {', '.join(keys)})")
    out = sweep_dir if out_dir is None else Path(out_dir)
    refuse_non_files(out, patterns=SWEEP_FIGURES)  # (before any figure: not half of them drawn)
    out.mkdir(parents=True, exist_ok=True)
    n_seeds = len(doc.get("seeds", []))
    seeds = f"{n_seeds} seed{'s' if n_seeds != 1 else ''}" if n_seeds else "? seeds"
    paths = []
    if by is not None:
        bycol = [r[header.index(by)] for r in rows]
        for key in [k for k in keys if k != by] or [by]:
            keycol = [r[header.index(key)] for r in rows]
            title = f"{doc.get('scenario', '')}: {len(rows)} runs, {seeds}"
            for metric in metrics:
                col = np.array([_number(r[header.index(metric)]) for r in rows])
                fig = _figure_by(key, metric, by, keycol, bycol, col, title)
                path = out / f"sweep_{_safe(key)}__{_safe(metric)}__by_{_safe(by)}.png"
                fig.savefig(path, dpi=DPI)
                plt.close(fig)
                paths.append(path)
            at = sorted((h for h in header if h.startswith(AT_PREFIXES)), key=lambda h: (h.split("_at_")[1], h))
            over = [m for m in at + ["cm_error_end", "distance_error_end", "settling_s", "max_tilt_rad"]
                    if m in header]
            if over:
                cols = {m: np.array([_number(r[header.index(m)]) for r in rows]) for m in over}
                fig = _overview_by(key, over, by, keycol, bycol, cols, title)
                path = out / f"sweep_{_safe(key)}__by_{_safe(by)}.png"
                fig.savefig(path, dpi=DPI)
                plt.close(fig)
                paths.append(path)
        table = out / f"table_by_{_safe(by)}.md"
        table.write_text(_table_by([k for k in keys if k != by] + [by], by, header, rows, metrics))
        paths.append(table)
        return paths
    for key in keys:
        kc = header.index(key)
        keycol = [r[kc] for r in rows]
        xs = list(dict.fromkeys(keycol))
        others = [k for k in keys if k != key and k != "seed"]
        title = (f"{doc.get('scenario', '')}: {len(rows)} runs, {seeds}"
                 + (f", over {', '.join(others)}" if others else ""))
        for metric in metrics:
            col = np.array([_number(r[header.index(metric)]) for r in rows])
            fig = _figure(key, metric, xs, col, keycol, title)
            path = out / f"sweep_{_safe(key)}__{_safe(metric)}.png"
            fig.savefig(path, dpi=DPI)
            plt.close(fig)
            paths.append(path)
    return paths
