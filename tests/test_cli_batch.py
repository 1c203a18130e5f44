"""`sim-bridge batch` and `sim-bridge plot` as a user runs them."""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from sim_bridge import cli, output


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "sim_bridge.cli", *args], capture_output=True, text=True,
                          timeout=300)


def test_batch_writes_the_three_files(tmp_path):
    out = tmp_path / "run"
    rc = cli.main(["batch", "--scenario", "paper-cyclic", "--out", str(out), "--duration", "10",
                   "--set", "output.rate_hz=20"])
    assert rc == 0
    with open(out / "trajectory.csv") as fh:
        header = next(csv.reader(fh))
    assert header == ["t", "vehicle", "x", "y", "z", "roll", "pitch", "yaw", "vx", "vy", "vz"]
    with open(out / "inputs.csv") as fh:
        header = next(csv.reader(fh))
    assert header[:6] == ["t", "vehicle", "thrust", "tau_roll", "tau_pitch", "tau_yaw"]
    data = np.loadtxt(out / "trajectory.csv", delimiter=",", skiprows=1)
    assert data.shape == (201 * 3, 11)
    np.testing.assert_array_equal(data[:3, 1], [1, 2, 3])
    np.testing.assert_allclose(np.diff(data[::3, 0]), 0.05, atol=1e-9)  # 20 Hz
    np.testing.assert_allclose(data[:3, 2:5], [[3, 2, 0], [1, 0.5, 0], [-1, -2, 0]])
    summ = json.loads((out / "summary.json").read_text())
    assert summ["n_vehicles"] == 3 and summ["leader"] == 1 and summ["finite"]
    assert summ["saturation"]["longitudinal"] == [0.75] * 4


def test_batch_prints_checkpoints_in_time_order_and_a_rate_without_the_kernel_load(tmp_path):
    """A run shorter than the scenario's reference change: the change at 60 s is not flown,
    so the one checkpoint is the end's (it was also printed as a second checkpoint on the last
    sample); the rate leaves out the first chunk, which loads the compiled kernels in a fresh
    process."""
    p = run_cli("batch", "--scenario", "paper-chain", "--out", str(tmp_path / "r"), "--duration", "10")
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    head = lines[0]
    assert " M vehicle-steps/s after the first chunk; " in head and "loading or compiling the kernels" in head
    float(head.split("(")[1].split(" M vehicle-steps/s")[0])  # a number, whatever this host's speed
    # the arithmetic, on a clock whose first chunk (1 of 10 simulated s) took 5 s of loading:
    # 3e7 vehicle-steps, the last 9/10 of them in 0.9 s: 30 M/s; the first chunk's 3e6 steps
    # take 0.1 s of its 5 s, 4.90 s the load (counting it, the old figure: 3e7 / 5.9 s = 5.1 M)
    clock = cli._ChunkClock()
    clock.marks = [(1.0, 5.0), (4.0, 5.3), (10.0, 5.9)]
    assert clock.rate_text(30_000_000) == ("30.0 M vehicle-steps/s after the first chunk; "
                                           "4.90 s loading or compiling the kernels")
    times = [float(x.split("t=")[1].split(" s")[0]) for x in lines if x.strip().startswith("t=")]
    assert times == [9.95]
    one = run_cli("batch", "--scenario", "paper-chain", "--out", str(tmp_path / "s"), "--duration", "1")
    assert one.returncode == 0 and "one chunk, which includes loading or compiling the kernels: no rate measured" \
        in one.stdout.splitlines()[0]


def test_checkpoints_are_the_changes_inside_the_run_and_the_end(tmp_path):
    """A run ending at the reference change (paper-cyclic, 60 s): one checkpoint at 59.95 s,
    not the same sample twice (once for the change at 60 s, once for the end); the full run
    keeps both."""
    out = tmp_path / "r60"
    assert cli.main(["batch", "--scenario", "paper-cyclic", "--out", str(out), "--duration", "60"]) == 0
    cps = json.loads((out / "summary.json").read_text())["checkpoints"]
    assert [c["t"] for c in cps] == [pytest.approx(59.95, abs=1e-9)]
    assert cps[0]["cm_reference"] == [3.0, 0.0]
    out = tmp_path / "r61"
    assert cli.main(["batch", "--scenario", "paper-cyclic", "--out", str(out), "--duration", "61"]) == 0
    cps = json.loads((out / "summary.json").read_text())["checkpoints"]
    assert [c["t"] for c in cps] == [pytest.approx(59.95, abs=1e-9), pytest.approx(60.95, abs=1e-9)]
    assert [c["cm_reference"] for c in cps] == [[3.0, 0.0], [10.0, 0.0]]


def test_set_vehicle_count_and_sample_rate(tmp_path):
    out = tmp_path / "run"
    assert cli.main(["batch", "--scenario", "paper-chain", "--out", str(out), "--duration", "2",
                     "--set", "vehicles.count=5", "--set", "formation.shape=polygon",
                     "--set", "output.rate_hz=50", "--set", "sim.dt=0.0005"]) == 0
    data = np.loadtxt(out / "trajectory.csv", delimiter=",", skiprows=1)
    assert data.shape == (101 * 5, 11)
    assert set(data[:, 1].astype(int)) == {1, 2, 3, 4, 5}


@pytest.mark.parametrize("args,needle", [
    (["--scenario", "nope"], "neither a file nor a built-in"),
    (["--scenario", "paper-cyclic", "--set", "formation.shape=hexagon"], "formation.shape='hexagon'"),
    (["--scenario", "paper-cyclic", "--set", "vehicles.count=6", "--set", "topology.kind=complete",
      "--set", "formation.shape=polygon"], "unstable"),
    (["--scenario", "paper-cyclic", "--set", "noequals"], "KEY=VALUE"),
    (["--scenario", "paper-cyclic", "--duration", "abc"], "invalid float value: 'abc'"),
    (["--scenario", "paper-cyclic", "--set", "sim.dt=0.0007"], "sim.control_rate_hz"),
])
def test_bad_input_exits_2_naming_the_problem(tmp_path, args, needle):
    r = run_cli("batch", "--out", str(tmp_path / "x"), *args)
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr
    assert not (tmp_path / "x" / "trajectory.csv").exists()


@pytest.mark.parametrize("flags,needle", [
    (["--duration", "1", "--set", "duration=5"], "--duration 1.0 and --set duration both set duration"),
    (["--seed", "3", "--set", "sim.seed=4"], "--seed 3 and --set sim.seed both set sim.seed"),
    (["--seed", "3", "--set", "sim={seed=4}"], "--seed 3 and --set sim.seed both set sim.seed"),
])
def test_a_flag_and_a_set_of_the_same_key_exit_2_naming_both(tmp_path, capsys, flags, needle):
    # the flag won and the --set was silently not flown
    out = tmp_path / "x"
    rc = cli.main(["batch", "--scenario", "paper-cyclic", "--out", str(out), *flags])
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


@pytest.mark.parametrize("name", ["trajectory.csv", "inputs.csv", "summary.json", "inputs.csv.part"])
def test_an_out_directory_holding_a_directory_by_a_files_name_exits_2_before_the_run(tmp_path, capsys, name):
    # the run was flown, then writing failed (IsADirectoryError traceback) with trajectory.csv
    # written and inputs.csv.part left: half a run directory
    out = tmp_path / "x"
    (out / name).mkdir(parents=True)
    rc = cli.main(["batch", "--scenario", "paper-cyclic", "--out", str(out), "--duration", "1"])
    refused_for_a_directory(rc, capsys.readouterr().err, out, name)


def refused_for_a_directory(rc: int, err: str, out, name: str) -> None:
    """Exit 2 with one line naming ``out / name`` as a directory, and nothing else written in ``out``."""
    assert rc == 2, err
    assert f"{out / name} is a directory: {name.removesuffix('.part')} cannot be written there" in err, err
    assert len(err.strip().splitlines()) == 1, err
    assert sorted(p.name for p in out.iterdir()) == [name]


def test_plot_into_a_directory_holding_a_directory_by_a_figures_name_exits_2_drawing_nothing(tmp_path, capsys):
    run = tmp_path / "run"
    assert cli.main(["batch", "--scenario", "paper-cyclic", "--out", str(run), "--duration", "1"]) == 0
    (run / "fig05_x.png").mkdir()
    rc = cli.main(["plot", str(run)])
    err = capsys.readouterr().err
    assert rc == 2 and f"{run / 'fig05_x.png'} is a directory: fig05_x.png cannot be written there" in err, err
    assert not list(run.glob("*.png.part")) and sorted(p.name for p in run.glob("*.png")) == ["fig05_x.png"]


@pytest.mark.parametrize("sets,needle", [
    (["formation.radius=2", "formation.radius=3"],
     "--set formation.radius is replaced by a later --set formation.radius"),
    (["formation.radius=3", 'formation={shape="polygon"}'],
     "--set formation.radius is replaced by a later --set formation"),
])
def test_a_set_replaced_by_a_later_set_exits_2_naming_both(tmp_path, capsys, sets, needle):
    # the earlier one was silently not flown (radius 1 m under the later formation table)
    out = tmp_path / "x"
    rc = cli.main(["batch", "--scenario", "paper-cyclic", "--out", str(out), "--duration", "1",
                   *[a for s in sets for a in ("--set", s)]])
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()
    # a later key inside an earlier table sets it there: both flown
    assert cli.main(["batch", "--scenario", "paper-cyclic", "--out", str(out), "--duration", "0.5",
                     "--set", 'formation={shape="polygon"}', "--set", "formation.radius=2"]) == 0
    assert json.loads((out / "summary.json").read_text())["slots"][0][0] == pytest.approx(2.0)


def test_plot_of_a_run_with_an_empty_by_exits_2(tmp_path, capsys):
    # --by "" was read as no --by: the run's figures drawn, the flag ignored
    run = tmp_path / "run"
    assert cli.main(["batch", "--scenario", "paper-cyclic", "--out", str(run), "--duration", "0.5"]) == 0
    capsys.readouterr()
    assert cli.main(["plot", str(run), "--by", ""]) == 2
    assert f"--by needs a sweep directory (sweep.json); {run} is a run" in capsys.readouterr().err
    assert not list(run.glob("*.png"))


def test_plot_writes_figures(tmp_path):
    out = tmp_path / "run"
    assert cli.main(["batch", "--scenario", "paper-cyclic", "--out", str(out), "--duration", "5"]) == 0
    assert cli.main(["plot", str(out)]) == 0
    for name in ("fig04_paths", "fig07_cm", "fig08_coordination", "fig11_tau_pitch", "fig12_tau_roll"):
        p = out / f"{name}.png"
        assert p.read_bytes()[:4] == b"\x89PNG"
    r = run_cli("plot", str(tmp_path / "missing"))
    assert r.returncode == 2 and "missing" in r.stderr
    # every figure plot draws is one a later run written here removes (its data replaced)
    assert sorted(p.name for p in out.glob("*.png")) == sorted(output.RUN_FIGURES)
    (out / "notes.png").write_bytes(b"mine")
    assert cli.main(["batch", "--scenario", "paper-cyclic", "--out", str(out), "--duration", "3"]) == 0
    assert sorted(p.name for p in out.glob("*.png")) == ["notes.png"]  # the user's own file stays


def test_flightcore_imports_no_adapters():
    """Layering: the maths never imports pymavlink or textual."""
    code = ("import sys, flightcore.law, flightcore.graphs, flightcore.shapes, flightcore.scenario, "
            "flightcore.metrics, sim_bridge.dynamics, sim_bridge.kernel, sim_bridge.batch; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('pymavlink', 'textual', 'serial')]; "
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
