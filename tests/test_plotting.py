"""Plotting of a run directory: loading, error messages and the PNG figures (Figs. 4-12)."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sim_bridge.plotting import RunDirError, load_run, plot_run

N_VEH = 3
N_SAMPLES = 50
DT_S = 0.1
TRAJ_HEADER = ["t", "vehicle", "x", "y", "z", "roll", "pitch", "yaw", "vx", "vy", "vz"]
INPUTS_HEADER = ["t", "vehicle", "thrust", "tau_roll", "tau_pitch", "tau_yaw", "u1x", "u1y"]
EXPECTED_PNGS = [
    "fig04_paths.png", "fig05_x.png", "fig06_y.png", "fig07_cm.png",
    "fig08_coordination.png", "fig09_u1x.png", "fig10_u1y.png",
    "fig11_tau_pitch.png", "fig12_tau_roll.png", "altitude_attitude.png",
]


def _state(s: int, v: int) -> list[float]:
    """Known synthetic state of vehicle v (1-based) at sample s: exact in decimal."""
    return [0.25 * s + v, -0.5 * v + 0.125 * s, 0.02 * s, 0.001 * v * s, -0.002 * s, 0.0,
            0.25, 0.125, 0.02]


def _inputs(s: int, v: int) -> list[float]:
    leader = v == 1
    return [9.81, 0.01 * (s % 7) - 0.03, 0.5 - 0.02 * s, 0.0,
            0.75 - 0.01 * s if leader else 0.0, -0.25 if leader else 0.0]


def _write_csv(path: Path, header: list[str], row_fn) -> None:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for s in range(N_SAMPLES):
            for v in range(1, N_VEH + 1):
                w.writerow([repr(s * DT_S), v] + [repr(x) for x in row_fn(s, v)])


@pytest.fixture
def run_dir(tmp_path: Path) -> Path:
    d = tmp_path / "run"
    d.mkdir()
    _write_csv(d / "trajectory.csv", TRAJ_HEADER, _state)
    _write_csv(d / "inputs.csv", INPUTS_HEADER, _inputs)
    summary = {
        "scenario": "synthetic",
        "n_vehicles": N_VEH,
        "leader": 1,
        "slots": [[0.5, 0.0, 0.0, 0.0], [-0.25, 0.4, 0.0, 0.0], [-0.25, -0.4, 0.0, 0.0]],
        "references": [{"t": 0.0, "x": 3.0, "y": 0.0, "z": 1.0, "yaw": 0.0},
                       {"t": 2.5, "x": 10.0, "y": 0.0, "z": 1.0, "yaw": 0.0}],
        "saturation": {"longitudinal": [0.75] * 4, "lateral": [0.5] * 4,
                       "torque_bound_pitch": 3.0, "torque_bound_roll": 2.0,
                       "cm_gain_k": 1.5, "cm_saturation": 0.5},
        "topology": {"kind": "cyclic", "edges": [[1, 2], [2, 3], [3, 1]]},
        "duration": (N_SAMPLES - 1) * DT_S,
    }
    (d / "summary.json").write_text(json.dumps(summary))
    return d


def test_load_run_shapes_and_values(run_dir: Path) -> None:
    run = load_run(run_dir)
    assert run.t.shape == (N_SAMPLES,)
    np.testing.assert_allclose(run.t, np.arange(N_SAMPLES) * DT_S, rtol=0, atol=1e-12)
    assert set(run.states) == set(TRAJ_HEADER[2:])
    assert set(run.inputs) == set(INPUTS_HEADER[2:])
    for arr in (*run.states.values(), *run.inputs.values()):
        assert arr.shape == (N_SAMPLES, N_VEH)
    s = np.arange(N_SAMPLES)[:, None]
    v = np.arange(1, N_VEH + 1)[None, :]
    np.testing.assert_array_equal(run.states["x"], 0.25 * s + v)
    np.testing.assert_array_equal(run.states["y"], -0.5 * v + 0.125 * s)
    np.testing.assert_array_equal(run.states["vz"], np.full((N_SAMPLES, N_VEH), 0.02))
    assert run.inputs["tau_pitch"][10, 2] == 0.5 - 0.02 * 10
    np.testing.assert_array_equal(run.inputs["u1x"][:, 1:], 0.0)
    assert run.inputs["u1y"][7, 0] == -0.25
    assert run.n_vehicles == N_VEH and run.leader == 1
    assert run.summary["scenario"] == "synthetic"


def test_plot_run_writes_every_png(run_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "figs"
    paths = plot_run(run_dir, out_dir=out)
    assert [p.name for p in paths] == EXPECTED_PNGS
    for p in paths:
        assert p.parent == out
        data = p.read_bytes()
        assert data.startswith(b"\x89PNG\r\n\x1a\n"), p.name
        assert len(data) > 5_000, f"{p.name} is only {len(data)} bytes"


def test_plot_run_defaults_to_run_dir(run_dir: Path) -> None:
    paths = plot_run(run_dir)
    assert [p.name for p in paths] == EXPECTED_PNGS  # every figure, not none (all() of [] is True)
    assert all(p.parent == run_dir and p.is_file() for p in paths)


@pytest.mark.parametrize("name", ["trajectory.csv", "inputs.csv", "summary.json"])
def test_missing_file_names_it(run_dir: Path, name: str) -> None:
    (run_dir / name).unlink()
    with pytest.raises(RunDirError, match=name):
        load_run(run_dir)


def test_missing_trajectory_column_names_file(run_dir: Path) -> None:
    path = run_dir / "trajectory.csv"
    lines = path.read_text().splitlines()
    lines[0] = ",".join(TRAJ_HEADER[:-1])  # drop vz from the header
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(RunDirError, match=r"trajectory\.csv.*expected exactly"):
        load_run(run_dir)


def test_missing_u1_column_names_file(run_dir: Path) -> None:
    path = run_dir / "inputs.csv"
    lines = path.read_text().splitlines()
    lines[0] = ",".join(INPUTS_HEADER[:-2] + ["extra", "u1y"])
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(RunDirError, match=r"inputs\.csv.*u1x"):
        load_run(run_dir)


def test_missing_summary_key_names_it(run_dir: Path) -> None:
    path = run_dir / "summary.json"
    summary = json.loads(path.read_text())
    del summary["slots"]
    path.write_text(json.dumps(summary))
    with pytest.raises(RunDirError, match=r"summary\.json.*slots"):
        load_run(run_dir)


def test_row_count_mismatch_is_reported(run_dir: Path) -> None:
    path = run_dir / "trajectory.csv"
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:-1]) + "\n")  # last sample lacks vehicle 3
    with pytest.raises(RunDirError, match=r"trajectory\.csv.*multiple of"):
        load_run(run_dir)


def test_run_dir_error_is_a_value_error() -> None:
    assert issubclass(RunDirError, ValueError)


def test_plotting_imports_no_link_or_ui_packages() -> None:
    code = ("import sys, sim_bridge.plotting; "
            "bad = [m for m in ('pymavlink', 'textual') if m in sys.modules]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("name", ["trajectory.csv", "inputs.csv", "summary.json"])
def test_a_file_that_is_not_text_exits_2_naming_it(run_dir: Path, capsys, name: str) -> None:
    from sim_bridge import cli

    (run_dir / name).write_bytes(b"\xff\xfe\x00\x9d" * 50)
    rc = cli.main(["plot", str(run_dir)])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert f"{run_dir / name}: not UTF-8 text" in err and len(err.strip().splitlines()) == 1, err
    assert not list(run_dir.glob("*.png"))


@pytest.mark.parametrize("key,value,needle", [
    ("slots", 5, "'slots' must hold 3 entries [x, y, z, yaw]"),
    ("slots", [[0, 0], [1, "a"], [2, 0]], "'slots' must hold 3 entries [x, y, z, yaw]"),
    ("slots", [[0, 0], [1, 0, 0, 0], [2, 0]], "'slots' must hold 3 entries [x, y, z, yaw]"),  # ragged
    ("references", [1, 2], "'references' must be a non-empty list of {t, x, y, z, yaw} entries"),
    ("references", [{"t": 0, "x": "a", "y": 0}], "'references' must be a non-empty list of {t, x, y, z, yaw}"),
    ("saturation", {"torque_bound_pitch": "abc", "torque_bound_roll": 2.0},
     "'saturation' 'torque_bound_pitch' = 'abc', expected a number"),
    ("saturation", {"torque_bound_pitch": 3.0, "torque_bound_roll": 2.0, "cm_gain_k": [1]},
     "'saturation' 'cm_gain_k' = [1], expected a number"),
])
def test_a_summary_value_of_the_wrong_type_exits_2_naming_it(run_dir: Path, capsys, key, value, needle) -> None:
    """A summary.json edited by hand: named before any figure is drawn (each was a TypeError
    or ValueError traceback, some after half the figures had been written)."""
    from sim_bridge import cli

    path = run_dir / "summary.json"
    summary = json.loads(path.read_text())
    summary[key] = value
    path.write_text(json.dumps(summary))
    rc = cli.main(["plot", str(run_dir)])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert f"{path}: {needle}" in err and len(err.strip().splitlines()) == 1, err
    assert not list(run_dir.glob("*.png"))


def test_both_files_cut_short_at_a_sample_exit_2_naming_the_duration(run_dir: Path, capsys) -> None:
    """trajectory.csv and inputs.csv both cut at the same sample (a copy interrupted, a hand
    edit): every row check passes, and a shorter run was drawn as if it were the whole one."""
    from sim_bridge import cli

    for name in ("trajectory.csv", "inputs.csv"):
        lines = (run_dir / name).read_text().splitlines(keepends=True)
        (run_dir / name).write_text("".join(lines[:1 + 20 * N_VEH]))  # 20 of the 50 samples
    rc = cli.main(["plot", str(run_dir)])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert f"{run_dir / 'trajectory.csv'}: the last sample is at t = 1.9 s, summary.json's duration is 4.9 s" \
        in err, err
    assert not list(run_dir.glob("*.png"))
