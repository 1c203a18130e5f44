"""Acceptance, vehicle health: ``sim-bridge up`` (lockstep, the real companion processes) with
vehicle 3 starting on a low battery. Its flight controller's SYS_STATUS / BATTERY_STATUS
drain at 1 Hz; its companion warns (low), goes critical, says so and lands; the others
contract it out of the consensus (its HEARTBEAT no longer says FLYING) and keep their own
slots: vehicles 1 and 2 stay the triangle's side, sqrt 3, apart, at the formation altitude,
on the recorded trajectory. radio.tlog has every vehicle's SYS_STATUS at 1 Hz."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav

from flightcore import scenario
from test_sitl_e2e import _check_clean_exit, run_up

pytestmark = [pytest.mark.sitl, pytest.mark.lockstep, pytest.mark.xdist_group("battery")]  # one stack for the module
SIDE = math.sqrt(3.0)
DURATION_S = 40.0


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("battery")
    proc, _ = run_up(out, "--duration", f"{DURATION_S:g}", "--set", "battery.vehicle_initial_pct=[100, 100, 16]")
    return out, proc


def _trajectory(out):
    d = np.loadtxt(out / "trajectory.csv", delimiter=",", skiprows=1)
    ts = np.unique(d[:, 0])
    pos = np.stack([d[d[:, 0] == t][np.argsort(d[d[:, 0] == t][:, 1])][:, 2:5] for t in ts])
    return ts, pos  # (T,), (T, 3 vehicles, xyz)


def _tlog(out):
    log = mavutil.mavlink_connection(str(out / "radio.tlog"))
    msgs = []
    while (m := log.recv_match()) is not None:
        msgs.append(m)
    return msgs


def test_exits_0(run):
    out, proc = run
    _check_clean_exit(out, proc)


def test_vehicle_3_goes_critical_and_lands_the_others_keep_their_slots(run):
    out, proc = run
    msgs = _tlog(out)
    texts = [(m.get_srcSystem(), m.severity, m.text, m._timestamp) for m in msgs if m.get_type() == "STATUSTEXT"
             and m.text.startswith("battery")]
    want = [(3, mav.MAV_SEVERITY_WARNING), (3, mav.MAV_SEVERITY_CRITICAL)]
    assert [(s, sev) for s, sev, _, _ in texts] == want, texts
    assert texts[0][2].startswith("battery low: 16%")
    assert texts[1][2].startswith("battery critical: 15%") and texts[1][2].endswith(": landing")
    ts, pos = _trajectory(out)
    modes3 = [m.custom_mode for m in msgs if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 3]
    assert 3 in modes3 and modes3[-1] == 0, "vehicle 3 announced LANDING and ends DISARMED on the ground"
    assert set(m.custom_mode for m in msgs if m.get_type() == "HEARTBEAT" and m.get_srcSystem() in (1, 2)) == {2}
    z3 = pos[:, 2, 2]
    late = ts >= 25.0
    assert np.all(z3[late] < 0.05), f"vehicle 3 still airborne: max z {z3[late].max():.3f} m after 25 s"
    assert z3.max() > 0.5  # it had taken off
    d12 = np.linalg.norm(pos[:, 0, :2] - pos[:, 1, :2], axis=1)
    assert np.all(np.abs(d12[late] - SIDE) < 0.05), f"|d12 - sqrt 3| up to {np.abs(d12[late] - SIDE).max():.3f} m"
    assert np.all(np.abs(pos[late, 0:2, 2] - 1.0) < 0.05), "vehicles 1 and 2 keep the formation altitude"
    # measured (collision avoidance on, the default): 0.078 m from t = 20 s (the pair still
    # closing in from the scenario's initial positions, 2.5 m apart), 0.024 m from 22 s,
    # 0.018 m from 25 s, 0.004 m from 30 s, 4.8e-5 m at the end (39.95 s)
    assert np.all(np.abs(d12[ts >= 22.0] - SIDE) < 0.05)
    assert abs(d12[-1] - SIDE) < 0.01
    # their own slots: the pair's centre less their slots' is the CM reference (3, 0)
    slots = scenario.load("paper-cyclic").resolve().slots[:, 0:2]
    centre = (pos[-1, 0:2, 0:2] - slots[0:2]).mean(axis=0)
    assert np.hypot(*(centre - [3.0, 0.0])) < 0.05, centre
    summ = json.loads((out / "summary.json").read_text())
    b = {s: summ["sitl"]["vehicles"][str(s)]["battery"] for s in (1, 2, 3)}
    assert b[3]["remaining_pct"] < 15.5 and b[1]["remaining_pct"] > 90 and b[2]["remaining_pct"] > 90
    assert b[1]["consumed_mah"] == pytest.approx(DURATION_S * 5.6 / 3.6, rel=0.15)  # about hover all along


def test_sys_status_of_every_vehicle_on_the_radio_at_one_hertz(run):
    out, _ = run
    msgs = _tlog(out)
    bit = mav.MAV_SYS_STATUS_SENSOR_BATTERY
    for sysid in (1, 2, 3):
        ss = [m for m in msgs if m.get_type() == "SYS_STATUS" and m.get_srcSystem() == sysid]
        assert abs(len(ss) - DURATION_S) <= 1, (sysid, len(ss))
        assert all(m.get_srcComponent() == mav.MAV_COMP_ID_ONBOARD_COMPUTER for m in ss)
        assert all(m.onboard_control_sensors_present & bit for m in ss)
        v = np.array([m.voltage_battery for m in ss]) / 1000.0
        assert np.all((v > 9.0) & (v < 12.7)), sysid
        pct = [m.battery_remaining for m in ss]
        assert pct == sorted(pct, reverse=True)  # never goes up
        if sysid == 3:
            assert pct[-1] <= 15 and not ss[-1].onboard_control_sensors_health & bit
            assert ss[-1].current_battery == 60  # on the ground, motors stopped: 0.6 A of electronics
        else:
            assert ss[-1].onboard_control_sensors_health & bit and pct[-1] >= 95
