"""PNG figures of a batch run, reproducing the paper's Figs. 4-12 (Section 4.1).

A run directory holds ``trajectory.csv``, ``inputs.csv`` and ``summary.json`` (written by
the batch simulator; paper frame: x, y horizontal, z up; m, rad, s). :func:`load_run`
reads it into a :class:`RunData`; :func:`plot_run` writes one PNG per figure.

The paper calls the longitudinal torque tau_x (here ``tau_pitch``, tau_theta) and the
lateral one tau_y (here ``tau_roll``, tau_phi).
"""

from __future__ import annotations

import contextlib
import csv
import json
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless; selected before pyplot is imported

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from flightcore.errors import UsageError  # noqa: E402

TRAJECTORY_FILE = "trajectory.csv"
INPUTS_FILE = "inputs.csv"
SUMMARY_FILE = "summary.json"

TRAJECTORY_COLUMNS = ("t", "vehicle", "x", "y", "z", "roll", "pitch", "yaw", "vx", "vy", "vz")
INPUTS_LEADING_COLUMNS = ("t", "vehicle", "thrust", "tau_roll", "tau_pitch", "tau_yaw")
INPUTS_REQUIRED_EXTRA = ("u1x", "u1y")
SUMMARY_KEYS = ("scenario", "n_vehicles", "leader", "slots", "references", "saturation",
                "topology", "duration")
SATURATION_KEYS = ("torque_bound_pitch", "torque_bound_roll")

DURATION_TOL_S = 1e-3  # the last sample's t (written %.4f) against summary.json's duration
ATTITUDE_LIMIT_RAD = np.pi / 10.0
DPI = 110
FIGSIZE_IN = (7.0, 4.5)


class RunDirError(UsageError):
    """A run directory file is missing or malformed. The message names the file."""


@contextlib.contextmanager
def utf8_text(path: Path, expected: str):
    """Read ``path`` inside it: a file that is not UTF-8 text is a RunDirError naming the
    file, where it stopped and what was ``expected`` ("a CSV file", "JSON")."""
    try:
        yield
    except UnicodeDecodeError as exc:
        raise RunDirError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start}), expected {expected}") from None


@dataclass(frozen=True)
class RunData:
    """One run, reshaped by vehicle.

    t : (S,) sample times, s. states / inputs : column name -> (S, N) array, column j is
    vehicle j+1 (states: x, y, z m; roll, pitch, yaw rad; vx, vy, vz m/s; inputs: thrust,
    tau_roll, tau_pitch, tau_yaw, u1x, u1y and any extra columns of inputs.csv).
    summary : the parsed summary.json.
    """

    t: np.ndarray
    states: dict[str, np.ndarray]
    inputs: dict[str, np.ndarray]
    summary: dict

    @property
    def n_vehicles(self) -> int:
        return int(self.summary["n_vehicles"])

    @property
    def leader(self) -> int:
        """Leader number, 1-based."""
        return int(self.summary["leader"])


# ----------------------------------------------------------------------------- loading

def _read_header(path: Path) -> list[str]:
    if not path.is_file():
        raise RunDirError(f"{path}: file not found (a run directory needs {path.name})")
    with utf8_text(path, "a CSV file"), path.open(newline="", encoding="utf-8") as fh:
        header = next(csv.reader(fh), None)
    if not header:
        raise RunDirError(f"{path}: empty file, expected a CSV header line")
    return [h.strip() for h in header]


def _read_table(path: Path, header: list[str], n_veh: int) -> tuple[np.ndarray, np.ndarray]:
    """Read ``path`` and return (t (S,), data (S, N, C)) after checking the row order."""
    try:
        raw = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2, dtype=float)
    except ValueError as exc:
        raise RunDirError(f"{path}: non-numeric or ragged data row ({exc})") from None
    if raw.shape[0] == 0:
        raise RunDirError(f"{path}: no data rows after the header")
    if raw.shape[1] != len(header):
        raise RunDirError(f"{path}: rows have {raw.shape[1]} fields, header has {len(header)}")
    if raw.shape[0] % n_veh:
        raise RunDirError(f"{path}: {raw.shape[0]} rows is not a multiple of "
                          f"n_vehicles = {n_veh} (expected one row per vehicle per sample)")
    data = raw.reshape(-1, n_veh, raw.shape[1])
    vehicle = data[:, :, header.index("vehicle")]
    if not np.array_equal(vehicle, np.broadcast_to(np.arange(1, n_veh + 1), vehicle.shape)):
        raise RunDirError(f"{path}: rows must be sorted by t then vehicle, with vehicles "
                          f"numbered 1..{n_veh} in every sample")
    times = data[:, :, header.index("t")]
    if np.any(times != times[:, :1]):
        raise RunDirError(f"{path}: the rows of one sample carry different times t")
    return times[:, 0].copy(), data


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _read_summary(path: Path) -> dict:
    if not path.is_file():
        raise RunDirError(f"{path}: file not found (a run directory needs {path.name})")
    try:
        with utf8_text(path, "JSON"):
            summary = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise RunDirError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(summary, dict):
        raise RunDirError(f"{path}: expected a JSON object, got {type(summary).__name__}")
    missing = [k for k in SUMMARY_KEYS if k not in summary]
    if missing:
        raise RunDirError(f"{path}: missing key(s) {missing}; expected at least "
                          f"{list(SUMMARY_KEYS)}")
    sat = summary["saturation"]
    missing = [k for k in SATURATION_KEYS if not isinstance(sat, dict) or k not in sat]
    if missing:
        raise RunDirError(f"{path}: 'saturation' lacks {missing}")
    for k in SATURATION_KEYS + ("cm_gain_k", "cm_saturation"):
        if k in sat and not _is_number(sat[k]):
            raise RunDirError(f"{path}: 'saturation' {k!r} = {sat[k]!r}, expected a number")
    n_veh = summary["n_vehicles"]
    if not isinstance(n_veh, int) or n_veh < 1:
        raise RunDirError(f"{path}: 'n_vehicles' = {n_veh!r}, expected a positive integer")
    if not isinstance(summary["leader"], int) or not 1 <= summary["leader"] <= n_veh:
        raise RunDirError(f"{path}: 'leader' = {summary['leader']!r}, expected 1..{n_veh}")
    slots, refs = summary["slots"], summary["references"]
    if not isinstance(slots, list) or len(slots) != n_veh or any(
            not isinstance(s, list) or len(s) < 2 or len(s) != len(slots[0]) or not all(_is_number(c) for c in s)
            for s in slots):
        raise RunDirError(f"{path}: 'slots' must hold {n_veh} entries [x, y, z, yaw]")
    if not isinstance(refs, list) or not refs or any(
            not isinstance(r, dict) or not all(_is_number(r.get(k)) for k in ("t", "x", "y")) for r in refs):
        raise RunDirError(f"{path}: 'references' must be a non-empty list of "
                          "{t, x, y, z, yaw} entries")
    return summary


def load_run(run_dir: str | Path) -> RunData:
    """Read a run directory into a :class:`RunData` (arrays shaped (S, N) per column)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunDirError(f"{run_dir}: not a directory (expected a run directory holding "
                          f"{TRAJECTORY_FILE}, {INPUTS_FILE}, {SUMMARY_FILE})")
    summary = _read_summary(run_dir / SUMMARY_FILE)
    n_veh = summary["n_vehicles"]

    traj_path = run_dir / TRAJECTORY_FILE
    traj_header = _read_header(traj_path)
    if tuple(traj_header) != TRAJECTORY_COLUMNS:
        raise RunDirError(f"{traj_path}: header {','.join(traj_header)!r}, expected exactly "
                          f"{','.join(TRAJECTORY_COLUMNS)!r}")
    inp_path = run_dir / INPUTS_FILE
    inp_header = _read_header(inp_path)
    lead = tuple(inp_header[:len(INPUTS_LEADING_COLUMNS)])
    missing = [c for c in INPUTS_REQUIRED_EXTRA if c not in inp_header]
    if lead != INPUTS_LEADING_COLUMNS or missing:
        raise RunDirError(f"{inp_path}: header {','.join(inp_header)!r}, expected it to start "
                          f"{','.join(INPUTS_LEADING_COLUMNS)!r} and to contain "
                          f"{', '.join(INPUTS_REQUIRED_EXTRA)}")

    t, traj = _read_table(traj_path, traj_header, n_veh)
    duration = summary["duration"]
    if _is_number(duration) and abs(float(t[-1]) - duration) > DURATION_TOL_S:
        raise RunDirError(f"{traj_path}: the last sample is at t = {t[-1]:g} s, {SUMMARY_FILE}'s duration is "
                          f"{duration:g} s (a truncated file?)")
    t_in, inp = _read_table(inp_path, inp_header, n_veh)
    if t_in.shape != t.shape or not np.allclose(t_in, t):
        raise RunDirError(f"{inp_path}: sample times differ from {TRAJECTORY_FILE} "
                          f"({t_in.size} vs {t.size} samples); expected the same row order")
    states = {c: traj[:, :, k].copy() for k, c in enumerate(traj_header)
              if c not in ("t", "vehicle")}
    inputs = {c: inp[:, :, k].copy() for k, c in enumerate(inp_header)
              if c not in ("t", "vehicle")}
    return RunData(t=t, states=states, inputs=inputs, summary=summary)


# ----------------------------------------------------------------------------- helpers

def _label(run: RunData, i: int) -> str:
    """Legend label of vehicle column ``i`` (0-based)."""
    return f"vehicle {i + 1} (leader)" if i + 1 == run.leader else f"vehicle {i + 1}"


def _reference_steps(run: RunData, key: str) -> tuple[np.ndarray, np.ndarray]:
    """CM reference ``key`` as step vertices (times, values) for ``where='post'``."""
    refs = sorted(run.summary["references"], key=lambda r: float(r["t"]))
    t_end = max(float(run.t[-1]), float(refs[-1]["t"]))
    times = [float(r["t"]) for r in refs] + [t_end]
    values = [float(r[key]) for r in refs]
    return np.array(times), np.array(values + values[-1:])


def _change_indices(run: RunData) -> list[int]:
    """Sample index just before each reference change that falls inside the run."""
    out = []
    for r in run.summary["references"]:
        tc = float(r["t"])
        if run.t[0] < tc <= run.t[-1]:
            out.append(max(int(np.searchsorted(run.t, tc, side="left")) - 1, 0))
    return out


def _new_figure(run: RunData, title: str, nrows: int = 1, sharex: bool = True):
    height = FIGSIZE_IN[1] if nrows <= 2 else FIGSIZE_IN[1] * 1.4
    fig, axes = plt.subplots(nrows, 1, figsize=(FIGSIZE_IN[0], height), sharex=sharex,
                             squeeze=False)
    fig.suptitle(f"{title}  [{run.summary['scenario']}]", fontsize=11)
    return fig, list(axes[:, 0])


def _save(fig, path: Path) -> Path:
    for ax in fig.axes:
        ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _per_vehicle(ax, run: RunData, values: np.ndarray) -> None:
    for i in range(run.n_vehicles):
        ax.plot(run.t, values[:, i], color=f"C{i}", lw=1.3, label=_label(run, i))


def _bound_lines(ax, bound: float, label: str = "saturation bound") -> None:
    ax.axhline(bound, color="k", ls="--", lw=1.0, label=label)
    ax.axhline(-bound, color="k", ls="--", lw=1.0)


# ----------------------------------------------------------------------------- figures

def _fig_paths(run: RunData, path: Path) -> Path:
    """Fig. 4: x-y paths, start markers, formation snapshots, CM path and references."""
    fig, (ax,) = _new_figure(run, "Formation flight, 2-D view (Fig. 4)")
    x, y = run.states["x"], run.states["y"]
    for i in range(run.n_vehicles):
        ax.plot(x[:, i], y[:, i], color=f"C{i}", lw=1.3, label=_label(run, i))
        ax.plot(x[0, i], y[0, i], "o", color=f"C{i}", ms=6, mfc="none")
    ax.plot([], [], "o", color="0.3", mfc="none", label="start")
    slots = np.asarray(run.summary["slots"], dtype=float)
    order = np.argsort(np.arctan2(slots[:, 1], slots[:, 0]))  # polygon around the CM
    closed = np.append(order, order[0])
    for n, k in enumerate(_change_indices(run) + [run.t.size - 1]):
        ax.plot(x[k, closed], y[k, closed], "-", color="0.35", lw=1.0,
                label="formation (before reference change, final)" if n == 0 else None)
        ax.plot(x[k], y[k], "k.", ms=5)
    ax.plot(x.mean(axis=1), y.mean(axis=1), "k--", lw=1.0, label="CM path")
    refs = run.summary["references"]
    ax.plot([r["x"] for r in refs], [r["y"] for r in refs], "r*", ms=11, label="CM reference")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8, loc="best")
    return _save(fig, path)


def _fig_axis(run: RunData, path: Path, key: str, fig_no: int) -> Path:
    """Figs. 5-6: x_i(t) or y_i(t)."""
    fig, (ax,) = _new_figure(run, f"Formation over {key.upper()}-axis (Fig. {fig_no})")
    _per_vehicle(ax, run, run.states[key])
    ax.set_xlabel("t [s]")
    ax.set_ylabel(f"{key} [m]")
    ax.legend(fontsize=8)
    return _save(fig, path)


def _fig_cm(run: RunData, path: Path) -> Path:
    """Fig. 7: x_CM and y_CM against the piecewise-constant reference."""
    fig, axes = _new_figure(run, "Centre-of-mass tracking (Fig. 7)", nrows=2)
    for ax, key in zip(axes, ("x", "y")):
        ax.plot(run.t, run.states[key].mean(axis=1), "C0", lw=1.5, label=f"{key}_CM")
        rt, rv = _reference_steps(run, key)
        ax.step(rt, rv, where="post", color="C3", ls="--", lw=1.2, label=f"{key}_CM reference")
        ax.set_ylabel(f"{key}_CM [m]")
        ax.legend(fontsize=8)
    axes[-1].set_xlabel("t [s]")
    return _save(fig, path)


def _fig_coordination(run: RunData, path: Path) -> Path:
    """Fig. 8: (p_i - p_j) - (slot_i - slot_j) for every pair i < j, in x and in y."""
    fig, axes = _new_figure(run, "Coordination error (Fig. 8)", nrows=2)
    slots = np.asarray(run.summary["slots"], dtype=float)
    n = run.n_vehicles
    for ax, key, c in zip(axes, ("x", "y"), (0, 1)):
        p = run.states[key]
        for n_pair, (i, j) in enumerate((i, j) for i in range(n) for j in range(i + 1, n)):
            err = (p[:, i] - p[:, j]) - (slots[i, c] - slots[j, c])
            ax.plot(run.t, err, color=f"C{n_pair}", lw=1.2,
                    label=f"({key}{i + 1} - {key}{j + 1}) - d{i + 1}{j + 1}")
        ax.set_ylabel(f"{key} error [m]")
        ax.legend(fontsize=8, ncol=min(3, max(1, n * (n - 1) // 2)))
    axes[-1].set_xlabel("t [s]")
    return _save(fig, path)


def _fig_u1(run: RunData, path: Path, key: str, fig_no: int) -> Path:
    """Figs. 9-10: the leader's CM-tracking input u1x or u1y, eq (58)."""
    lead = run.leader - 1
    fig, (ax,) = _new_figure(run, f"{key} control of the leader, eq (58) (Fig. {fig_no})")
    ax.plot(run.t, run.inputs[key][:, lead], color=f"C{lead}", lw=1.3,
            label=_label(run, lead))
    sat = run.summary["saturation"]
    if "cm_gain_k" in sat and "cm_saturation" in sat:
        bound = run.n_vehicles * float(sat["cm_gain_k"]) * float(sat["cm_saturation"])
        _bound_lines(ax, bound, label=f"bound N k M = {bound:g}")
    ax.set_xlabel("t [s]")
    ax.set_ylabel(f"{key} [normalised]")
    ax.legend(fontsize=8)
    return _save(fig, path)


def _fig_torque(run: RunData, path: Path, key: str, bound_key: str, title: str) -> Path:
    """Figs. 11-12: tau_pitch (paper tau_x) or tau_roll (tau_y) of every vehicle."""
    fig, (ax,) = _new_figure(run, title)
    _per_vehicle(ax, run, run.inputs[key])
    bound = float(run.summary["saturation"][bound_key])
    _bound_lines(ax, bound, label=f"saturation bound +-{bound:g}")
    ax.set_xlabel("t [s]")
    ax.set_ylabel(f"{key} [normalised]")
    ax.legend(fontsize=8)
    return _save(fig, path)


def _fig_altitude_attitude(run: RunData, path: Path) -> Path:
    """Altitude z and attitude angles roll, pitch with the +-pi/10 envelope."""
    fig, axes = _new_figure(run, "Altitude and attitude", nrows=3)
    _per_vehicle(axes[0], run, run.states["z"])
    axes[0].set_ylabel("z [m]")
    axes[0].legend(fontsize=8)
    for ax, key in zip(axes[1:], ("roll", "pitch")):
        _per_vehicle(ax, run, run.states[key])
        _bound_lines(ax, ATTITUDE_LIMIT_RAD, label="+-pi/10")
        ax.set_ylabel(f"{key} [rad]")
    axes[1].legend(fontsize=8, ncol=2)
    axes[-1].set_xlabel("t [s]")
    return _save(fig, path)


def plot_run(run_dir: str | Path, out_dir: str | Path | None = None) -> list[Path]:
    """Write the PNG figures of ``run_dir`` into ``out_dir`` (default ``run_dir``).

    Returns the written paths: fig04_paths, fig05_x, fig06_y, fig07_cm,
    fig08_coordination, fig09_u1x, fig10_u1y, fig11_tau_pitch, fig12_tau_roll,
    altitude_attitude (all ``.png``). Raises :class:`RunDirError` on a bad run directory.
    """
    from .output import RUN_FIGURES, refuse_non_files

    run = load_run(run_dir)
    out = Path(run_dir) if out_dir is None else Path(out_dir)
    refuse_non_files(out, RUN_FIGURES)  # (before any figure: not half of them drawn)
    out.mkdir(parents=True, exist_ok=True)
    return [
        _fig_paths(run, out / "fig04_paths.png"),
        _fig_axis(run, out / "fig05_x.png", "x", 5),
        _fig_axis(run, out / "fig06_y.png", "y", 6),
        _fig_cm(run, out / "fig07_cm.png"),
        _fig_coordination(run, out / "fig08_coordination.png"),
        _fig_u1(run, out / "fig09_u1x.png", "u1x", 9),
        _fig_u1(run, out / "fig10_u1y.png", "u1y", 10),
        _fig_torque(run, out / "fig11_tau_pitch.png", "tau_pitch", "torque_bound_pitch",
                    "Longitudinal torque tau_x = tau_pitch (Fig. 11)"),
        _fig_torque(run, out / "fig12_tau_roll.png", "tau_roll", "torque_bound_roll",
                    "Lateral torque tau_y = tau_roll (Fig. 12)"),
        _fig_altitude_attitude(run, out / "altitude_attitude.png"),
    ]
