"""`sim-bridge sweep` in one process: specs, validation, grouping, runs.csv, sweep.json, plots."""

from __future__ import annotations

import csv
import io
import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

from flightcore import scenario
from sim_bridge import batch, cli, runmetrics, sweep, sweep_exec
from test_cli_batch import refused_for_a_directory

SPEC = """
scenario = "paper-cyclic"
seeds = 2
[set]
duration = 4.0
"output.rate_hz" = 10
"noise.position_m" = 0.01
[grid]
"radio.loss" = [0.0, 0.3]
"vehicles.count" = [3, 4]
"formation.shape" = ["polygon"]
"""


def write(tmp_path: Path, text: str, name: str = "spec.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "sim_bridge.cli", *args], capture_output=True, text=True,
                          timeout=300)


def read_rows(path: Path) -> tuple[list[str], list[dict]]:
    with open(path, newline="") as fh:
        r = csv.DictReader(fh)
        return list(r.fieldnames), list(r)


def test_sweep_in_process_writes_one_sorted_row_per_run(tmp_path, capsys):
    out = tmp_path / "out"
    assert cli.main(["sweep", str(write(tmp_path, SPEC)), "--out", str(out), "--workers", "0"]) == 0
    header, rows = read_rows(out / "runs.csv")
    assert header[:4] == ["radio.loss", "vehicles.count", "formation.shape", "seed"]
    for col in ("distance_error_end", "cm_error_end", "settling_s", "min_separation_m", "max_tilt_rad",
                "max_abs_tau", "finite", "slot_error_end", "coordination_error_end"):
        assert col in header
    assert [(r["radio.loss"], r["vehicles.count"], r["seed"]) for r in rows] == [
        ("0.0", "3", "0"), ("0.0", "3", "1"), ("0.0", "4", "0"), ("0.0", "4", "1"),
        ("0.3", "3", "0"), ("0.3", "3", "1"), ("0.3", "4", "0"), ("0.3", "4", "1")]
    assert all(r["finite"] == "true" for r in rows)
    doc = json.loads((out / "sweep.json").read_text())
    assert doc["n_runs"] == 8 and doc["n_points"] == 4 and doc["seeds"] == [0, 1]
    assert doc["grid"] == {"radio.loss": [0.0, 0.3], "vehicles.count": [3, 4], "formation.shape": ["polygon"]}
    assert doc["columns"] == header
    assert set(doc["metrics"]) == set(header[4:])
    assert doc["executor"]["kind"] == "in-process" and doc["versions"]["numpy"]
    assert doc["timing"]["runs"] == 8 and doc["timing"]["run_s"] > 0
    # radio.loss does not change the mission structure: two groups (3 and 4 vehicles)
    assert [g["runs"] for g in doc["groups"]] == [4, 4]
    err = capsys.readouterr().err
    assert "sweep: 8/8 runs (100%)" in err  # plain progress lines off a terminal


def test_rows_are_the_metrics_of_each_seeded_run(tmp_path):
    out = tmp_path / "out"
    assert cli.main(["sweep", str(write(tmp_path, SPEC)), "--out", str(out), "--workers", "0"]) == 0
    _, rows = read_rows(out / "runs.csv")
    row = next(r for r in rows if r["vehicles.count"] == "4" and r["seed"] == "1" and r["radio.loss"] == "0.3")
    m = scenario.load("paper-cyclic", ["duration=4.0", "output.rate_hz=10", "noise.position_m=0.01",
                                       "radio.loss=0.3", "vehicles.count=4", "formation.shape='polygon'"]).resolve()
    r = batch.simulate(m, seed=1)
    want = runmetrics.evaluate(m, r.t, r.states[:, 0], r.inputs[:, 0])["scalars"]
    for k in ("distance_error_end", "cm_error_end", "min_separation_m", "max_tilt_rad", "max_abs_tau"):
        assert float(row[k]) == want[k]  # repr round-trips: bit-identical
    other = next(r for r in rows if r["vehicles.count"] == "4" and r["seed"] == "0" and r["radio.loss"] == "0.3")
    assert float(other["distance_error_end"]) != want["distance_error_end"]  # the seed matters (noise)


def test_settling_and_checkpoint_columns(tmp_path):
    spec = """
scenario = "paper-cyclic"
seeds = 1
[set]
duration = 120.0
[grid]
"law.cm_gain_k" = [1.5]
"""
    out = tmp_path / "out"
    assert cli.main(["sweep", str(write(tmp_path, spec)), "--out", str(out), "--workers", "0"]) == 0
    header, rows = read_rows(out / "runs.csv")
    assert "distance_error_at_60s" in header
    summ_dir = tmp_path / "batch"
    assert cli.main(["batch", "--scenario", "paper-cyclic", "--out", str(summ_dir)]) == 0
    summ = json.loads((summ_dir / "summary.json").read_text())
    assert float(rows[0]["settling_s"]) == pytest.approx(summ["settling_s"], abs=1e-12)
    assert 40 < float(rows[0]["settling_s"]) < 60  # docs/performance.md: 52.4 s in SITL
    expected = summ["checkpoints"][0]["distance_error_m"]
    assert float(rows[0]["distance_error_at_60s"]) == pytest.approx(expected, abs=1e-12)
    assert float(rows[0]["cm_error_at_60s"]) == pytest.approx(summ["checkpoints"][0]["cm_error_m"], abs=1e-12)
    assert header.index("cm_error_at_60s") > header.index("distance_error_at_60s")
    assert float(rows[0]["min_separation_m"]) == pytest.approx(summ["min_separation_m"], abs=1e-12)


def test_group_key_ignores_only_seed_radio_noise_wind():
    base = scenario.load("paper-cyclic")
    same = scenario.load("paper-cyclic", ["radio.loss=0.5", "noise.position_m=0.1", "wind.gust_std_mps=1",
                                          "sim.seed=7", "name='x'"])
    assert sweep.group_key(base) == sweep.group_key(same)
    for ov in ("vehicles.count=4", "topology.kind=chain", "duration=30", "law.cm_gain_k=1.0", "sim.dt=0.0005"):
        other = scenario.load("paper-cyclic", ["formation.shape=polygon", ov] if "count" in ov else [ov])
        assert sweep.group_key(other) != sweep.group_key(base), ov


def test_tasks_split_groups_and_cover_every_run_once():
    spec = sweep.spec_from_table({"scenario": "paper-cyclic", "seeds": 10, "set": {"duration": 1.0},
                                  "grid": {"radio": {"loss": [0.0, 0.1, 0.2]}}})
    assert spec.keys == ("radio.loss",)  # an unquoted dotted key is a sub-table: the same key
    p = sweep.plan(spec, workers=2)
    assert len(p.groups) == 1 and len(p.tasks) >= 2
    runs = sorted(r for t in p.tasks for r, _, _ in t.runs)
    assert runs == list(range(30))


def test_a_task_holds_no_more_runs_than_one_record_allows(monkeypatch):
    """A task's runs share one kernel call, whose record is every run's: a task holds at
    most batch.MAX_RECORD_VALUES of them (up to 64 runs of 2 GB each were one allocation)."""
    spec = sweep.spec_from_table({"scenario": "paper-cyclic", "seeds": 10, "set": {"duration": 1.0}})
    per_run = 21 * 3 * 16  # 21 samples (1 s at 20 Hz, both ends) of 3 vehicles
    assert max(len(t.runs) for t in sweep.plan(spec, workers=1).tasks) == 5
    monkeypatch.setattr(batch, "MAX_RECORD_VALUES", 2 * per_run + 1)
    p = sweep.plan(spec, workers=1)
    assert [len(t.runs) for t in p.tasks] == [2] * 5
    assert sorted(r for t in p.tasks for r, _, _ in t.runs) == list(range(10))


def test_a_sweep_may_turn_a_feature_on_and_off_with_its_settings_fixed(tmp_path):
    """[grid] safety.min_separation = [0, 0.6] with [set] safety.margin: the margin is moot at
    the point that turns the avoidance off, not ignored (the whole sweep was refused); the
    fence likewise. A model that would fly a setting otherwise (wind on dynamics.model=paper)
    is still refused (test_bad_specs_exit_2_naming_the_key)."""
    from sim_bridge import sweep

    for text in ('scenario = "paper-cyclic"\n[set]\nduration = 1.0\n"safety.margin" = 0.8\n'
                 '[grid]\n"safety.min_separation" = [0.0, 0.6]\n',
                 'scenario = "paper-cyclic"\n[set]\nduration = 1.0\n"geofence.x_min" = -20.0\n"geofence.x_max" = 20.0\n'
                 '"geofence.y_min" = -20.0\n"geofence.y_max" = 20.0\n[grid]\n"geofence.enable" = [false, true]\n'):
        plan = sweep.plan(sweep.load_spec(write(tmp_path, text)))
        assert len(plan.points) == 2
    r = run_cli("sweep", str(write(tmp_path, 'scenario = "paper-cyclic"\n[set]\n"safety.margin" = 0.8\n'
                                             '"safety.min_separation" = 0.0\n')), "--out", str(tmp_path / "o"),
                "--workers", "0")
    assert r.returncode == 2 and "safety.margin" in r.stderr, r.stderr  # off at every point: refused


@pytest.mark.parametrize("grid,key", [('"law.integral_level" = [0.0]', "law.integral_gain"),
                                      ('"safety.min_separation" = [0.0]', "safety.margin"),
                                      ('"geofence.enable" = [false]', "geofence.x_max")])
def test_a_grid_of_a_switch_off_only_turns_nothing_on_and_its_settings_are_refused(tmp_path, grid, key):
    """A [grid] listing a feature switch with its off value alone flies the setting at no
    point: the [set] setting is refused as batch refuses it (a grid with an on value too
    keeps it: the test above)."""
    from sim_bridge import sweep

    sets = {"law.integral_gain": '"law.integral_gain" = 0.2', "safety.margin": '"safety.margin" = 0.8',
            "geofence.x_max": '"geofence.x_max" = 20.0'}[key]
    text = f'scenario = "paper-cyclic"\n[set]\nduration = 1.0\n{sets}\n[grid]\n{grid}\n'
    with pytest.raises(sweep.SpecError, match=key.replace(".", r"\.")):
        sweep.plan(sweep.load_spec(write(tmp_path, text)))


@pytest.mark.parametrize("text,needle", [
    ('scenario = "paper-cyclic"\nseed = 3\n', "unknown sweep spec key(s) seed"),
    ('scenario = "paper-cyclic"\n[grid]\n"radio.loss" = 0.3\n', "[grid] radio.loss = 0.3 must be a list"),
    ('scenario = "paper-cyclic"\n[grid]\n"radio.loss" = []\n', "[grid] radio.loss is an empty list"),
    # 0 and 0.0 are one setting: two identical points, their rows twice
    ('scenario = "paper-cyclic"\n[grid]\n"radio.loss" = [0, 0.0]\n',
     "[grid] radio.loss = [0, 0.0] lists a value twice"),
    ('scenario = "paper-cyclic"\n[grid]\n"wind.mean_mps" = [[1, 0, 0], [1.0, 0.0, 0.0]]\n',
     "[grid] wind.mean_mps = [[1, 0, 0], [1.0, 0.0, 0.0]] lists a value twice"),
    ('scenario = "paper-cyclic"\n[grid]\n"formation.radiuss" = [1.0, 2.0]\n',
     "grid point formation.radiuss=1.0: unknown key(s) formation.radiuss"),
    ('scenario = "paper-cyclic"\n[grid]\n"vehicles.count" = [3, 5]\n',
     "grid point vehicles.count=5: formation.shape='triangle' needs vehicles.count=3"),
    ('scenario = "paper-cyclic"\n[grid]\n"radio.losss" = [0.1]\n', "radio.losss is not a radio setting"),
    ('scenario = "paper-cyclic"\n[grid]\n"radio.loss" = [0.1, 2.0]\n', "grid point radio.loss=2.0: radio.loss"),
    ('scenario = "paper-cyclic"\n[set]\n"sim.seed" = 3\n', "[set] sim.seed: not allowed"),
    ('scenario = "paper-cyclic"\nseeds = 0\n', "seeds=0 must be in 1.."),
    # a TOML date in a grid list (a TypeError traceback: not JSON), named as TOML writes it
    ('scenario = "paper-cyclic"\n[grid]\n"formation.radius" = [1979-05-27, 1.0]\n',
     "formation.radius=1979-05-27 must be a number"),
    ('scenario = "paper-cyclic"\n[set]\n"formation.radius" = 07:32:00\n', "formation.radius=07:32:00 must be a number"),
    # a seed sim.seed could not hold (it failed once the runs were under way, exit 1)
    ('scenario = "paper-cyclic"\nseeds = [1, 9223372036854775808]\n',
     "seeds=[1, 9223372036854775808] must be a non-empty list of distinct whole numbers in 0 .. 2**63 - 1"),
    ('scenario = "nope"\n', "scenario: scenario 'nope' is neither a file nor a built-in"),
    ('scenario = "paper-cyclic"\n[set]\nduration = 5.0\n[grid]\nduration = [1.0]\n', "both in [set] and in [grid]"),
    # a [grid] table replaced the [set] key inside it at every point: formation.radius = 3 not flown
    ('scenario = "paper-cyclic"\n[set]\n"formation.radius" = 3.0\n[grid]\nformation = [{shape = "polygon"}]\n',
     "[set] formation.radius is inside [grid] formation, which replaces it at every point"),
    ('scenario = "paper-cyclic"\n[grid]\n"formation.radius" = [1.0, 2.0]\nformation = [{shape = "polygon"}]\n',
     "[grid] formation.radius is inside [grid] formation, which replaces it at every point"),
    ('scenario = "paper-cyclic"\n[grid\n', "is not valid TOML"),
    # what a point cannot honour, as sim-bridge batch refuses it
    ('scenario = "paper-cyclic"\n[set]\n"wind.mean_mps" = [1.0, 0.0, 0.0]\n'
     '[grid]\n"dynamics.model" = ["si", "paper"]\n',
     "grid point dynamics.model=\"paper\": wind.mean_mps is only used with dynamics.model='si'"),
    ('scenario = "paper-cyclic"\n[grid]\n"formation.shape" = ["triangle", "line-y"]\n"formation.radius" = [1.0]\n',
     "grid point formation.shape=\"line-y\", formation.radius=1.0: formation.radius=1 is only used with"),
])
def test_bad_specs_exit_2_naming_the_key(tmp_path, text, needle):
    r = run_cli("sweep", str(write(tmp_path, text)), "--out", str(tmp_path / "o"), "--workers", "0")
    assert r.returncode == 2, r.stderr
    assert needle in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("kind,needle", [("binary", "is not UTF-8 text"), ("directory", "is a directory")])
def test_a_spec_that_is_not_a_text_file_exits_2_naming_it(tmp_path, kind, needle):
    spec = tmp_path / "spec.toml"
    if kind == "binary":
        spec.write_bytes(b"\xff\xfe\x00scenario = 1\n")
    else:
        spec.mkdir()
    r = run_cli("sweep", str(spec), "--out", str(tmp_path / "o"), "--workers", "0")
    assert r.returncode == 2, r.stderr
    assert f"sweep spec {str(spec)!r} {needle}" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("text,needle", [
    (f'[grid]\n"formation.radius" = [1{"0" * 400}, 1.0]\n', f"formation.radius=1{'0' * 400} must be finite"),
    (f'[set]\nduration = 1{"0" * 5000}\n', "is not valid TOML: Exceeds the limit"),
], ids=["no-float-holds-it", "beyond-int-conversion"])
def test_a_spec_with_an_integer_too_large_for_a_number_exits_2_naming_it(tmp_path, text, needle):
    # an OverflowError traceback (the grid's 0 / 0.0 check) and a ValueError traceback (tomllib's own)
    r = run_cli("sweep", str(write(tmp_path, 'scenario = "paper-cyclic"\n' + text)), "--out", str(tmp_path / "o"),
                "--workers", "0")
    assert r.returncode == 2 and needle in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr[-500:]
    assert not (tmp_path / "o").exists()


def test_scenario_file_is_found_beside_the_spec(tmp_path):
    (tmp_path / "five.toml").write_text('base = "paper-cyclic"\n[vehicles]\ncount = 5\n[formation]\nshape = "polygon"\n'
                                        '[law]\nnormalise_consensus = true\n')
    spec = sweep.load_spec(write(tmp_path, 'scenario = "five.toml"\nseeds = 1\n[set]\nduration = 1.0\n'))
    assert spec.scenario == str(tmp_path / "five.toml")
    rows, _ = sweep_exec.execute(sweep.plan(spec), workers=0, stream=io.StringIO())
    assert len(rows) == 1 and rows[0]["finite"]


@pytest.mark.parametrize("key,value", [("runs", 4), ("seed", 7)])
def test_a_scenario_file_setting_the_seed_or_the_runs_is_refused(tmp_path, key, value):
    """A sweep's runs are one each, seeded from ``seeds``: the scenario file's own sim.runs
    or sim.seed would be silently ignored (as the spec's are refused)."""
    (tmp_path / "s.toml").write_text(f'base = "paper-cyclic"\n[sim]\n{key} = {value}\n')
    r = run_cli("sweep", str(write(tmp_path, 'scenario = "s.toml"\nseeds = 2\n')), "--out", str(tmp_path / "o"),
                "--workers", "0")
    assert r.returncode == 2, r.stderr
    assert f"s.toml sets sim.{key}, which a sweep cannot honour" in r.stderr
    assert not (tmp_path / "o").exists()


def test_plot_of_a_sweep_directory(tmp_path):
    out = tmp_path / "out"
    assert cli.main(["sweep", str(write(tmp_path, SPEC)), "--out", str(out), "--workers", "0"]) == 0
    assert cli.main(["plot", str(out)]) == 0
    for key in ("radio_loss", "vehicles_count", "formation_shape"):
        for metric in ("distance_error_end", "cm_error_end", "settling_s", "min_separation_m", "max_tilt_rad"):
            png = out / f"sweep_{key}__{metric}.png"
            assert png.read_bytes()[:4] == b"\x89PNG", png
    text = (out / "runs.csv").read_text()
    lines = text.splitlines(keepends=True)
    (out / "runs.csv").write_text("".join(lines[:3]))  # cut short at a row's end: fewer runs than sweep.json's
    r = run_cli("plot", str(out))
    assert r.returncode == 2 and f"runs.csv: 2 runs where sweep.json says {len(lines) - 1}" in r.stderr, r.stderr
    (out / "runs.csv").write_text("".join(lines[:3]) + lines[3][:20])  # cut short inside a row
    r = run_cli("plot", str(out))
    assert r.returncode == 2 and "runs.csv: row 3 has" in r.stderr and "Traceback" not in r.stderr, r.stderr
    (out / "runs.csv").unlink()
    r = run_cli("plot", str(out))
    assert r.returncode == 2 and "runs.csv" in r.stderr
    # a sweep written again there removes the figures drawn from the runs.csv it replaces
    (out / "table_by_radio_loss.md").write_text("| old |\n")
    assert cli.main(["sweep", str(write(tmp_path, SPEC)), "--out", str(out), "--workers", "0"]) == 0
    assert not list(out.glob("sweep_*.png")) and not (out / "table_by_radio_loss.md").exists()


def _sweep_dir(d: Path) -> Path:
    """A small sweep directory as write_sweep leaves one (two points, one seed)."""
    d.mkdir()
    (d / "sweep.json").write_text(json.dumps({"scenario": "paper-cyclic", "grid": {"radio.loss": [0.0, 0.3]},
                                              "seeds": [0], "n_runs": 2}))
    (d / "runs.csv").write_text("radio.loss,seed,distance_error_end,cm_error_end\n0.0,0,0.1,0.2\n0.3,0,0.3,0.4\n")
    return d


@pytest.mark.parametrize("name,content,needle", [
    ("sweep.json", b"\xff\xfe\x00\x9d" * 20, "sweep.json: cannot read the sweep description"),
    ("sweep.json", b"[1, 2]", "sweep.json: expected a JSON object, got list"),
    ("sweep.json", b'{"grid": 5, "seeds": [0]}', "sweep.json: 'grid' = 5, expected a JSON object"),
    ("sweep.json", b'{"grid": {}, "seeds": 5}', "sweep.json: 'seeds' = 5, expected a JSON list"),
    ("runs.csv", b"\xff\xfe\x00\x9d" * 20, "runs.csv: not UTF-8 text"),
    ("runs.csv", b"radio.loss,sd,distance_error_end\n0.0,0,0.1\n0.3,0,0.3\n",
     "runs.csv: no column seed (header radio.loss,sd,distance_error_end)"),
    ("runs.csv", b"sd,distance_error_end\n0,0.1\n0,0.3\n", "runs.csv: no column radio.loss, seed"),
])
def test_plot_of_a_damaged_sweep_directory_exits_2_naming_the_file(tmp_path, capsys, name, content, needle):
    d = _sweep_dir(tmp_path / "sw")
    (d / name).write_bytes(content)
    rc = cli.main(["plot", str(d)])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert f"{d / name.split(':')[0]}" in err and needle in err and len(err.strip().splitlines()) == 1, err
    assert not list(d.glob("sweep_*.png"))


@pytest.mark.parametrize("name", ["runs.csv", "sweep.json", "runs.csv.part"])
def test_a_sweep_into_a_directory_holding_a_directory_by_a_files_name_exits_2_before_any_run(tmp_path, capsys,
                                                                                            name):
    # every run was flown, then writing runs.csv failed (IsADirectoryError traceback): the sweep lost
    out = tmp_path / "o"
    (out / name).mkdir(parents=True)
    rc = cli.main(["sweep", str(write(tmp_path, SPEC)), "--out", str(out), "--workers", "0"])
    refused_for_a_directory(rc, capsys.readouterr().err, out, name)


def test_plot_of_a_sweep_into_a_directory_holding_a_directory_by_a_figures_name_exits_2(tmp_path, capsys):
    d = _sweep_dir(tmp_path / "sw")
    (d / "sweep_radio_loss__cm_error_end.png").mkdir()
    rc = cli.main(["plot", str(d)])
    err = capsys.readouterr().err
    assert rc == 2 and f"{d / 'sweep_radio_loss__cm_error_end.png'} is a directory" in err, err
    assert not [p for p in d.glob("sweep_*.png") if p.is_file()]


def test_plot_by_an_unknown_key_creates_no_out_directory(tmp_path, capsys):
    d = _sweep_dir(tmp_path / "sw")
    rc = cli.main(["plot", str(d), "--by", "nokey", "--out", str(tmp_path / "figs")])
    err = capsys.readouterr().err
    assert rc == 2 and "--by nokey: not a swept key of this sweep (swept: radio.loss)" in err, err
    assert not (tmp_path / "figs").exists()
    assert cli.main(["plot", str(d), "--out", str(tmp_path / "figs")]) == 0  # the directory is good
    assert (tmp_path / "figs" / "sweep_radio_loss__cm_error_end.png").is_file()


def test_plot_by_a_key_draws_one_curve_per_value_and_a_table(tmp_path):
    """--by: curves per value of the key (vector values drawn by their length) and a table
    whose cells are the medians of runs.csv."""
    spec = """
scenario = "paper-cyclic"
seeds = 2
[set]
duration = 2.0
"dynamics.model" = "si"
"wind.gust_std_mps" = 0.5
[grid]
"law.integral_level" = [0.0, 0.45]
"wind.mean_mps" = [[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]]
"""
    out = tmp_path / "out"
    assert cli.main(["sweep", str(write(tmp_path, spec)), "--out", str(out), "--workers", "0"]) == 0
    assert cli.main(["plot", str(out), "--by", "law.integral_level", "--out", str(tmp_path / "fig")]) == 0
    fig = tmp_path / "fig"
    for name in ("sweep_wind_mean_mps__cm_error_end__by_law_integral_level.png",
                 "sweep_wind_mean_mps__by_law_integral_level.png"):
        assert (fig / name).read_bytes()[:4] == b"\x89PNG", name
    table = (fig / "table_by_law_integral_level.md").read_text().splitlines()
    head = [c.strip() for c in table[0].strip("|").split("|")]
    assert head[:2] == ["wind.mean_mps", "law.integral_level"] and len(table) == 2 + 4
    _, rows = read_rows(out / "runs.csv")
    want = sorted(float(r["cm_error_end"]) for r in rows
                  if r["wind.mean_mps"] == "[3.0, 0.0, 0.0]" and r["law.integral_level"] == "0.45")
    last = [c.strip() for c in table[-1].strip("|").split("|")]
    assert last[:2] == ["[3.0, 0.0, 0.0]", "0.45"]
    assert last[head.index("cm_error_end")].startswith(f"{(want[0] + want[1]) / 2:.3g} (")
    r = run_cli("plot", str(out), "--by", "seed")
    assert r.returncode == 2 and "not a swept key" in r.stderr


def test_a_failing_run_is_one_line_and_exit_1(tmp_path, monkeypatch, capsys):
    def boom(missions, seeds):
        raise FloatingPointError("kernel blew up\nsecond line")

    monkeypatch.setattr(sweep, "simulate_group", boom)
    rc = cli.main(["sweep", str(write(tmp_path, SPEC)), "--out", str(tmp_path / "o"), "--workers", "0"])
    assert rc == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == "sim-bridge sweep: error: a sweep run failed: FloatingPointError: kernel blew up"
    assert "Traceback (most recent call last):" in err and "in boom" in "\n".join(err)  # --workers 0: the run's own
    assert not (tmp_path / "o" / "runs.csv").exists()


@pytest.mark.parametrize("address", ["notaurl", "tcp://127.0.0.1", "tcp://127.0.0.1:x", "tcp://127.0.0.1:70000",
                                     ""])  # "" was read as no --scheduler: a local cluster, unsaid
def test_a_scheduler_address_that_is_none_is_refused_before_anything_runs(tmp_path, capsys, address):
    rc = cli.main(["sweep", str(write(tmp_path, SPEC)), "--out", str(tmp_path / "o"), "--scheduler", address])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(f"sim-bridge sweep: error: --scheduler {address!r} is not a Dask scheduler address")
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("flag,value", [("--timeout", "inf"), ("--connect-timeout", "inf"), ("--timeout", "nan"),
                                        ("--connect-timeout", "-1"), ("--timeout", "0")])
def test_a_timeout_that_is_no_number_of_seconds_is_refused_before_anything_runs(tmp_path, capsys, flag, value):
    # inf passed the check and reached Dask, which fails on it (KeyError 'Invalid time unit: inf')
    rc = cli.main(["sweep", str(write(tmp_path, SPEC)), "--out", str(tmp_path / "o"), flag, value])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2, err
    assert err == [f"sim-bridge sweep: error: {flag} {float(value):g} must be a positive finite number of seconds"]
    assert not (tmp_path / "o").exists()


def test_progress_lines_and_math():
    buf = io.StringIO()
    p = sweep_exec.Progress(4, buf, every_s=math.inf)
    p.advance(2)  # half done, no line due (every_s is inf): nothing yet
    assert buf.getvalue() == ""
    p.advance(2)  # done: the one closing line
    assert re.fullmatch(r"sweep: 4/4 runs \(100%\) in \d+\.\d s\n", buf.getvalue()), buf.getvalue()
    third = io.StringIO()
    q = sweep_exec.Progress(3, third, every_s=0.0)  # a line at every advance
    q.advance(1)
    q.advance(1)
    assert [line.split(" in ")[0] for line in third.getvalue().splitlines()] == [
        "sweep: 1/3 runs (33%)", "sweep: 2/3 runs (67%)"]


def test_a_run_and_a_sweep_do_not_share_a_directory(tmp_path, capsys):
    """`sim-bridge plot DIR` draws the sweep when DIR holds sweep.json: a batch run written
    beside one (or a sweep beside a run) would be silently left out. Both are refused (exit 2)
    before anything is written, and the directory keeps what it had."""
    spec = write(tmp_path, 'scenario = "paper-cyclic"\nseeds = 1\n[set]\nduration = 1.0\n')
    swept, run = tmp_path / "sweep", tmp_path / "run"
    assert cli.main(["sweep", str(spec), "--out", str(swept), "--workers", "0"]) == 0
    assert cli.main(["batch", "--scenario", "paper-cyclic", "--out", str(run), "--duration", "1"]) == 0
    capsys.readouterr()
    before = {p: p.read_bytes() for d in (swept, run) for p in d.iterdir()}
    assert cli.main(["batch", "--scenario", "paper-cyclic", "--out", str(swept), "--duration", "1"]) == 2
    assert f"--out {swept} holds a sweep (sweep.json)" in capsys.readouterr().err
    assert cli.main(["sweep", str(spec), "--out", str(run), "--workers", "0"]) == 2
    assert f"--out {run} holds a run (summary.json)" in capsys.readouterr().err
    assert {p: p.read_bytes() for d in (swept, run) for p in d.iterdir()} == before
    assert cli.main(["batch", "--scenario", "paper-cyclic", "--out", str(run), "--duration", "1"]) == 0  # a rerun
    assert cli.main(["sweep", str(spec), "--out", str(swept), "--workers", "0"]) == 0


@pytest.mark.parametrize("signum", [2, 15])  # SIGINT (Ctrl-C: KeyboardInterrupt), SIGTERM
def test_a_stopped_sweep_writes_the_runs_it_finished_and_says_so(tmp_path, monkeypatch, capsys, signum):
    """A stop after the first task: runs.csv holds that task's rows (as a whole sweep writes
    them), sweep.json says complete false with the runs done and the signal, the exit
    status is 128 + the signal, and the partial sweep plots."""
    import signal as sig

    spec = write(tmp_path, SPEC)
    whole = tmp_path / "whole"
    assert cli.main(["sweep", str(spec), "--out", str(whole), "--workers", "0"]) == 0
    real, calls = sweep.run_task, []

    def stops_second(*a, **kw):
        calls.append(1)
        if len(calls) == 2:
            if signum == sig.SIGINT:
                raise KeyboardInterrupt
            raise sweep_exec.SweepStopped(signum)
        return real(*a, **kw)

    monkeypatch.setattr(sweep, "run_task", stops_second)
    monkeypatch.setattr(sweep, "MAX_TASK_RUNS", 2)  # several tasks in this small sweep
    out = tmp_path / "o"
    rc = cli.main(["sweep", str(spec), "--out", str(out), "--workers", "0"])
    name = sig.Signals(signum).name
    err = capsys.readouterr().err
    assert rc == 128 + signum, err
    plan = sweep.plan(sweep.load_spec(spec), workers=1)
    first = len(plan.tasks[0].runs)
    assert 0 < first < len(plan.rows)
    assert f"sweep: stopped by {name} after {first} of {len(plan.rows)} runs" in err, err
    doc = json.loads((out / "sweep.json").read_text())
    assert doc["complete"] is False and doc["n_runs"] == len(plan.rows) and doc["n_runs_done"] == first
    assert doc["stopped"] == {"signal": name, "runs_done": first} and doc["timing"]["runs"] == first
    _, rows = read_rows(out / "runs.csv")
    _, all_rows = read_rows(whole / "runs.csv")
    key = [(r["radio.loss"], r["vehicles.count"], r["seed"]) for r in rows]
    expected = {(r["radio.loss"], r["vehicles.count"], r["seed"]): r for r in all_rows}
    assert len(rows) == first and all(r == expected[k] for r, k in zip(rows, key))
    assert json.loads((whole / "sweep.json").read_text())["complete"] is True
    assert cli.main(["plot", str(out)]) == 0


def test_a_sweep_stopped_before_any_run_finished_writes_nothing(tmp_path, monkeypatch, capsys):
    def stops(*a, **kw):
        raise sweep_exec.SweepStopped(15)

    monkeypatch.setattr(sweep, "run_task", stops)
    out = tmp_path / "o"
    assert cli.main(["sweep", str(write(tmp_path, SPEC)), "--out", str(out), "--workers", "0"]) == 143
    assert "stopped by SIGTERM before any run finished; nothing written" in capsys.readouterr().err
    assert not (out / "runs.csv").exists() and not (out / "sweep.json").exists()
