"""The kill switch against the real SITL stack (sim-bridge up, three companion processes,
real time, signed links, 30 % radio loss on every link).

The console kills vehicle 3 alone (k): it falls to the ground and the other two go on
flying. Then it kills the whole fleet (K): every vehicle's disarmed HEARTBEAT reaches the
console within 1 s of the first send, and the radio.tlog (what was on the air, on the
simulated clock) has the forced-disarm COMMAND_LONGs (param2 21196, to each sysid and to
target 0) and, for each vehicle, a disarmed HEARTBEAT less than 1 s after the first of them.
A stall of the host inside a window (a bare loop in another process woke late: tests/procs.py
HostProbe) is not charged to the kill; the failure message lists the stalls seen.
"""

from __future__ import annotations

import numpy as np
import pytest

from groundstation.app import make_app
from groundstation.screens import ConfirmScreen
from groundstation.sitl import SitlStack, alive, pick_udp_port
from groundstation.source import GCS_COMPID, LinkSource, sign_link
from mavio.link import GCS_SYSID, mavlink2 as mav, open_link
from mavio.tlog import read_tlog

from gcs_support import run_async, wait_until
from procs import HostProbe

pytestmark = [pytest.mark.slow, pytest.mark.sitl, pytest.mark.realtime]

LOSS = 0.3
KILL_BUDGET_S = 1.0


def _flying(app, ids) -> bool:
    vs = app.model.vehicles
    return all(i in vs and vs[i].armed and vs[i].mode == "FLYING" and vs[i].position is not None
               and vs[i].position[2] > 0.5 for i in ids)


def _heights(out, t_s) -> np.ndarray:
    """Altitude (m, up) of vehicles 1..3 at the trajectory sample nearest ``t_s``."""
    d = np.loadtxt(out / "trajectory.csv", delimiter=",", skiprows=1)
    ts = np.unique(d[:, 0])
    tk = ts[np.argmin(np.abs(ts - t_s))]
    rows = d[d[:, 0] == tk]
    return rows[np.argsort(rows[:, 1])][:, 4]


def _timeline(path, *starts) -> str:
    """The kill frames sent and the HEARTBEATs / ACKs received around each kill (console tlog, wall s)."""
    lines = []
    for t, m in read_tlog(path):
        kind, src = m.get_type(), m.get_srcSystem()
        if kind == "COMMAND_LONG" and src == GCS_SYSID and m.param2 == 21196.0:
            what = f"sent kill -> {m.target_system} (round {m.confirmation})"
        elif kind == "HEARTBEAT" and 1 <= src <= 3:
            what = f"HEARTBEAT {src} {'armed' if m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED else 'DISARMED'}"
        elif kind == "COMMAND_ACK" and m.command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            what = f"ACK {src}"
        else:
            continue
        for k, t0 in enumerate(starts):
            if -1.0 <= t - t0 <= 1.5:
                lines.append(f"kill {k + 1} {t - t0:+.3f} s {what}")
    return "\n".join(lines)


@run_async
async def test_kill_one_then_the_fleet_disarms_every_vehicle_within_1_s_on_a_lossy_radio(tmp_path):
    out = tmp_path / "sitl"
    stack = SitlStack(3, "paper-cyclic", out, pick_udp_port(), lockstep=False, duration_s=120.0,
                      sets=(f"radio.loss={LOSS}",))
    link = open_link(stack.gcs_url, GCS_SYSID, GCS_COMPID, whole_datagrams=True)
    sign_link(link, stack.key())
    app = make_app(LinkSource(link), scenario="paper-cyclic", overrides=(f"radio.loss={LOSS}",),
                   tlog_path=tmp_path / "gcs.tlog")
    probe = HostProbe()
    stack.start()
    try:
        with probe:
            async with app.run_test(size=(120, 40)) as pilot:
                await wait_until(pilot, lambda: _flying(app, (1, 2, 3)), timeout_s=90, what="3 vehicles flying")
                await pilot.pause(3.0)
                # vehicle 3 alone: the cursor to its row, k, yes
                await pilot.press("down", "down")
                await wait_until(pilot, lambda: app.controls.selected == 3, what="vehicle 3 selected")
                await pilot.press("k")
                assert isinstance(app.screen, ConfirmScreen)
                await pilot.press("y")
                one = app.controls.kill_state
                await wait_until(pilot, lambda: one.finished, timeout_s=5, what="vehicle 3 killed")
                assert set(one.done) == {3}, one.done
                await pilot.pause(5.0)  # vehicle 3 falls; 1 and 2 fly on without it
                assert _flying(app, (1, 2)), {i: (v.mode, v.position) for i, v in app.model.vehicles.items()}
                v3 = app.model.vehicles[3]
                assert v3.armed is False and v3.position[2] < 0.05, v3.position
                sim_one = app.model.sim_time_s
                # the whole fleet
                await pilot.press("K")
                assert isinstance(app.screen, ConfirmScreen)
                await pilot.press("y")
                fleet = app.controls.kill_state
                await wait_until(pilot, lambda: fleet.finished, timeout_s=5, what="the fleet killed")
                assert set(fleet.done) == {1, 2, 3}, (fleet.done, [e.text for e in app.model.events][-10:])
                await pilot.pause(4.0)  # they fall from 1 m: 0.45 s in vacuum
                sim_all = app.model.sim_time_s
                print(f"\nkill of vehicle 3: disarmed HEARTBEAT after {one.done[3]:.3f} s ({one.rounds} rounds); "
                      f"kill of the fleet: {', '.join(f'{i}: {t:.3f} s' for i, t in sorted(fleet.done.items()))} "
                      f"({fleet.rounds} rounds)")
    finally:
        stack.stop()
    for pid in stack.recorded_pids():
        assert not alive(pid)

    timeline = _timeline(tmp_path / "gcs.tlog", one.started_s, fleet.started_s)
    # the budget is the fleet's: time the host ran nothing here (the probe's longest stall in
    # the window, a separate process) is not the kill's, and is said when it is taken off
    console = {**{("one", 3): (one.started_s, one.done[3])},
               **{("fleet", i): (fleet.started_s, dt) for i, dt in fleet.done.items()}}
    charged = {k: dt - probe.longest_stall(t0, t0 + dt) for k, (t0, dt) in console.items()}
    assert all(dt < KILL_BUDGET_S for dt in charged.values()), \
        f"{one.done} {fleet.done}; less the host's stalls {charged}; host stalls {probe.stalls}\n{timeline}"
    print(timeline)
    # what was on the air (radio.tlog stamps: run start + simulated time)
    kills, disarmed, texts = [], [], []
    for t, m in read_tlog(out / "radio.tlog"):
        kind, src = m.get_type(), m.get_srcSystem()
        if kind == "COMMAND_LONG" and src == GCS_SYSID and m.command == mav.MAV_CMD_COMPONENT_ARM_DISARM \
                and m.param2 == 21196.0:
            assert m.param1 == 0.0
            kills.append((t, m.target_system))
        elif kind == "HEARTBEAT" and 1 <= src <= 3 and not m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED:
            disarmed.append((t, src))
        elif kind == "STATUSTEXT" and 1 <= src <= 3:
            texts.append(m.text)
    assert kills, "no forced disarm on the air"
    first_one = kills[0][0]
    first_all = min(t for t, tg in kills if tg == 0)
    assert {tg for t, tg in kills if t < first_all} == {3}
    assert {tg for t, tg in kills if t >= first_all} == {0, 1, 2, 3}

    def after(sysid, t0):
        return min(t for t, s in disarmed if s == sysid and t >= t0) - t0

    air = {i: (t0, after(i, t0)) for i, t0 in ((3, first_one), (1, first_all), (2, first_all))}
    air_charged = {i: dt - probe.longest_stall(t0, t0 + dt) for i, (t0, dt) in air.items()}
    assert all(dt < KILL_BUDGET_S for dt in air_charged.values()), (air, air_charged, probe.stalls)
    assert sum(t.startswith("forced disarm by 255/190") for t in texts) == 3  # 3, then 1 and 2 (once each)
    acks = [m for _, m in read_tlog(out / "radio.tlog") if m.get_type() == "COMMAND_ACK"  # on the air: sent
            and m.command == mav.MAV_CMD_COMPONENT_ARM_DISARM and m.target_system == GCS_SYSID]
    assert {m.get_srcSystem() for m in acks} == {1, 2, 3} and {m.result for m in acks} == {mav.MAV_RESULT_ACCEPTED}
    print(f"on the air (simulated clock): first kill frame -> disarmed HEARTBEAT "
          f"{', '.join(f'{i}: {dt:.3f} s' for i, (_, dt) in sorted(air.items()))}; {len(kills)} kill frames; "
          f"host stalls {probe.stalls}")
    # the bridge's truth: 3 on the ground after its kill while 1 and 2 fly, then everyone down
    h = _heights(out, sim_one)
    assert h[2] < 0.05 and min(h[0], h[1]) > 0.5, h
    assert np.all(_heights(out, sim_all) < 0.05), _heights(out, sim_all)
