"""``sim-bridge preview``: the console's preview from a tlog's last fleet states, for scripts
(exit 0 safe, 1 unsafe, 2 bad input with one line naming it)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from groundstation.fleet import FleetModel
from groundstation.synthetic import SyntheticFleet, write_tlog
from mavio.tlog import read_tlog
from sim_bridge import cli
from flightcore.errors import UsageError
from sim_bridge.preview import read_fleet

LINE_Y = 'formation.shape="line-y"'
AVOID_OFF = "safety.min_separation=0"


@pytest.fixture(scope="module")
def tlog(tmp_path_factory):
    """5 s of three synthetic vehicles hovering in a triangle (radius 1 m, CM (0, 0), 1 m up)."""
    path = tmp_path_factory.mktemp("tlog") / "gcs.tlog"
    write_tlog(path, SyntheticFleet(3), 5.0)
    return path


def preview(capsys, *args):
    rc = cli.main(["preview", *args])
    out, err = capsys.readouterr()
    return rc, out, err


def test_states_are_those_the_console_hears(tlog):
    """The same states as the console's FleetModel fed the same log (NED -> paper frame)."""
    snap = read_fleet(tlog)
    model = FleetModel()
    for ts, m in read_tlog(tlog):
        model.ingest(m, ts)
    np.testing.assert_allclose(snap.states, model.states(3), atol=1e-6)
    assert snap.states[:, 2] == pytest.approx([1.0, 1.0, 1.0])  # 1 m up: z flipped from NED
    assert snap.now_s == pytest.approx(5.0) and snap.at_s == pytest.approx(5.0)
    assert snap.cm_reference == pytest.approx((0.0, 0.0), abs=1e-6)
    early = read_fleet(tlog, at_s=2.0)
    assert early.now_s == pytest.approx(2.0) and early.at_s == pytest.approx(2.0)
    assert read_fleet(tlog, at_s=5.5).at_s == pytest.approx(5.0)  # within AT_SLACK_S of the end: the end


def test_an_at_inside_a_gap_of_the_log_is_not_past_its_end(tmp_path):
    """Records at 0, 0.5, 5 and 10 s: --at 3 is inside the log (a link drop), not after it."""
    from mavio.link import mavlink2 as mav
    from mavio.tlog import TlogWriter

    path = tmp_path / "gap.tlog"
    w = TlogWriter(path, flush_s=3600.0)
    packers = {i: mav.MAVLink(None, srcSystem=i, srcComponent=1) for i in (1, 2, 3)}
    for t in (0.0, 0.5, 5.0, 10.0):
        for sysid, p in packers.items():
            m = mav.MAVLink_local_position_ned_message(int(t * 1000), float(sysid), 0.0, -1.0, 0.0, 0.0, 0.0)
            w.write(m.pack(p), 1000.0 + t)
    w.close()
    assert read_fleet(path, at_s=3.0).at_s == pytest.approx(0.5)
    with pytest.raises(UsageError, match="ends 10.0 s after its first record"):
        read_fleet(path, at_s=12.0)


def test_crossing_change_without_avoidance_is_unsafe_and_exits_1(tlog, tmp_path, capsys):
    out_json = tmp_path / "p.json"
    rc, out, _ = preview(capsys, "--from-tlog", str(tlog), "--set", LINE_Y, "--set", AVOID_OFF,
                         "--json", str(out_json))
    assert rc == 1, out
    lines = out.splitlines()
    assert lines[0].startswith("preview of formation.shape=\"line-y\", safety.min_separation=0 on paper-cyclic: "
                               "3 vehicles")
    assert lines[1].startswith("  min separation: 0.1") and "vehicles 1 and 3" in lines[1] and "BROKEN" in lines[1]
    assert lines[2].startswith("  peak tilt: ") and lines[2].endswith(" deg")
    assert lines[3].startswith("  settling: ")
    assert lines[4] == "  fence: no fence"
    assert lines[5].startswith("  UNSAFE: vehicles 1 and 3 are predicted 0.1")
    doc = json.loads(out_json.read_text())
    assert doc["safe"] is False and doc["exit_status"] == 1 and doc["vehicles"] == 3
    p = doc["preview"]
    assert p["min_separation_m"] < 0.2 and p["min_separation_pair"] == [1, 3] and p["separation_limit_m"] == 0.6
    assert p["fence_ok"] is None and p["separation_ok"] is False and p["peak_tilt_deg"] > 5


def test_same_change_with_the_avoidance_is_safe_and_json_goes_to_stdout(tlog, capsys):
    rc, out, err = preview(capsys, "--from-tlog", str(tlog), "--set", LINE_Y, "--json", "-")
    assert rc == 0, err
    doc = json.loads(out)  # stdout: the JSON only; the lines went to stderr
    assert doc["safe"] is True and doc["preview"]["min_separation_m"] >= 0.6
    assert "  safe [" in err and "min separation: 0.6" in err


def test_unsafe_exit_status_from_the_command_line(tlog):
    r = subprocess.run([sys.executable, "-m", "sim_bridge.cli", "preview", "--from-tlog", str(tlog),
                        "--set", LINE_Y, "--set", AVOID_OFF], capture_output=True, text=True, timeout=300)
    assert r.returncode == 1, r.stderr
    assert "UNSAFE" in r.stdout and r.stderr == ""


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad")
    (d / "text.tlog").write_text("this is not a tlog\n" * 20)
    (d / "empty.tlog").write_bytes(b"")
    fleet = SyntheticFleet(3)
    fleet.silent = {2}
    write_tlog(d / "no2.tlog", fleet, 1.0)
    return d


@pytest.mark.parametrize("args,needle", [
    (["--from-tlog", "{d}/missing.tlog"], "missing.tlog: no such file"),
    (["--from-tlog", "{d}/text.tlog"], "no LOCAL_POSITION_NED from any vehicle"),
    (["--from-tlog", "{d}/empty.tlog"], "no LOCAL_POSITION_NED from any vehicle"),
    (["--from-tlog", "{d}/no2.tlog"], "vehicle(s) 2 of 1..3 sent no LOCAL_POSITION_NED"),
    (["--from-tlog", "{t}", "--at", "-1"], "--at -1.0: must be a time >= 0"),
    (["--from-tlog", "{t}", "--at", "soon"], "invalid float value: 'soon'"),
    (["--from-tlog", "{t}", "--at", "500"], "--at 500: the tlog"),  # the log spans 5 s: not silently its end
    (["--from-tlog", "{t}", "--set", "formation.shape=hexagon"], "formation.shape='hexagon'"),
    (["--from-tlog", "{t}", "--set", "noequals"], "KEY=VALUE"),
    (["--from-tlog", "{t}", "--set", "vehicles.count=5"], "vehicles.count=5: the tlog holds 3 vehicles"),
    (["--from-tlog", "{t}", "--scenario", "nope"], "neither a file nor a built-in"),
    (["--set", LINE_Y], "--from-tlog"),
])
def test_bad_input_exits_2_with_one_line_naming_it(tlog, bad_files, capsys, args, needle):
    args = [a.format(d=bad_files, t=tlog) for a in args]
    try:
        rc = cli.main(["preview", *args])
    except SystemExit as exc:  # argparse: a bad flag or a missing one, with the usage line
        rc = exc.code
    assert rc == 2
    err = capsys.readouterr().err
    assert needle in err, err
    assert "Traceback" not in err
    if "usage:" not in err:
        assert len(err.strip().splitlines()) == 1, err


def test_json_through_a_symlink_writes_its_target_and_leaves_the_link(tlog, tmp_path, capsys):
    real, link = tmp_path / "real.json", tmp_path / "link.json"
    real.write_text("old\n")
    link.symlink_to(real)
    rc, _, _ = preview(capsys, "--from-tlog", str(tlog), "--set", LINE_Y, "--json", str(link))
    assert rc in (0, 1) and link.is_symlink()
    assert json.loads(real.read_text())["tlog"] == str(tlog)
    assert not list(tmp_path.glob("*.part"))
