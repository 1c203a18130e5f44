"""Closed loop without the bridge: companions + the paper dynamics, in process, lockstep.

Each tick (100 Hz): radio frames sent at the previous tick are delivered, then every
companion gets its vehicle's ATTITUDE + LOCAL_POSITION_NED and answers with
HIL_ACTUATOR_CONTROLS; the dynamics (sim_bridge.dynamics, RK4 at 1 kHz) advance with the
commands held. Radio frames go through MAVLink framing (float32 fields, sender ids).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from companion.config import Setup
from companion.model import FlightState
from mavio.link import mavlink2 as mav
from sim_bridge import batch

from fleet_harness import RadioFleet


class Fleet(RadioFleet):
    """N companions over an ideal broadcast radio (no ground-station HEARTBEAT);
    ``muted.append((sysid, t0, t1))`` silences one."""

    def __init__(self, setup: Setup):
        super().__init__(setup)
        self.gcs_heartbeats = False


def _distances(states):
    return np.array([np.linalg.norm(states[i, :3] - states[j, :3])
                     for i, j in itertools.combinations(range(len(states)), 2)])


def test_paper_cyclic_converges_like_the_batch_simulation():
    setup = Setup.load("paper-cyclic")
    fleet = Fleet(setup)
    fleet.run(60.0)
    s = fleet.states
    assert np.all(np.isfinite(s))
    # the paper's result: CM at (3, 0), equilateral triangle of side r sqrt(3), altitude 1 m
    assert np.linalg.norm(s[:, :2].mean(axis=0) - [3.0, 0.0]) < 0.05
    np.testing.assert_allclose(_distances(s), math.sqrt(3.0), atol=0.05)
    np.testing.assert_allclose(s[:, 2], 1.0, atol=0.02)
    # and the same trajectory as the batch engine (same law; 10 Hz radio + dead reckoning)
    ref = batch.simulate(setup.mission, duration=60.0, record=False).states[-1, 0]
    np.testing.assert_allclose(s[:, :3], ref[:, :3], atol=0.01)
    assert all(c.counters.nan_dropped == 0 and c.counters.steps == 6000 for c in fleet.comps)


def test_formation_recovers_after_a_radio_blackout():
    fleet = Fleet(Setup.load("paper-cyclic"))
    fleet.muted.append((3, 10.0, 13.0))  # vehicle 3 silent for 3 s: vehicle 2 and the leader lose it
    fleet.run(60.0)
    s = fleet.states
    assert np.linalg.norm(s[:, :2].mean(axis=0) - [3.0, 0.0]) < 0.05
    np.testing.assert_allclose(_distances(s), math.sqrt(3.0), atol=0.05)


def test_ground_station_takeoff_and_land():
    setup = Setup.load("paper-cyclic", ["vehicles.count=1", "formation.shape='polygon'",
                                        "companion.autostart=false"])
    fleet = Fleet(setup)
    fleet.run(1.0)
    assert fleet.states[0, 2] == 0.0 and fleet.comps[0].flight.state == FlightState.DISARMED
    arm = mav.MAVLink_command_long_message(1, 191, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    takeoff = mav.MAVLink_command_long_message(1, 191, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 1.5)
    land = mav.MAVLink_command_long_message(1, 191, mav.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0)
    for msg in (arm, takeoff):
        acks = [o.msg for o in fleet.command(1, msg) if o.msg.get_type() == "COMMAND_ACK"]
        assert acks[0].result == mav.MAV_RESULT_ACCEPTED
    fleet.run(15.0)
    assert fleet.states[0, 2] == pytest.approx(1.5, abs=0.02)
    fleet.command(1, land)
    assert fleet.comps[0].flight.state == FlightState.LANDING
    fleet.run(12.0)  # 1.5 m at 0.3 m/s: about 5 s to the ground
    assert fleet.comps[0].flight.state == FlightState.DISARMED
    assert fleet.states[0, 2] == 0.0 and np.all(fleet.u[0] == 0.0)
