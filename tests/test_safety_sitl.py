"""The geofence and the kill switch end to end, in lockstep: one ``sim-bridge up`` stack
(three companion processes, signed links), one short flight, three checks.

paper-cyclic hovers at (0, 0) inside a box whose x_max is 4.6 m (margin 0.5 m). The ground
station, timing its commands by the simulated clock it hears on the radio:

1. at t = 6 s sends the leader a CM waypoint outside the fence, (9, 0): refused, with a
   STATUSTEXT naming the fence, and the formation stays where it was;
2. at t = 10 s sends (3, 0), inside with every slot: the leader's slot is (4, 0), 0.6 m from
   the fence, and its run-ahead on the way (docs/reproduction.md) takes it to x = 5.0 m
   without the fence's term (the batch run of the same flight below); with it every vehicle
   is inside the polygon at every sample of the bridge's true trajectory;
3. at t = 24 s sends the kill (ARM_DISARM, param2 21196) to every vehicle (target 0): on the
   air (radio.tlog, simulated clock) every vehicle's disarmed HEARTBEAT follows the first
   kill frame within 1 s, and every vehicle is on the ground at the end.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from flightcore import geofence, scenario
from groundstation import commands
from groundstation.sitl import SitlStack, alive, pick_udp_port
from groundstation.source import GCS_COMPID, sign_link
from mavio.link import GCS_SYSID, mavlink2 as mav, open_link
from mavio.tlog import read_tlog
from sim_bridge import batch

import procs

pytestmark = [pytest.mark.slow, pytest.mark.sitl, pytest.mark.lockstep]

BOX = ("geofence.enable=true", "geofence.x_min=-3", "geofence.x_max=4.6", "geofence.y_min=-3",
       "geofence.y_max=3", "geofence.margin=0.5")
HOVER = "reference.waypoints=[{t=0.0, x=0.0, y=0.0}]"
REFUSED_AT_S, DRIVE_AT_S, KILL_AT_S, DURATION_S = 6.0, 10.0, 24.0, 28.0
KILL_BUDGET_S = 1.0
WALL_TIMEOUT_S = 240.0


def _inside(sc, states) -> np.ndarray:
    """Signed distance (m, positive inside) of every vehicle to the fence, (samples, N)."""
    poly = sc.geofence.vertices()
    return np.array([[geofence.signed_distance(poly, float(p[0]), float(p[1])) for p in row] for row in states])


def _trajectory(out):
    d = np.loadtxt(out / "trajectory.csv", delimiter=",", skiprows=1)
    ts = np.unique(d[:, 0])
    d = d[np.lexsort((d[:, 1], d[:, 0]))]
    return ts, d[:, 2:5].reshape(len(ts), 3, 3)


def _fly(out):
    """The flight of the module docstring; returns the STATUSTEXTs the GCS heard (sim s, sysid, text)."""
    stack = SitlStack(3, "paper-cyclic", out, pick_udp_port(), lockstep=True, duration_s=DURATION_S,
                      sets=BOX + (HOVER,))
    link = open_link(stack.gcs_url, GCS_SYSID, GCS_COMPID, whole_datagrams=True)
    sign_link(link, stack.key())
    plan = [(REFUSED_AT_S, commands.cm_waypoint(1, 9.0, 0.0)), (DRIVE_AT_S, commands.cm_waypoint(1, 3.0, 0.0)),
            (KILL_AT_S, commands.kill(0))]
    texts: list[tuple[float, int, str]] = []
    parts: dict[tuple[int, int], str] = {}
    sim_s = 0.0
    stack.start()
    try:
        deadline = time.monotonic() + WALL_TIMEOUT_S
        while stack.poll() is None and time.monotonic() < deadline:
            m = link.recv(0.05)
            while m is not None:
                kind = m.get_type()
                if kind == "LOCAL_POSITION_NED" and 1 <= m.get_srcSystem() <= 3:
                    sim_s = max(sim_s, m.time_boot_ms / 1000.0)
                elif kind == "STATUSTEXT":  # chunks of 50 characters: the last is shorter
                    key = (m.get_srcSystem(), m.id)
                    parts[key] = parts.get(key, "") + m.text
                    if len(m.text) < 50:
                        texts.append((sim_s, key[0], parts.pop(key)))
                m = link.recv(0.0)
            while plan and sim_s >= plan[0][0]:
                link.send(plan.pop(0)[1])
        assert stack.poll() is not None, f"the stack did not end within {WALL_TIMEOUT_S:.0f} s wall\n{stack.tail()}"
        assert not plan, f"the run ended at t = {sim_s:.1f} s before every command went out\n{stack.tail(40)}"
    finally:
        rc = stack.stop()
        link.close()
    for pid in stack.recorded_pids():
        assert not alive(pid)
    assert rc == 0, stack.tail()
    return texts


def test_fence_refusal_fence_hold_and_kill_in_lockstep(tmp_path):
    out = tmp_path / "sitl"
    try:
        texts = _fly(out)
    finally:
        procs.kill_run(out)
    fenced = scenario.load("paper-cyclic", list(BOX) + [HOVER])
    ts, pos = _trajectory(out)
    # 1. the waypoint outside the fence: refused, named, not flown
    refusals = [(t, s, x) for t, s, x in texts if s == 1 and "refused" in x and "outside the geofence" in x]
    assert refusals, texts
    assert REFUSED_AT_S <= refusals[0][0] < DRIVE_AT_S, refusals
    before = pos[np.searchsorted(ts, DRIVE_AT_S) - 1]
    assert np.hypot(*before[:, :2].mean(axis=0)) < 0.5, before  # still forming at (0, 0), not off to (9, 0)
    # 2. driven at the fence: inside at every sample, and it got there
    d = _inside(fenced, pos)
    assert d.min() > 0.0, (d.min(), ts[np.unravel_index(np.argmin(d), d.shape)[0]])
    lead_max = pos[:, 0, 0].max()
    assert lead_max > 4.1, lead_max  # the leader did run ahead of its slot (4, 0) towards the fence
    # without the term the same drive crosses the fence (the batch engine flies the same law)
    free = scenario.load("paper-cyclic", list(BOX[1:]) + [HOVER, "duration=26",
                                                         "reference.waypoints=[{t=0.0, x=0.0, y=0.0}, "
                                                         "{t=10.0, x=3.0, y=0.0}]"])
    assert _inside(fenced, batch.simulate(free.resolve()).states[:, 0]).min() < -0.2
    # 3. the kill: every vehicle's disarmed HEARTBEAT on the air within 1 s (simulated) of the first kill frame
    kills, disarmed = [], {}
    for t, m in read_tlog(out / "radio.tlog"):
        kind, src = m.get_type(), m.get_srcSystem()
        if kind == "COMMAND_LONG" and src == GCS_SYSID and m.command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            assert (m.param1, m.param2, m.target_system) == (0.0, 21196.0, 0)
            kills.append(t)
        elif kills and kind == "HEARTBEAT" and 1 <= src <= 3 and not m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED:
            disarmed.setdefault(src, t)
    assert kills, "no kill frame on the air"
    lag = {s: t - kills[0] for s, t in disarmed.items()}
    assert set(lag) == {1, 2, 3} and max(lag.values()) < KILL_BUDGET_S, lag
    assert np.all(pos[-1, :, 2] < 0.05), pos[-1]  # all three on the ground at the end
    print(f"\nrefused at t = {refusals[0][0]:.2f} s: {refusals[0][2]!r}; closest to the fence "
          f"{d.min():.3f} m inside (leader up to x = {lead_max:.3f} m); {len(kills)} kill frame(s) on the air, "
          f"disarmed HEARTBEATs after {', '.join(f'{s}: {v:.3f} s' for s, v in sorted(lag.items()))}")
