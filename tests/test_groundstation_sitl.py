"""The ground station against the real SITL stack (sim-bridge up + companion processes).

The yaw experiment is the acceptance run of paper Fig. 13: ``groundstation experiment yaw
--duration 100`` exits 0; at the end of every 20 s hold the follower's heading is within
0.02 rad of the leader's and the leader's within 0.02 rad of its reference; the tlog
decodes with mavlogdump.py. The console test flies 3 real companions in real time:
take-off acks and a formation change echoed by every vehicle.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
from textual.widgets import Input, Select, Static

from groundstation.app import make_app
from groundstation.cli import main
from groundstation.screens.confirm import ConfirmScreen
from groundstation.sitl import SitlStack, alive, pick_udp_port
from groundstation.source import GCS_COMPID, LinkSource, sign_link
from groundstation.widgets import FormationPanel
from mavio.link import GCS_SYSID, open_link

from gcs_support import run_async, wait_until

ROOT = Path(__file__).resolve().parents[1]


# one worker for the module (make test: --dist loadgroup): each experiment starts `up` on its
# default ports, which two started at once could both find free and then race for
pytestmark = [pytest.mark.slow, pytest.mark.sitl, pytest.mark.xdist_group("yaw-experiment")]


@pytest.mark.lockstep
def test_yaw_experiment_fig13_acceptance(tmp_path):
    out = tmp_path / "yaw"
    assert main(["experiment", "yaw", "--duration", "100", "--out", str(out)]) == 0
    rows = list(csv.DictReader(open(out / "yaw.csv")))
    assert list(rows[0]) == ["t", "leader_ref", "leader_yaw", "follower_yaw", "filled"]
    assert float(rows[-1]["t"]) >= 99.8
    for end in (20.0, 40.0, 60.0, 80.0, 100.0):
        r = [r for r in rows if float(r["t"]) < end][-1]
        ref, yl, yf = float(r["leader_ref"]), float(r["leader_yaw"]), float(r["follower_yaw"])
        assert abs(yf - yl) <= 0.02, f"follower off the leader by {yf - yl:+.4f} rad at t={r['t']}"
        assert abs(yl - ref) <= 0.02, f"leader off its reference by {yl - ref:+.4f} rad at t={r['t']}"
    m = json.loads((out / "metrics.json").read_text())
    assert m["pass"] and len(m["holds"]) == 5 and m["commands_sent"] == 5
    tool = Path(sys.executable).with_name("mavlogdump.py")
    dump = subprocess.run([sys.executable, str(tool), str(out / "experiment.tlog")], capture_output=True,
                          text=True, timeout=120)
    assert dump.returncode == 0 and dump.stdout.count("SET_POSITION_TARGET_LOCAL_NED") >= 5  # + any resend
    for rec in json.loads((out / "sitl" / "endpoints.json").read_text()):
        assert not alive(rec["pid"]), f"{rec['role']} {rec['sysid']} (pid {rec['pid']}) left running"


FIGURES = ("rms_follower_leader_rad", "rms_leader_ref_rad", "max_abs_follower_leader_rad",
           "lag_follower_behind_leader_s", "lag_leader_behind_ref_s", "samples", "commands_sent")


@pytest.mark.lockstep
def test_yaw_experiment_is_repeatable_and_pairs_headings_by_simulated_time(tmp_path):
    """Two lockstep runs give the same figures (to 1e-6, as docs/groundstation.md promises) and
    the same yaw.csv; each row's follower heading is the follower's heading at that
    simulated time (interpolated between its slotted broadcasts), checked against the
    bridge's true states."""
    runs = []
    for k in range(2):
        out = tmp_path / f"yaw{k}"
        # the second hold is cut at 4.9 s, before it settles: the verdict is FAIL (exit 1), files written
        assert main(["experiment", "yaw", "--duration", "25", "--out", str(out)]) == 1
        runs.append(out)
    m = [json.loads((out / "metrics.json").read_text()) for out in runs]
    assert m[0]["holds"][0]["ok"] and not m[0]["holds"][1]["ok"] and not m[0]["pass"]
    for key in FIGURES:
        assert m[1][key] == pytest.approx(m[0][key], abs=1e-6), key
    assert len(m[0]["holds"]) == len(m[1]["holds"]) == 2
    for h0, h1 in zip(m[0]["holds"], m[1]["holds"]):
        for key in ("sample_t_s", "leader_error_rad", "follower_error_rad"):
            assert h1[key] == pytest.approx(h0[key], abs=1e-6), key
    rows = [list(csv.DictReader(open(out / "yaw.csv"))) for out in runs]
    assert rows[0] == rows[1]
    summ = json.loads((runs[0] / "sitl" / "summary.json").read_text())["sitl"]
    assert summ["gcs_lockstep"] and summ["gcs_left_lockstep_at_s"] is None
    argv = json.loads((runs[0] / "sitl" / "endpoints.json").read_text())[0]["argv"]
    assert "--gcs-lockstep" in argv and not any("broadcast_slots" in a for a in argv)
    truth = {}
    for r in csv.DictReader(open(runs[0] / "sitl" / "trajectory.csv")):  # true states at 20 Hz
        truth[(round(float(r["t"]) * 1000), int(r["vehicle"]))] = float(r["yaw"])
    checked = 0
    assert (rows[0][0]["t"], rows[0][0]["follower_yaw"], rows[0][0]["filled"]) == ("0.000", "nan", "missing")
    for r in rows[0][1:]:
        ms = round(float(r["t"]) * 1000)
        assert r["filled"] == "follower"  # slotted: the follower broadcasts 50 ms after the leader
        if (ms, 2) in truth:
            assert abs(float(r["follower_yaw"]) - truth[(ms, 2)]) < 1e-3, r
            assert abs(float(r["leader_yaw"]) - truth[(ms, 1)]) < 1e-5, r
            checked += 1
    assert checked >= 240


@pytest.mark.realtime
@run_async
async def test_console_flies_real_companions(tmp_path):
    port = pick_udp_port()
    stack = SitlStack(3, "paper-cyclic", tmp_path / "sitl", port, lockstep=False, duration_s=120.0)
    link = open_link(stack.gcs_url, GCS_SYSID, GCS_COMPID, whole_datagrams=True)
    sign_link(link, stack.key())  # the stack signs every frame with the run's key
    app = make_app(LinkSource(link), scenario="paper-cyclic", tlog_path=tmp_path / "gcs.tlog")
    stack.start()
    try:
        async with app.run_test(size=(120, 40)) as pilot:
            await wait_until(pilot, lambda: len(app.model.vehicles) == 3, timeout_s=60, what="3 vehicles")
            await wait_until(pilot, lambda: all("FORM_SHAPE" in v.params for v in app.model.vehicles.values()),
                             timeout_s=20, what="parameter echoes of the initial requests")
            await pilot.press("T", "y")  # three vehicles: confirmed
            await wait_until(pilot, lambda: sum(e.kind == "ack" for e in app.model.events) >= 3, timeout_s=20,
                             what="take-off acks")
            panel = app.screen.query_one(FormationPanel)
            panel.query_one("#fp-shape", Select).value = "line-y"
            panel.query_one("#fp-spacing", Input).value = "1.5"
            panel.query_one("#fp-topo", Select).value = "chain"
            await pilot.pause(0.2)
            await pilot.click("#fp-apply")
            # the preview runs from the live states: when the click comes at a moment of the
            # climb from which it predicts vehicles too close (the timing of a loaded host), the
            # console asks a second time before it sends anything; the operator says yes
            await wait_until(pilot, lambda: app.model.params or isinstance(app.screen, ConfirmScreen),
                             timeout_s=10, what="the change sent, or the console asking to confirm it")
            if isinstance(app.screen, ConfirmScreen):
                await pilot.press("y")
            await wait_until(pilot, lambda: app.controls.fleet_set is None and not app.controls.fleet_queue
                             and app.model.params and all(r.status == "accepted" for r in app.model.params.values()),
                             timeout_s=30, what="3 x 3 echoes (the fleet-wide sets one after the other)")
            app.refresh_views()
            await pilot.pause()
            echo = str(panel.query_one("#fp-echo", Static).render())
            assert "FORM_SHAPE 3/3 ok" in echo and "TOPO_KIND 3/3 ok" in echo
            # an unstable change is refused by the console before anything is sent
            n_sets = len(app.model.params)
            panel.query_one("#fp-topo", Select).value = "complete"
            panel.query_one("#fp-gain", Input).value = "3"
            await pilot.pause(0.2)
            await pilot.click("#fp-apply")
            await pilot.pause(0.2)
            assert "REFUSED" in str(panel.query_one("#fp-verdict", Static).render())
            assert len(app.model.params) == n_sets
    finally:
        stack.stop()
    for pid in stack.recorded_pids():
        assert not alive(pid)
