"""The console on a real loopback UDP link against a fake ``sim-bridge up`` (tests/gcs_fakes.py):
its tlog holds what it received and what it sent, ``--sitl`` leaves no process behind
(quit, SIGTERM, or SIGKILL of the console), and the yaw experiment runs end to end."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink import mavutil

from groundstation.app import make_app
from groundstation.cli import main
from groundstation.experiment import profile
from groundstation.sitl import SitlStack, alive, pick_udp_port
from groundstation.source import GCS_COMPID, LinkSource, sign_link
from mavio.link import GCS_SYSID, open_link
from mavio.signing import Signer

from gcs_support import run_async, wait_until

pytestmark = pytest.mark.timing  # console processes started, killed and timed: run alone

ROOT = Path(__file__).resolve().parents[1]
FAKE = [sys.executable, str(ROOT / "tests" / "gcs_fakes.py")]
FAKE_CMD = " ".join(FAKE)


def _tlog_messages(path: Path) -> list:
    log = mavutil.mavlink_connection(str(path), dialect="common")
    out = []
    while (m := log.recv_match()) is not None:
        out.append(m)
    return out


def _mavlogdump(path: Path) -> str:
    tool = Path(sys.executable).with_name("mavlogdump.py")
    p = subprocess.run([sys.executable, str(tool), str(path)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    return p.stdout


@run_async
async def test_console_tlog_holds_received_traffic_and_its_own_commands(tmp_path):
    port = pick_udp_port()
    stack = SitlStack(3, "paper-cyclic", tmp_path / "sitl", port, lockstep=False, duration_s=60.0, command=FAKE)
    link = open_link(stack.gcs_url, GCS_SYSID, GCS_COMPID, whole_datagrams=True)
    sign_link(link, stack.key())  # the stack signs every frame with the run's key
    tlog = tmp_path / "console.tlog"
    app = make_app(LinkSource(link), tlog_path=tlog)
    stack.start()
    try:
        async with app.run_test(size=(120, 40)) as pilot:
            await wait_until(pilot, lambda: len(app.model.vehicles) == 3, timeout_s=15, what="3 vehicles")
            await pilot.press("T", "y")  # take off all (three vehicles: confirmed)
            await pilot.press("right_square_bracket")
            await wait_until(pilot, lambda: sum(e.kind == "ack" for e in app.model.events) >= 3,
                             timeout_s=10, what="3 COMMAND_ACKs")
            await wait_until(pilot, lambda: app.model.vehicles[1].heading > 0.01, timeout_s=10,
                             what="the leader turning on the yaw stick")
            await pilot.press("backslash")
            await pilot.pause(0.5)
            await wait_until(pilot, lambda: app.link.tlog.records > 100, what="tlog records")
            flushed = tlog.stat().st_size
            assert flushed > 0, "the tlog is flushed at least once a second"
    finally:
        stack.stop()
    msgs = _tlog_messages(tlog)
    ours = [m for m in msgs if m.get_srcSystem() == GCS_SYSID]
    kinds = {m.get_type() for m in ours}
    assert {"HEARTBEAT", "COMMAND_LONG", "MANUAL_CONTROL", "PARAM_REQUEST_READ"} <= kinds
    assert all(m.get_srcComponent() == GCS_COMPID for m in ours)
    verifier = Signer(stack.key(), link_id=9)
    assert all(verifier.check_frame(bytes(m.get_msgbuf())) is None for m in ours), "every frame sent is signed"
    assert sorted(m.target_system for m in ours if m.get_type() == "COMMAND_LONG") == [1, 2, 3]
    theirs = {(m.get_srcSystem(), m.get_type()) for m in msgs}
    assert {(1, "ATTITUDE"), (2, "LOCAL_POSITION_NED"), (3, "HEARTBEAT"), (2, "COMMAND_ACK"),
            (51, "RADIO_STATUS")} <= theirs
    dump = _mavlogdump(tlog)
    assert "COMMAND_LONG" in dump and "MANUAL_CONTROL" in dump and "COMMAND_ACK" in dump


def _console(tmp_path: Path, *extra) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "groundstation.cli", "--sitl", "2", "--scenario",
                             "yaw-experiment", "--sim-command", FAKE_CMD, "--headless", "--out",
                             str(tmp_path / "sitl"), "--tlog", str(tmp_path / "gcs.tlog"), *extra],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _stack_pid(tmp_path: Path, timeout_s: float = 15.0) -> int:
    ep = tmp_path / "sitl" / "endpoints.json"
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if ep.exists():
            try:
                return json.loads(ep.read_text())[0]["pid"]
            except (ValueError, IndexError):
                pass
        time.sleep(0.1)
    raise AssertionError("the fake stack never wrote endpoints.json")


def _gone(pid: int, timeout_s: float = 15.0) -> bool:
    end = time.monotonic() + timeout_s
    while alive(pid) and time.monotonic() < end:
        time.sleep(0.1)
    return not alive(pid)


def test_sitl_console_quits_and_stops_the_stack(tmp_path):
    p = _console(tmp_path, "--exit-after", "3")
    out, err = p.communicate(timeout=60)
    assert p.returncode == 0, err
    pid = _stack_pid(tmp_path)
    assert _gone(pid), f"stack pid {pid} left running"
    assert "SITL stack stopped" in out
    heard = {m.get_srcSystem() for m in _tlog_messages(tmp_path / "gcs.tlog")}
    assert {1, 2, 255} <= heard


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_no_process_left_when_the_console_is_killed(tmp_path, sig):
    p = _console(tmp_path)
    try:
        pid = _stack_pid(tmp_path)
        time.sleep(1.0)
        assert alive(pid)
        p.send_signal(sig)
        p.wait(30)
        assert _gone(pid), f"stack pid {pid} outlived a console killed with {signal.Signals(sig).name}"
    finally:
        if p.poll() is None:
            p.kill()
        p.communicate()


def test_a_failed_yaw_verdict_exits_1_with_its_files(tmp_path, capsys):
    """Holds of 2 s are too short for the heading loops to settle within 0.02 rad: FAIL, and
    a script sees it in the exit status (it was 0), with every file written."""
    prof = tmp_path / "short.csv"
    prof.write_text("t,yaw_ref\n0,0.5\n2,-0.5\n4,0.5\n")
    out = tmp_path / "exp"
    assert main(["experiment", "yaw", "--duration", "6", "--profile", str(prof), "--out", str(out),
                 "--sim-command", FAKE_CMD]) == 1
    assert "FAIL" in capsys.readouterr().out
    assert not json.loads((out / "metrics.json").read_text())["pass"]
    assert (out / "yaw.csv").exists() and (out / "fig13_yaw.png").exists()


def test_yaw_experiment_against_the_fake_stack_and_replay_from_its_tlog(tmp_path, capsys):
    out = tmp_path / "exp"
    assert main(["experiment", "yaw", "--duration", "60", "--out", str(out), "--sim-command", FAKE_CMD]) == 0
    rows = list(csv.DictReader(open(out / "yaw.csv")))
    assert list(rows[0].keys()) == ["t", "leader_ref", "leader_yaw", "follower_yaw", "filled"]
    t = [float(r["t"]) for r in rows]
    assert t == sorted(t) and t[-1] >= 59.8
    for end in (20.0, 40.0, 60.0):  # last sample of every 20 s hold
        r = [r for r in rows if float(r["t"]) < end][-1]
        ref, yl, yf = float(r["leader_ref"]), float(r["leader_yaw"]), float(r["follower_yaw"])
        assert abs(yf - yl) <= 0.02 and abs(yl - ref) <= 0.02, r
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["pass"] and len(metrics["holds"]) == 3
    assert 0.5 < metrics["lag_follower_behind_leader_s"] < 4.0
    assert (out / "fig13_yaw.png").stat().st_size > 10_000
    dump = _mavlogdump(out / "experiment.tlog")
    assert dump.count("SET_POSITION_TARGET_LOCAL_NED") >= 3 and "ATTITUDE" in dump

    # the commands it sent, with their sim times, are a profile for the next run
    prof = profile.from_tlog(out / "experiment.tlog")
    assert prof.values == (0.5, -0.5, 0.5)
    assert prof.times == pytest.approx((0.0, 20.0, 40.0), abs=0.11)
    again = tmp_path / "again"
    assert main(["experiment", "yaw", "--duration", "60", "--from-tlog", str(out / "experiment.tlog"),
                 "--out", str(again), "--sim-command", FAKE_CMD]) == 0
    assert json.loads((again / "metrics.json").read_text())["pass"]
    assert profile.from_tlog(again / "experiment.tlog").values == prof.values
