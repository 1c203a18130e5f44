"""Writers for a run directory: trajectory.csv, inputs.csv, summary.json.

Column sets are public interfaces (see docs/scenarios.md):
``trajectory.csv``: t,vehicle,x,y,z,roll,pitch,yaw,vx,vy,vz (paper frame, vehicle 1..N);
``inputs.csv``: t,vehicle,thrust,tau_roll,tau_pitch,tau_yaw,u1x,u1y.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from flightcore.errors import UsageError
from flightcore.scenario import Mission

from . import csvfast, runmetrics

RUN_FILES = ("trajectory.csv", "inputs.csv", "summary.json")  # what write_run writes
TRAJECTORY_COLUMNS = ("t", "vehicle", "x", "y", "z", "roll", "pitch", "yaw", "vx", "vy", "vz")
INPUT_COLUMNS = ("t", "vehicle", "thrust", "tau_roll", "tau_pitch", "tau_yaw", "u1x", "u1y")


def _write_csv(path: Path, header, rows: np.ndarray) -> None:
    """Header, then ``rows`` as np.savetxt(fmt=["%.4f", "%d", "%.6g", ...]) writes them
    (the same bytes, formatted in compiled code: :mod:`sim_bridge.csvfast`)."""
    fmt = ["%.4f", "%d"] + ["%.6g"] * (rows.shape[1] - 2)
    tmp = path.with_suffix(path.suffix + ".part")
    with open(tmp, "wb") as fh:
        fh.write((",".join(header) + "\n").encode("ascii"))
        csvfast.write_rows(fh, rows, fmt)
    tmp.replace(path)


class TrajectoryStream:
    """trajectory.csv written as the run goes: the header, then whole rows appended every
    ``flush_s`` wall seconds with one unbuffered write, so a killed bridge leaves a file of
    complete rows at most about ``flush_s`` behind (the end-of-run :func:`write_run` then
    replaces it atomically with the same rows and the final state).

    A write error (full disk) never raises: ``on_error(text)`` is told once, the rows that
    could not be written are counted in ``lost_rows`` and the flight goes on."""

    def __init__(self, path: Path, flush_s: float = 1.0, on_error=None, clock=None):
        import time

        self.path = Path(path)
        self._clock = clock or time.monotonic
        self.flush_s = float(flush_s)
        self.on_error = on_error
        self.errors = 0
        self.rows = 0
        self.lost_rows = 0
        self._failing = False
        self._fmt = ",".join(["%.4f", "%d"] + ["%.6g"] * (len(TRAJECTORY_COLUMNS) - 2)) + "\n"
        self._pending: list[str] = [",".join(TRAJECTORY_COLUMNS) + "\n"]
        self._pending_rows = 0
        self._fh = None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = open(self.path, "wb", buffering=0)
        except OSError as exc:
            self._failed(exc)
        self.flush()

    def _failed(self, exc: OSError) -> None:
        self.errors += 1
        if not self._failing:
            self._failing = True
            if self.on_error is not None:
                self.on_error(f"{self.path}: write failed: {exc.strerror or exc}; the flight goes on "
                              "(the run files are written at the end if the disk allows)")

    def __call__(self, t_s: float, states: np.ndarray) -> None:
        """Queue the rows of one sample: ``states`` (N, 12), paper frame."""
        rows = trajectory_rows(np.array([t_s]), states[None])
        self._pending.append("".join(self._fmt % tuple(r) for r in rows))
        self._pending_rows += len(rows)
        if self._clock() - self._last_flush >= self.flush_s:
            self.flush()

    def flush(self) -> None:
        self._last_flush = self._clock()
        data, n = "".join(self._pending).encode("ascii"), self._pending_rows
        self._pending, self._pending_rows = [], 0
        if self._fh is None:
            self.lost_rows += n
            return
        try:
            view = memoryview(data)
            while view:
                view = view[self._fh.write(view):]
            self.rows += n
            self._failing = False
        except OSError as exc:
            self.lost_rows += n
            self._failed(exc)

    def close(self) -> None:
        self.flush()
        if self._fh is not None:
            try:
                self._fh.close()
            except OSError as exc:
                self._failed(exc)
            self._fh = None


def trajectory_rows(t: np.ndarray, states: np.ndarray) -> np.ndarray:
    """(S,) and (S, N, 12) -> rows of TRAJECTORY_COLUMNS, ordered by t then vehicle."""
    s, n = states.shape[:2]
    rows = np.empty((s, n, 11))
    rows[..., 0] = t[:, None]
    rows[..., 1] = np.arange(1, n + 1)[None, :]
    rows[..., 2:11] = states[..., 0:9]
    return rows.reshape(s * n, 11)


def input_rows(t, inputs, u1, leader) -> np.ndarray:
    s, n = inputs.shape[:2]
    rows = np.zeros((s, n, 8))
    rows[..., 0] = t[:, None]
    rows[..., 1] = np.arange(1, n + 1)[None, :]
    rows[..., 2:6] = inputs
    rows[:, leader, 6:8] = u1
    return rows.reshape(s * n, 8)


def checkpoints(mission: Mission, t: np.ndarray, states: np.ndarray) -> list[dict]:
    """Formation and CM errors just before each reference change and at the end (run 0).

    states : (S, N, 12). See :func:`sim_bridge.runmetrics.checkpoints`."""
    return runmetrics.checkpoints(mission, t, states, runmetrics.mission_pairs(mission))


def summary(result, extra: dict | None = None) -> dict:
    m = result.mission
    sc = m.scenario
    st = result.states[:, 0]
    u = result.inputs[:, 0]
    law = m.law
    ev = runmetrics.evaluate(m, result.t, st, u)
    return {
        "scenario": sc.name,
        "description": sc.description,
        "duration": float(result.t[-1]),
        "n_vehicles": m.n,
        "leader": m.leader + 1,
        "runs": int(result.states.shape[1]),
        "dynamics": sc.dynamics.model,
        "dt": sc.sim.dt,
        "control_rate_hz": sc.sim.control_rate_hz,
        "output_rate_hz": sc.output.rate_hz,
        "slots": m.slots.tolist(),
        "references": [{"t": float(a), "x": float(b), "y": float(c), "z": float(d), "yaw": float(e)}
                       for a, b, c, d, e in zip(m.ref_t, m.ref_x, m.ref_y, m.ref_z, m.ref_yaw)],
        "topology": {"kind": m.graph.kind,
                     "edges": (np.asarray(m.graph.edges, dtype=np.int64).reshape(-1, 2) + 1).tolist(),
                     "normalised": law.normalise_consensus, "consensus_gain": law.consensus_gain,
                     "stable": m.stability.stable, "verdict": m.stability.reason,
                     "slowest_real_part": m.stability.max_real_part,
                     "marginal_real_part": m.stability.margin,  # |Re| <= this: marginal (graphs.MARGINAL_REAL_PART)
                     "settling_linear_s": (m.stability.settling_time_s  # 4/|Re|: a linear-zone estimate
                                           if math.isfinite(m.stability.settling_time_s) else None)},
        "saturation": {"longitudinal": list(law.longitudinal.as_tuple()),
                       "lateral": list(law.lateral.as_tuple()),
                       "torque_bound_pitch": law.longitudinal.torque_bound,
                       "torque_bound_roll": law.lateral.torque_bound,
                       "cm_gain_k": law.cm_gain_k, "cm_saturation": law.cm_saturation},
        "checkpoints": ev["checkpoints"],
        "max_abs_roll_rad": float(np.abs(st[..., 3]).max()),
        "max_abs_pitch_rad": float(np.abs(st[..., 4]).max()),
        "max_abs_tau_roll": float(np.abs(u[..., 1]).max()),
        "max_abs_tau_pitch": float(np.abs(u[..., 2]).max()),
        "thrust_range": [float(u[..., 0].min()), float(u[..., 0].max())],
        "finite": bool(np.all(np.isfinite(result.states))),
        "wall_time_s": result.wall_s,
        "vehicle_steps": result.vehicle_steps,
        "vehicle_steps_per_s": result.vehicle_steps / result.wall_s if result.wall_s > 0 else math.inf,
        **runmetrics.summary_fields(ev),
        **(extra or {}),
    }


# what ``sim-bridge plot`` draws from a run directory (sim_bridge/plotting.py: plot_run)
RUN_FIGURES = ("fig04_paths.png", "fig05_x.png", "fig06_y.png", "fig07_cm.png", "fig08_coordination.png",
               "fig09_u1x.png", "fig10_u1y.png", "fig11_tau_pitch.png", "fig12_tau_roll.png",
               "altitude_attitude.png")


def refuse_non_files(out_dir: Path, names=(), patterns=()) -> None:
    """Refuse (UsageError naming it) an output directory holding a directory, or anything but
    a regular file, by the name of a file about to be written there (``names``, or its
    ``.part``; or matching a glob of ``patterns``): writing it would fail once the work is
    done, half-way through the files. Before the work, so nothing is written."""
    out_dir = Path(out_dir)
    paths = [q for n in names for q in (out_dir / n, out_dir / f"{n}.part")]
    for p in paths + [q for pat in patterns for q in sorted(out_dir.glob(pat))]:
        if os.path.lexists(p) and not p.is_file():
            name = p.name.removesuffix(".part") if p in paths else p.name
            raise UsageError(f"{p} is {'a directory' if p.is_dir() else 'not a regular file'}: {name} cannot be "
                             "written there (remove it, or write elsewhere with --out)")


def remove_stale(out_dir: Path, names=(), patterns=()) -> list[str]:
    """Remove the files of ``out_dir`` named in ``names`` or matching a glob of ``patterns``
    (what was drawn from files about to be replaced: left there, they would show another
    run beside the new files); returns the names removed."""
    gone = []
    for path in [out_dir / n for n in names] + [q for pat in patterns for q in sorted(out_dir.glob(pat))]:
        if path.is_file():
            path.unlink()
            gone.append(path.name)
    return gone


def write_run(out_dir: Path, result, extra: dict | None = None) -> dict:
    """Write the three files of a run directory of a one-run result and return the summary
    (a result of several runs is refused: their files would be run 0's alone). The figures a
    ``plot`` drew from files written there before are removed first."""
    if result.states.shape[1] != 1:
        raise ValueError(f"write_run writes one run; this result has {result.states.shape[1]} runs")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    remove_stale(out_dir, RUN_FIGURES)
    m = result.mission
    _write_csv(out_dir / "trajectory.csv", TRAJECTORY_COLUMNS, trajectory_rows(result.t, result.states[:, 0]))
    _write_csv(out_dir / "inputs.csv", INPUT_COLUMNS,
               input_rows(result.t, result.inputs[:, 0], result.u1[:, 0], m.leader))
    summ = summary(result, extra)
    tmp = out_dir / "summary.json.part"
    tmp.write_text(dumps_summary(summ))
    tmp.replace(out_dir / "summary.json")
    return summ


LONG_LIST = 1000  # entries; longer lists are written on one line by the C encoder


def dumps_summary(summ: dict) -> str:
    """``json.dumps(summ, indent=2)``, except that lists longer than ``LONG_LIST`` (slots,
    edges of a large fleet) sit on one line: indented output goes through the pure-Python
    encoder, 0.4 s for 10,000 vehicles; the parsed document is the same."""
    long: list[str] = []

    def strip(v):
        if isinstance(v, dict):
            return {k: strip(x) for k, x in v.items()}
        if isinstance(v, list) and len(v) > LONG_LIST:
            long.append(json.dumps(v))
            return f"\0LONG{len(long) - 1}\0"
        return v

    text = json.dumps(strip(summ), indent=2)
    for k, blob in enumerate(long):
        text = text.replace(f'"\\u0000LONG{k}\\u0000"', blob, 1)
    return text
