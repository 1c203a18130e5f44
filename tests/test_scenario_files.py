"""Where a scenario name is looked up: a relative ``base`` beside the file that names it
(also for a sweep's scenario), and a directory never hides a built-in."""

import pytest

from flightcore import scenario as scen
from flightcore.errors import ConfigError
from sim_bridge import sweep


def _family(tmp_path):
    d = tmp_path / "scen"
    (d / "more").mkdir(parents=True)
    (d / "parent.toml").write_text('base = "paper-chain"\nduration = 7.0\n[formation]\nradius = 1.5\n')
    (d / "child.toml").write_text('base = "parent.toml"\n[formation]\naltitude = 2.0\n')
    (d / "more" / "grandchild.toml").write_text('base = "../child.toml"\n[vehicles]\nleader = 2\n')
    return d


def test_a_relative_base_is_looked_up_beside_the_file_that_names_it(tmp_path, monkeypatch):
    d = _family(tmp_path)
    monkeypatch.chdir(tmp_path)  # not scen/
    sc = scen.load("scen/child.toml")
    assert (sc.duration, sc.formation.radius, sc.formation.altitude) == (7.0, 1.5, 2.0)
    assert sc.topology.kind == scen.load("paper-chain").topology.kind
    g = scen.load(str(d / "more" / "grandchild.toml"))
    assert (g.duration, g.formation.altitude, g.vehicles.leader) == (7.0, 2.0, 2)


def test_a_missing_base_names_where_it_was_looked_for(tmp_path, monkeypatch):
    d = tmp_path / "scen"
    d.mkdir()
    (d / "child.toml").write_text('base = "nowhere.toml"\n')
    monkeypatch.chdir(tmp_path)
    (tmp_path / "nowhere.toml").write_text("duration = 3.0\n")  # in the cwd: not the child's base
    with pytest.raises(ConfigError, match=r"scen/nowhere.toml' does not exist \(base of a scenario file in"):
        scen.load("scen/child.toml")


def test_a_sweep_scenario_beside_the_spec_finds_its_own_base(tmp_path, monkeypatch):
    d = _family(tmp_path)
    (d / "spec.toml").write_text('scenario = "child.toml"\nseeds = 1\n[grid]\n"formation.radius" = [1.5, 2.0]\n')
    monkeypatch.chdir(tmp_path)
    spec = sweep.load_spec(d / "spec.toml")
    p = sweep.plan(spec)
    assert p.raw["duration"] == 7.0 and p.raw["formation"]["altitude"] == 2.0


def test_a_directory_does_not_hide_a_built_in(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "paper-chain").mkdir()
    (tmp_path / "paper-chain" / "trajectory.csv").write_text("t\n")
    assert scen.raw_table("paper-chain") == scen._raw_builtin("paper-chain")
    assert scen.load("paper-chain").name == scen._raw_builtin("paper-chain")["name"]
    # a regular file of that name does shadow it, and so does any name ending .toml
    (tmp_path / "paper-cyclic").write_text('name = "mine"\nduration = 4.0\n')
    assert scen.load("paper-cyclic").duration == 4.0
    with pytest.raises(ConfigError, match="scenario file 'paper-chain.toml' does not exist"):
        scen.load("paper-chain.toml")


def test_batch_twice_into_a_directory_named_like_the_built_in(tmp_path, monkeypatch):
    from sim_bridge import cli

    monkeypatch.chdir(tmp_path)
    for _ in range(2):
        assert cli.main(["batch", "--scenario", "paper-chain", "--out", "paper-chain", "--duration", "0.5"]) == 0
    assert (tmp_path / "paper-chain" / "summary.json").is_file()


@pytest.mark.parametrize("where", ["file", "base"])
def test_a_scenario_file_that_is_not_text_exits_2_naming_it(tmp_path, capsys, where):
    from sim_bridge import cli

    (tmp_path / "bin.toml").write_bytes(b"\xff\xfe\x00duration = 1\n")
    (tmp_path / "child.toml").write_text('base = "bin.toml"\n')
    (tmp_path / "dir.toml").mkdir()
    (tmp_path / "basedir.toml").write_text('base = "dir.toml"\n')
    name = "bin.toml" if where == "file" else "child.toml"
    out = tmp_path / "out"
    rc = cli.main(["batch", "--scenario", str(tmp_path / name), "--out", str(out), "--duration", "0.5"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert f"{tmp_path / 'bin.toml'}" in err and "not UTF-8 text" in err, err
    assert len(err.strip().splitlines()) == 1 and not out.exists()
    rc = cli.main(["batch", "--scenario", str(tmp_path / "basedir.toml"), "--out", str(out), "--duration", "0.5"])
    err = capsys.readouterr().err
    assert rc == 2 and f"{tmp_path / 'dir.toml'}' is a directory" in err, err


def test_a_built_ins_base_is_the_built_in_whatever_the_directory_holds(tmp_path, monkeypatch, capsys):
    """fault-companion-lost has base = "paper-cyclic": a file of that name in the working
    directory was read as its base (its duration flown), and `sim-bridge scenarios` failed
    (exit 2) on a file there named like a built-in."""
    from sim_bridge import cli

    monkeypatch.chdir(tmp_path)
    want = scen.load("fault-companion-lost")
    (tmp_path / "paper-cyclic").write_text('duration = 7.0\n')
    (tmp_path / "line-x").write_text("not, toml\n")
    assert scen.load("fault-companion-lost") == want
    assert cli.main(["scenarios"]) == 0, capsys.readouterr().err
    out = capsys.readouterr().out
    assert f"{'line-x':16s} {scen.builtin('line-x').description}" in out
    assert scen.load("paper-cyclic").duration == 7.0  # a name on the command line is the file (docs/scenarios.md)
