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

from companion import messages
from companion.config import Setup
from companion.model import FlightState, Port
from companion.vehicle import Companion
from mavio.codec import FrameCodec
from mavio.link import mavlink2 as mav
from sim_bridge import batch, dynamics

TICK_MS = 10
SUBSTEPS = 10


class Fleet:
    """N companions over an ideal broadcast radio; ``mute(sysid, t0, t1)`` silences one."""

    def __init__(self, setup: Setup):
        self.mission = m = setup.mission
        self.n = m.n
        self.comps = [Companion(i + 1, setup) for i in range(self.n)]
        self.fc = [FrameCodec(i + 1, mav.MAV_COMP_ID_AUTOPILOT1) for i in range(self.n)]
        self.tx = [FrameCodec(i + 1, mav.MAV_COMP_ID_ONBOARD_COMPUTER) for i in range(self.n)]
        self.rx = [FrameCodec(0, 0) for _ in range(self.n)]
        self.gcs = FrameCodec(255, 190)
        self.inbox = [[] for _ in range(self.n)]
        self.states = m.initial_states.copy()
        self.u = np.zeros((self.n, 4))
        self.k = 0
        self.muted: list[tuple[int, float, float]] = []
        self._scratch = [np.zeros(12) for _ in range(5)] + [np.zeros(4)]
        self._vp = np.zeros(dynamics.N_VEHICLE)
        self._wind = np.zeros(3)

    @property
    def t(self) -> float:
        return self.k * TICK_MS / 1000.0

    def _silent(self, i: int) -> bool:
        return any(s == i + 1 and t0 <= self.t < t1 for s, t0, t1 in self.muted)

    def command(self, sysid: int, msg) -> list:
        """A ground-station message to vehicle ``sysid`` over the radio; returns the replies."""
        return self.comps[sysid - 1].receive(Port.RADIO, self.gcs.relay(msg))

    def run(self, duration_s: float) -> None:
        for _ in range(int(round(duration_s * 1000 / TICK_MS))):
            self.tick()

    def tick(self) -> None:
        t_ms = self.k * TICK_MS
        for i, c in enumerate(self.comps):
            for msg in self.inbox[i]:
                c.receive(Port.RADIO, msg)
        self.inbox = [[] for _ in range(self.n)]
        for i, c in enumerate(self.comps):
            s = self.states[i]
            out = c.receive(Port.AUTOPILOT, self.fc[i].relay(messages.attitude(t_ms, s)))
            out += c.receive(Port.AUTOPILOT, self.fc[i].relay(messages.local_position(t_ms, s)))
            for o in out:
                if o.port == Port.RADIO and not self._silent(i):
                    frame = self.tx[i].encode(o.msg)
                    for j in range(self.n):
                        if j != i:
                            self.inbox[j] += self.rx[j].decode(frame)
                elif o.port == Port.AUTOPILOT and o.msg.get_type() == "HIL_ACTUATOR_CONTROLS":
                    assert o.msg.time_usec == t_ms * 1000
                    self.u[i] = o.msg.controls[:4]
        for i in range(self.n):
            for _ in range(SUBSTEPS):
                dynamics.rk4_step(dynamics.MODEL_PAPER, self.states[i], self.u[i], self._vp, self._wind,
                                  TICK_MS / 1000.0 / SUBSTEPS, *self._scratch)
        self.k += 1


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
