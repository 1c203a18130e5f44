"""The Companion state machine with synthetic MAVLink messages (no sockets).

Every message goes through a :class:`mavio.codec.FrameCodec`, so the companion sees what
it would see on a wire: the sender's ids and float32 fields. Expected actuator commands are
computed with flightcore.law from the same decoded values.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from companion import messages
from companion.config import Setup
from companion.model import FlightState, Port
from companion.vehicle import Companion
from flightcore import law
from mavio.codec import FrameCodec
from mavio.link import mavlink2 as mav

TICK_MS = 10


def _state(x, y, z, yaw=0.0, vx=0.0, vy=0.0, vz=0.0, roll=0.0, pitch=0.0, rates=(0.0, 0.0, 0.0)):
    s = np.zeros(12)
    s[0:3] = x, y, z
    s[3:6] = roll, pitch, yaw
    s[6:9] = vx, vy, vz
    s[9:12] = rates
    return s


class Bench:
    """One companion with codecs for its autopilot, a ground station and the other vehicles."""

    def __init__(self, sysid=1, scenario="paper-cyclic", overrides=()):
        self.c = Companion(sysid, Setup.load(scenario, list(overrides)))
        self.fc = FrameCodec(sysid, mav.MAV_COMP_ID_AUTOPILOT1)
        self.gcs = FrameCodec(255, 190)
        self.peers = {}
        self.t_ms = 0

    def state(self, s, t_ms=None):
        """ATTITUDE + LOCAL_POSITION_NED of paper-frame state ``s``; returns the outputs."""
        t_ms = self.t_ms if t_ms is None else t_ms
        out = self.c.receive(Port.AUTOPILOT, self.fc.relay(messages.attitude(t_ms, s)))
        out += self.c.receive(Port.AUTOPILOT, self.fc.relay(messages.local_position(t_ms, s)))
        self.t_ms = t_ms + TICK_MS
        return out

    def peer(self, sysid, s, t_ms=0):
        """Vehicle ``sysid``'s radio broadcast of state ``s``; returns the decoded (float32) state."""
        codec = self.peers.setdefault(sysid, FrameCodec(sysid, mav.MAV_COMP_ID_ONBOARD_COMPUTER))
        lp = codec.relay(messages.local_position(t_ms, s))
        at = codec.relay(messages.attitude(t_ms, s))
        self.c.receive(Port.RADIO, lp)
        self.c.receive(Port.RADIO, at)
        return _decoded(lp, at)

    def peer_msg(self, sysid, msg):
        codec = self.peers.setdefault(sysid, FrameCodec(sysid, mav.MAV_COMP_ID_ONBOARD_COMPUTER))
        return self.c.receive(Port.RADIO, codec.relay(msg))

    def ground(self, msg, port=Port.RADIO):
        return self.c.receive(port, self.gcs.relay(msg))


def _decoded(lp, at) -> np.ndarray:
    return _state(lp.x, lp.y, -lp.z, at.yaw, lp.vx, lp.vy, -lp.vz, at.roll, at.pitch,
                  (at.rollspeed, at.pitchspeed, at.yawspeed))


def _own_decoded(bench, s):
    """The state as the companion decodes it (float32 fields)."""
    return _decoded(bench.fc.relay(messages.local_position(0, s)), bench.fc.relay(messages.attitude(0, s)))


def _of(out, mtype, port=None):
    return [o.msg for o in out if o.msg.get_type() == mtype and (port is None or o.port == port)]


def _texts(out):
    """STATUSTEXT texts on the radio, chunked ones (id != 0) joined."""
    texts, chunks = [], {}
    for m in _of(out, "STATUSTEXT", Port.RADIO):
        if m.id == 0:
            texts.append(m.text)
        else:
            if m.id not in chunks:
                texts.append(m.id)
            chunks.setdefault(m.id, []).append(m.text)
    return [t if isinstance(t, str) else "".join(chunks[t]) for t in texts]


PAPER_LAW = ["law.integral_level=0"]  # the paper's law: its command is vehicle_law's at every step


def _expected(bench, own, nbrs, weight, alt=1.0, yaw_ref=0.0, lead=None):
    """vehicle_law for ``own`` with consensus over ``nbrs`` = [(j0, decoded state)] (for a
    companion flying the paper's law, ``PAPER_LAW``; the integral action's state is tested
    in tests/test_integral.py)."""
    c = bench.c
    slots = c.mission.slots
    i = c.index
    err = np.zeros(4)
    for j, s in nbrs:
        law.accumulate_pair_error(own[[0, 1, 2, 5]], slots[i], s[[0, 1, 2, 5]], slots[j], weight, err)
    out = np.zeros(4)
    if lead is None:
        law.vehicle_law(own, err, alt + slots[i, 2], 0.0, 0.0, 0.0, 0.0, c.mission.law.packed(), out)
    else:
        n, cmx, cmy = lead
        law.vehicle_law(own, err, alt + slots[i, 2], law.wrap_pi(own[5] - yaw_ref - slots[i, 3]), float(n),
                        cmx, cmy, c.mission.law.packed(), out)
    return out


# ------------------------------------------------------------------ the law

def test_follower_command_equals_vehicle_law():
    b = Bench(sysid=2, overrides=PAPER_LAW)  # cyclic: vehicle 2 hears vehicle 3
    own = _state(1.0, 0.5, 0.8, yaw=0.1, vx=0.2, vy=-0.1, vz=0.05, roll=0.02, pitch=-0.03, rates=(0.01, 0.02, 0.03))
    b.state(own)
    nb = b.peer(3, _state(-1.0, -2.0, 0.9, yaw=-0.2))
    b.peer(1, _state(3.0, 2.0, 1.1))  # heard, but not a graph neighbour of 2
    out = b.state(own)
    expected = _expected(b, _own_decoded(b, own), [(2, nb)], weight=1.0)
    assert_allclose(b.c.command, expected, rtol=0, atol=1e-12)
    hil = _of(out, "HIL_ACTUATOR_CONTROLS", Port.AUTOPILOT)
    assert len(hil) == 1 and hil[0].time_usec == (b.t_ms - TICK_MS) * 1000
    assert_allclose(hil[0].controls[:4], expected, rtol=1e-6, atol=1e-7)  # float32 on the wire
    assert hil[0].flags & mav.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP
    assert hil[0].mode & mav.MAV_MODE_FLAG_SAFETY_ARMED


def test_neighbour_is_dead_reckoned_from_its_velocity():
    b = Bench(sysid=2, overrides=PAPER_LAW)
    own = _state(1.0, 0.5, 1.0)
    b.state(own, t_ms=0)
    nb = b.peer(3, _state(-1.0, -2.0, 1.0, vx=0.5, vy=-0.25, vz=0.1))  # stamped t = 0
    b.state(own, t_ms=100)
    moved = nb.copy()
    moved[0:3] += 0.1 * nb[6:9]
    assert_allclose(b.c.command, _expected(b, _own_decoded(b, own), [(2, moved)], 1.0), atol=1e-12)


def test_disarmed_companion_commands_zero_thrust():
    b = Bench(sysid=1, overrides=["companion.autostart=false"])
    out = b.state(_state(0.0, 0.0, 0.0))
    assert b.c.flight.state == FlightState.DISARMED
    hil = _of(out, "HIL_ACTUATOR_CONTROLS")[0]
    assert list(hil.controls[:4]) == [0.0, 0.0, 0.0, 0.0]
    assert not hil.mode & mav.MAV_MODE_FLAG_SAFETY_ARMED


# ------------------------------------------------------------------ neighbours

def test_neighbour_timeout_drops_and_restores():
    b = Bench(sysid=2, overrides=PAPER_LAW)
    own = _state(1.0, 0.5, 1.0)
    b.state(own, t_ms=0)
    nb = b.peer(3, _state(-1.0, -2.0, 1.0))
    b.state(own, t_ms=500)
    with_nbr = _expected(b, _own_decoded(b, own), [(2, nb)], 1.0)
    assert_allclose(b.c.command, with_nbr, atol=1e-12)
    out = b.state(own, t_ms=1000)  # age exactly the timeout: still in
    assert not any("lost" in t for t in _texts(out))
    out = b.state(own, t_ms=1010)
    assert any(t.startswith("neighbour 3 lost") for t in _texts(out))
    assert_allclose(b.c.command, _expected(b, _own_decoded(b, own), [], 1.0), atol=1e-12)
    nb = b.peer(3, _state(-1.0, -2.0, 1.0))
    out = b.state(own, t_ms=1020)
    assert "neighbour 3 restored" in _texts(out)
    assert_allclose(b.c.command, with_nbr, atol=1e-12)


def test_neighbours_heard_during_a_gap_in_the_states_are_not_declared_lost():
    # the companion was not scheduled for 6.5 s: the neighbours' frames waited in its
    # radio socket and are read just before the next state
    b = Bench(sysid=2, overrides=PAPER_LAW)
    own = _state(1.0, 0.5, 1.0)
    for k in range(10):
        b.peer(3, _state(-1.0, -2.0, 1.0))
        b.state(own, t_ms=10 * k)
    b.c.note_stall()  # the runner woke 6.5 s late (companion/runner.py run_once)
    nb = b.peer(3, _state(-1.0, -2.0, 1.0))
    out = b.state(own, t_ms=6590)
    out += b.state(own, t_ms=6600)
    assert not any("neighbour 3" in t for t in _texts(out)), _texts(out)
    assert b.c.neighbours.fresh(3, b.c.clock_s)
    assert_allclose(b.c.command, _expected(b, _own_decoded(b, own), [(2, nb)], 1.0), atol=1e-12)
    out = b.state(own, t_ms=13100)  # a gap with nothing heard: lost, as always
    assert any(t.startswith("neighbour 3 lost: silent 6.5 s") for t in _texts(out)), _texts(out)
    # the states stopped while the process ran: a frame read during the gap (the neighbour fell
    # silent soon after it began) keeps its stamp, the last step's: lost at the next step
    b.peer(3, _state(-1.0, -2.0, 1.0))
    b.state(own, t_ms=13110)
    b.peer(3, _state(-1.0, -2.0, 1.0))
    out = b.state(own, t_ms=19600)
    assert any(t.startswith("neighbour 3 lost") for t in _texts(out)), _texts(out)


def test_normalised_weights_renormalise_over_live_neighbours():
    b = Bench(sysid=2, overrides=PAPER_LAW + ["topology.kind='complete'", "law.normalise_consensus=true"])
    own = _state(1.0, 0.5, 1.0)
    b.state(own, t_ms=0)
    n1 = b.peer(1, _state(3.0, 2.0, 1.0))
    n3 = b.peer(3, _state(-1.0, -2.0, 1.0))
    b.state(own, t_ms=10)
    own_d = _own_decoded(b, own)
    assert_allclose(b.c.command, _expected(b, own_d, [(0, n1), (2, n3)], 0.5), atol=1e-12)
    for t in range(20, 1100, 10):  # vehicle 1 keeps broadcasting, 3 falls silent
        n1 = b.peer(1, _state(3.0, 2.0, 1.0))
        b.state(own, t_ms=t)
    assert_allclose(b.c.command, _expected(b, own_d, [(0, n1)], 1.0), atol=1e-12)


def test_landing_neighbour_leaves_the_consensus():
    b = Bench(sysid=2, overrides=PAPER_LAW)
    own = _state(1.0, 0.5, 1.0)
    b.state(own, t_ms=0)
    b.peer(3, _state(-1.0, -2.0, 0.4))
    b.peer_msg(3, messages.heartbeat(True, FlightState.LANDING, True, mav.MAV_STATE_ACTIVE))
    b.state(own, t_ms=10)
    assert_allclose(b.c.command, _expected(b, _own_decoded(b, own), [], 1.0), atol=1e-12)


def test_follower_takes_the_formation_altitude_from_the_leader_target():
    b = Bench(sysid=2)
    b.state(_state(1.0, 0.5, 1.0))
    s1 = b.c.mission.slots[0]
    b.peer_msg(1, messages.position_target(0, 7.0 + s1[0], -1.0 + s1[1], 2.5 + s1[2], 0.4))
    ref = b.c.reference()
    assert (ref.x, ref.y, ref.alt, ref.yaw) == pytest.approx((7.0, -1.0, 2.5, 0.4), abs=1e-6)


# ------------------------------------------------------------------ leader inputs

def _target(out):
    t = _of(out, "POSITION_TARGET_LOCAL_NED", Port.RADIO)
    assert t, "no POSITION_TARGET_LOCAL_NED on the radio"
    return t[-1]


def test_set_position_target_moves_the_reported_target():
    b = Bench(sysid=1, overrides=["companion.broadcast_slots=false"])  # the target in every 1 Hz slot from t = 0
    first = _target(b.state(_state(3.0, 2.0, 1.0)))
    s = b.c.mission.slots[0]
    assert (first.x, first.y, first.z) == pytest.approx((3.0 + s[0], 0.0 + s[1], -1.0), abs=1e-6)
    msg = mav.MAVLink_set_position_target_local_ned_message(
        0, 1, 191, mav.MAV_FRAME_LOCAL_NED, messages.TARGET_MASK_POSITION_YAW, 5.0, -2.0, -2.0,
        0, 0, 0, 0, 0, 0, 0.3, 0)
    echo = _target(b.ground(msg))
    assert (echo.x, echo.y, echo.z, echo.yaw) == pytest.approx((5.0 + s[0], -2.0 + s[1], -2.0, 0.3), abs=1e-6)
    # yaw and z masked: only x, y move
    msg = mav.MAVLink_set_position_target_local_ned_message(
        0, 1, 0, mav.MAV_FRAME_LOCAL_NED,
        mav.POSITION_TARGET_TYPEMASK_YAW_IGNORE | mav.POSITION_TARGET_TYPEMASK_Z_IGNORE,
        6.0, 1.0, float("nan"), 0, 0, 0, 0, 0, 0, float("nan"), 0)
    echo = _target(b.ground(msg))
    assert (echo.x, echo.y, echo.z, echo.yaw) == pytest.approx((6.0 + s[0], 1.0 + s[1], -2.0, 0.3), abs=1e-6)
    for t in range(10, 1010, 10):  # the 1 Hz broadcast carries the new target too
        out = b.state(_state(3.0, 2.0, 1.0), t_ms=t)
        if _of(out, "POSITION_TARGET_LOCAL_NED"):
            break
    assert (_target(out).x, _target(out).y) == pytest.approx((6.0 + s[0], 1.0 + s[1]), abs=1e-6)
    # a NaN in a used field drops the message, with a STATUSTEXT naming it
    before = b.c.counters.nan_dropped
    msg = mav.MAVLink_set_position_target_local_ned_message(
        0, 1, 0, mav.MAV_FRAME_LOCAL_NED, 0, float("nan"), 1.0, -1.0, 0, 0, 0, 0, 0, 0, 0.0, 0)
    out = b.ground(msg)
    assert _texts(out) == ["SET_POSITION_TARGET x=nan not finite: refused"]
    assert not _of(out, "POSITION_TARGET_LOCAL_NED")
    assert b.c.counters.nan_dropped == before + 1
    assert b.c.reference().x == pytest.approx(6.0)


def test_a_non_finite_set_position_target_is_refused_with_a_statustext_once_a_second():
    b = Bench(sysid=1)
    b.state(_state(3.0, 2.0, 1.0), t_ms=0)
    ref0 = b.c.reference()

    def target(x, y=0.0):
        return mav.MAVLink_set_position_target_local_ned_message(
            0, 1, 191, mav.MAV_FRAME_LOCAL_NED, messages.TARGET_MASK_POSITION_YAW, x, y, -1.0,
            0, 0, 0, 0, 0, 0, 0.0, 0)

    out = b.ground(target(math.nan))
    assert _texts(out) == ["SET_POSITION_TARGET x=nan not finite: refused"]
    assert not _of(out, "POSITION_TARGET_LOCAL_NED") and b.c.reference() == ref0
    assert b.c.counters.nan_dropped == 1
    assert _texts(b.ground(target(0.0, math.inf))) == ["SET_POSITION_TARGET y=inf not finite: refused"]
    texts = []
    for k in range(50):  # a flood: one text per reason per second, the rest counted
        texts += _texts(b.ground(target(math.nan)))
        b.state(_state(3.0, 2.0, 1.0), t_ms=10 * (k + 1))
    assert texts == [] and b.c.counters.status_suppressed == 50 and b.c.counters.nan_dropped == 52
    b.state(_state(3.0, 2.0, 1.0), t_ms=1000)  # one second after the first text
    assert _texts(b.ground(target(math.nan))) == [
        "SET_POSITION_TARGET x=nan not finite: refused (50 more like it not reported)"]
    assert b.c.reference() == ref0


def test_set_position_target_to_a_follower_is_refused():
    b = Bench(sysid=2)
    b.state(_state(1.0, 0.5, 1.0))
    msg = mav.MAVLink_set_position_target_local_ned_message(
        0, 2, 191, mav.MAV_FRAME_LOCAL_NED, 0, 5.0, -2.0, -2.0, 0, 0, 0, 0, 0, 0, 0.3, 0)
    out = b.ground(msg)
    assert any("not the leader" in t for t in _texts(out))
    assert b.c.reference().x == pytest.approx(3.0)


@pytest.mark.parametrize("kind", ["manual_control", "rc_override"])
def test_yaw_stick_moves_the_heading_reference_at_the_set_rate(kind):
    b = Bench(sysid=1, overrides=["companion.yaw_stick_rate_radps=0.4"])
    b.state(_state(3.0, 2.0, 1.0), t_ms=0)
    yaw0 = b.c.reference().yaw
    for k in range(1, 201):  # 2 s at 100 Hz, stick at +50 % sent at 10 Hz
        if k % 10 == 1:
            if kind == "manual_control":
                b.ground(mav.MAVLink_manual_control_message(1, 0, 0, 500, 500, 0))
            else:
                b.ground(mav.MAVLink_rc_channels_override_message(1, 191, 0, 0, 0, 1750, 0, 0, 0, 0))
        b.state(_state(3.0, 2.0, 1.0), t_ms=10 * k)
    assert b.c.reference().yaw - yaw0 == pytest.approx(0.5 * 0.4 * 2.0, abs=0.005)
    # last input at t = 1.91 s: it holds for stick_timeout_s (1 s), then counts as centred
    for k in range(201, 501):
        b.state(_state(3.0, 2.0, 1.0), t_ms=10 * k)
    assert b.c.reference().yaw - yaw0 == pytest.approx(0.5 * 0.4 * (2.91 - 0.01), abs=0.005)


def test_stick_to_a_follower_is_ignored():
    b = Bench(sysid=2)
    b.state(_state(1.0, 0.5, 1.0), t_ms=0)
    b.ground(mav.MAVLink_manual_control_message(2, 0, 0, 500, 1000, 0))
    b.state(_state(1.0, 0.5, 1.0), t_ms=500)
    assert b.c.reference().yaw == 0.0


# ------------------------------------------------------------------ commands

def _ack(out):
    acks = _of(out, "COMMAND_ACK")
    assert len(acks) == 1
    return acks[0]


def _cmd(command, p1=0.0, p2=0.0, p7=0.0, target=1):
    return mav.MAVLink_command_long_message(target, 191, command, 0, p1, p2, 0, 0, 0, 0, p7)


def test_commands_are_acknowledged():
    b = Bench(sysid=1, overrides=["companion.autostart=false"])
    ground = _state(3.0, 2.0, 0.0)
    b.state(ground)
    a = _ack(b.ground(_cmd(mav.MAV_CMD_NAV_TAKEOFF)))
    assert (a.command, a.result) == (mav.MAV_CMD_NAV_TAKEOFF, mav.MAV_RESULT_DENIED)  # disarmed
    assert (a.target_system, a.target_component) == (255, 190)
    assert _ack(b.ground(_cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, p1=1))).result == mav.MAV_RESULT_ACCEPTED
    assert b.c.flight.state == FlightState.ARMED
    out = b.state(ground)
    assert _of(out, "HEARTBEAT", Port.RADIO)[0].base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED  # announced at once
    assert _ack(b.ground(_cmd(mav.MAV_CMD_NAV_TAKEOFF, p7=2.0))).result == mav.MAV_RESULT_ACCEPTED
    assert b.c.flight.state == FlightState.FLYING and b.c.reference().alt == 2.0
    b.state(_state(3.0, 2.0, 1.5))
    a = _ack(b.ground(_cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, p1=0)))
    assert a.result == mav.MAV_RESULT_DENIED  # airborne
    assert _ack(b.ground(_cmd(mav.MAV_CMD_NAV_LAND), port=Port.GCS)).result == mav.MAV_RESULT_ACCEPTED
    assert b.c.flight.state == FlightState.LANDING
    out = b.ground(_cmd(mav.MAV_CMD_DO_SET_MODE))
    assert _ack(out).result == mav.MAV_RESULT_UNSUPPORTED
    assert _ack(b.ground(_cmd(mav.MAV_CMD_NAV_TAKEOFF, p7=float("nan")))).result == mav.MAV_RESULT_DENIED
    assert b.ground(_cmd(mav.MAV_CMD_NAV_LAND, target=2)) == []  # not for this vehicle
    forced = _cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, p1=0, p2=21196)
    assert _ack(b.ground(forced)).result == mav.MAV_RESULT_ACCEPTED and b.c.flight.state == FlightState.DISARMED


def test_replies_go_back_on_the_port_of_the_request():
    b = Bench(sysid=1)
    b.state(_state(3.0, 2.0, 1.0))
    out = b.ground(_cmd(mav.MAV_CMD_NAV_LAND), port=Port.GCS)
    assert [o.port for o in out if o.msg.get_type() == "COMMAND_ACK"] == [Port.GCS]


# ------------------------------------------------------------------ robustness

def test_nan_state_frames_are_dropped_and_counted():
    b = Bench(sysid=1)
    good = _state(3.0, 2.0, 1.0)
    b.state(good, t_ms=0)
    u0 = b.c.command
    bad = good.copy()
    bad[5] = math.nan
    out = b.state(bad, t_ms=10)
    assert b.c.counters.nan_dropped == 1 and b.c.counters.steps == 1
    hil = _of(out, "HIL_ACTUATOR_CONTROLS")  # answered with the held command: lockstep goes on
    assert len(hil) == 1 and hil[0].time_usec == 10_000
    assert_allclose(hil[0].controls[:4], u0, rtol=1e-6, atol=1e-7)
    bad = good.copy()
    bad[0] = math.inf
    b.state(bad, t_ms=20)
    assert b.c.counters.nan_dropped == 2 and b.c.counters.steps == 1
    b.peer(2, _state(math.nan, 0.0, 1.0))
    assert b.c.counters.nan_dropped == 3 and not b.c.neighbours.fresh(2, b.c.clock_s)
    b.state(good, t_ms=30)
    assert b.c.counters.steps == 2 and np.all(np.isfinite(b.c.command))


def test_position_without_matching_attitude_does_not_step():
    b = Bench(sysid=1)
    b.state(_state(3.0, 2.0, 1.0), t_ms=0)
    b.c.receive(Port.AUTOPILOT, b.fc.relay(messages.attitude(10, _state(3.0, 2.0, 1.0))))
    b.c.receive(Port.AUTOPILOT, b.fc.relay(messages.local_position(20, _state(3.0, 2.0, 1.0))))
    assert b.c.counters.unpaired_states == 1 and b.c.counters.steps == 1


def test_clock_going_back_resets_neighbours():
    b = Bench(sysid=2)
    b.state(_state(1.0, 0.5, 1.0), t_ms=50_000)
    b.peer(3, _state(-1.0, -2.0, 1.0))
    out = b.state(_state(1.0, 0.5, 1.0), t_ms=10)
    assert any("clock went back" in t for t in _texts(out))
    assert 3 not in b.c.neighbours and b.c.counters.clock_resets == 1


def test_broadcast_rates_follow_the_companion_clock():
    b = Bench(sysid=1, overrides=["companion.broadcast_rate_hz=20"])
    counts = {"HEARTBEAT": 0, "LOCAL_POSITION_NED": 0, "ATTITUDE": 0, "POSITION_TARGET_LOCAL_NED": 0}
    for k in range(300):  # 3 s
        out = b.state(_state(3.0, 2.0, 1.0), t_ms=10 * k)
        for mtype in counts:
            counts[mtype] += len(_of(out, mtype, Port.RADIO))
    assert counts == {"HEARTBEAT": 3, "LOCAL_POSITION_NED": 60, "ATTITUDE": 60, "POSITION_TARGET_LOCAL_NED": 3}


def test_the_configuration_id_goes_in_two_successive_state_bursts():
    """CFG_VER goes out on the radio first and CFG_ID (stamped with CFG_VER's time) with the
    next state burst, never both in one step: with one burst they outlast a slot on a
    57600-baud modem (docs/protocol.md, Fleet configuration)."""
    b = Bench(sysid=1)
    steps = []  # (t_ms, a state burst?, [(name, time_boot_ms) of the CFG reports])
    for k in range(300):  # 3 s
        out = b.state(_state(3.0, 2.0, 1.0), t_ms=10 * k)
        cfg = [(m.name, m.time_boot_ms) for m in _of(out, "NAMED_VALUE_INT", Port.RADIO) if m.name.startswith("CFG")]
        steps.append((10 * k, bool(_of(out, "LOCAL_POSITION_NED", Port.RADIO)), cfg))
    vers = [k for k, (_, _, cfg) in enumerate(steps) if any(n == "CFG_VER" for n, _ in cfg)]
    assert len(vers) >= 3  # at the start, then at 1 Hz
    assert steps[vers[0]][1]  # the announcement at the start rides on the first burst
    for k in vers:
        t_ver = steps[k][2][0][1]
        assert steps[k][2] == [("CFG_VER", t_ver)]
        nxt = next(j for j in range(k + 1, len(steps)) if steps[j][1])  # the next state burst
        assert steps[nxt][2] == [("CFG_ID", t_ver)] and steps[nxt][0] - steps[k][0] <= 100
        assert all(not steps[j][2] for j in range(k + 1, nxt))


def test_named_value_int_times_never_go_back_across_a_gap_in_the_states():
    """A CFG_ID waiting for its burst carries its CFG_VER's time; when the states stop while
    it waits (refused, a stalled link) and come back 13 s later, the link-health report due
    then waits for it: the vehicle's NAMED_VALUE_INT time_boot_ms never goes back (it went
    from the health report's 13 s later time back to the CFG_ID's)."""
    b = Bench(sysid=1)
    stamps: list[tuple[int, str]] = []
    t = 0
    gap_done = False
    while t < 20000:
        out = b.state(_state(3.0, 2.0, 1.0), t_ms=t)
        stamps += [(m.time_boot_ms, m.name) for m in _of(out, "NAMED_VALUE_INT", Port.RADIO)]
        if not gap_done and t > 1500 and b.c._cfg_next:  # a CFG_ID waits: the states stop for 13 s
            t += 13000
            gap_done = True
        else:
            t += 10
    assert gap_done
    assert all(a[0] <= b_[0] for a, b_ in zip(stamps, stamps[1:])), \
        [(a, b_) for a, b_ in zip(stamps, stamps[1:]) if a[0] > b_[0]]
    names = {n for _, n in stamps}
    assert {"CFG_VER", "CFG_ID", "SIG_DROP"} <= names  # the health reports still go out


def test_a_clock_reset_drops_a_waiting_cfg_id_of_the_old_clock():
    """The autopilot's clock went back while a CFG_ID waited for its burst: it is not sent
    (no CFG_VER of the new clock pairs with it); the next report pairs anew."""
    b = Bench(sysid=1)
    b.state(_state(3.0, 2.0, 1.0), t_ms=5000)  # the first step: CFG_VER (announcement), CFG_ID waits
    assert b.c._cfg_next
    sent = []
    for k in range(200):  # the clock went back to 0 (a reset): 2 s
        out = b.state(_state(3.0, 2.0, 1.0), t_ms=10 * k)
        sent += [(m.name, m.time_boot_ms) for m in _of(out, "NAMED_VALUE_INT", Port.RADIO) if m.name.startswith("CFG")]
    assert sent and ("CFG_ID", 5000) not in sent
    vers = {t for n, t in sent if n == "CFG_VER"}
    assert all(t in vers for n, t in sent if n == "CFG_ID")  # every CFG_ID pairs with a CFG_VER sent


def test_long_statustext_is_chunked():
    msgs = messages.statustext(mav.MAV_SEVERITY_WARNING, "x" * 120, 7)
    assert [len(m.text) for m in msgs] == [50, 50, 20]
    assert {m.id for m in msgs} == {7} and [m.chunk_seq for m in msgs] == [0, 1, 2]
    assert len(messages.statustext(mav.MAV_SEVERITY_WARNING, "short", 8)) == 1


def test_waiting_for_a_first_state_is_told_to_the_ground_station_link_not_the_radio():
    """Before its first state a companion's silence notice is wall-clock traffic: on the GCS
    link (and the log) only, so it never lands on a lockstep run's air; chunk ids untouched."""
    b = Bench(sysid=2)
    chunk = b.c._chunk_id
    out = b.c.autopilot_silent(2.0)
    assert [(o.port, o.msg.get_type()) for o in out] == [(Port.GCS, "STATUSTEXT")]
    assert out[0].msg.text == "waiting for the autopilot: no state for 2.0 s" and out[0].msg.id == 0
    assert b.c._chunk_id == chunk and not b.c.failsafe


def test_autopilot_silence_reports_failsafe_then_recovery():
    b = Bench(sysid=1)
    b.state(_state(3.0, 2.0, 1.0), t_ms=0)
    out = b.c.autopilot_silent(2.5)
    assert any("failsafe" in t for t in _texts(out))
    hb = _of(out, "HEARTBEAT", Port.RADIO)[0]
    assert hb.system_status == mav.MAV_STATE_CRITICAL
    out = b.state(_state(3.0, 2.0, 1.0), t_ms=10)
    assert "autopilot link restored" in _texts(out)
    assert _of(out, "HEARTBEAT", Port.RADIO)[0].system_status == mav.MAV_STATE_ACTIVE


def test_sysid_outside_the_fleet_is_refused():
    from flightcore.errors import ConfigError

    with pytest.raises(ConfigError, match="--sysid 4 must be in 1..3"):
        Companion(4, Setup.load("paper-cyclic"))


def test_attitude_yaw_is_sent_in_minus_pi_to_pi():
    """common.xml: ATTITUDE.yaw is -pi..+pi; a heading that wound past pi is wrapped."""
    from companion import messages

    s = np.zeros(12)
    for yaw in (5.8, -4.0, 3 * math.pi + 0.1, 0.3):
        s[5] = yaw
        y = messages.attitude(0, s).yaw
        assert -math.pi <= y <= math.pi and abs(math.remainder(y - yaw, 2 * math.pi)) < 1e-12


# ------------------------------------------------------------------ the kill switch (forced disarm)

def test_forced_disarm_in_flight_stops_the_motors_at_once():
    """The unforced disarm stays refused in the air; with param2 = 21196 the vehicle disarms
    at once: ACK ACCEPTED, a CRITICAL STATUSTEXT, a disarmed HEARTBEAT with them, thrust 0 from
    the next step; a repeated kill (the console sends it until a HEARTBEAT shows it) is answered
    with a HEARTBEAT again, without the STATUSTEXT."""
    b = Bench(sysid=2)
    air = _state(1.0, 0.5, 1.5)
    b.state(air)
    b.state(air)
    assert b.c.flight.state == FlightState.FLYING and b.c.command[0] > 0.3
    assert _ack(b.ground(_cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, p1=0, target=2))).result == mav.MAV_RESULT_DENIED
    assert b.c.flight.state == FlightState.FLYING
    out = b.ground(_cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, p1=0, p2=21196, target=0))  # fleet-wide form
    a = _ack(out)
    assert (a.command, a.result, a.target_system) == (mav.MAV_CMD_COMPONENT_ARM_DISARM, mav.MAV_RESULT_ACCEPTED, 255)
    assert b.c.flight.state == FlightState.DISARMED and not b.c.armed
    assert {m.severity for m in _of(out, "STATUSTEXT")} == {mav.MAV_SEVERITY_CRITICAL}
    assert _texts(out) == ["forced disarm by 255/190: motors off at 1.50 m (FLYING)"]
    assert len(_of(out, "STATUSTEXT", Port.GCS)) == len(_of(out, "STATUSTEXT", Port.RADIO))
    beat = _of(out, "HEARTBEAT", Port.RADIO)  # with the ACK: the console need not wait for the 1 Hz one
    assert len(beat) == 1 and not beat[0].base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    assert {o.port for o in out if o.msg.get_type() == "HEARTBEAT"} == {Port.RADIO, Port.GCS}
    nxt = b.state(_state(1.0, 0.5, 1.45, vz=-0.5))
    hil = _of(nxt, "HIL_ACTUATOR_CONTROLS")[0]
    assert list(hil.controls[:4]) == [0.0, 0.0, 0.0, 0.0] and not hil.mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    hb, steps = _of(nxt, "HEARTBEAT", Port.RADIO), 1
    while not hb and steps < 10:  # the announcing HEARTBEAT goes in the vehicle's slot (33 ms for 2 of 3)
        hb, steps = _of(b.state(_state(1.0, 0.5, 1.4, vz=-0.9)), "HEARTBEAT", Port.RADIO), steps + 1
    assert steps * TICK_MS <= 50, f"disarmed HEARTBEAT after {steps} steps"
    assert hb and not hb[0].base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED and hb[0].custom_mode == FlightState.DISARMED
    again = b.ground(_cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, p1=0, p2=21196, target=2))
    assert _ack(again).result == mav.MAV_RESULT_ACCEPTED and not _of(again, "STATUSTEXT")
    assert len(_of(again, "HEARTBEAT", Port.RADIO)) == 1  # every copy of the kill is answered by one
    plain = b.ground(_cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, p1=0, target=2))
    assert _ack(plain).result == mav.MAV_RESULT_ACCEPTED and not _of(plain, "HEARTBEAT")


def test_forced_disarm_while_landing_and_a_wrong_magic_is_not_forced():
    b = Bench(sysid=1)
    air = _state(0.0, 0.0, 2.0)
    b.state(air)
    b.ground(_cmd(mav.MAV_CMD_NAV_LAND))
    assert b.c.flight.state == FlightState.LANDING
    assert _ack(b.ground(_cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, p1=0, p2=21195))).result == mav.MAV_RESULT_DENIED
    out = b.ground(_cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, p1=0, p2=21196))
    assert _ack(out).result == mav.MAV_RESULT_ACCEPTED and b.c.flight.state == FlightState.DISARMED
    assert any("(LANDING)" in t for t in _texts(out))


# ------------------------------------------------------------------ duplicate sysids

def test_own_echo_is_ignored_but_another_source_with_our_sysid_is_an_error():
    """A frame of our own sysid that is one of ours (a reflecting radio) is an echo; one we
    never sent is another source claiming the sysid: a STATUSTEXT error naming what it sent,
    at most every 5 s of companion clock."""
    b = Bench(sysid=2)
    own = _state(1.0, 0.5, 1.0)
    for k in range(10):  # vehicle 2 of 3 broadcasts in its slot, a third of a period after the first step
        radio = [o.msg for o in b.state(own, t_ms=k * TICK_MS) if o.port == Port.RADIO]
        if radio:
            break
    assert radio, "the first state burst"
    ours = k * TICK_MS / 1000.0
    echo = FrameCodec(2, mav.MAV_COMP_ID_ONBOARD_COMPUTER)
    for m in radio:
        assert b.c.receive(Port.RADIO, echo.relay(m)) == []
    assert b.c.duplicates.echoes == len(radio) and b.c.duplicates.foreign == 0
    other = FrameCodec(2, mav.MAV_COMP_ID_ONBOARD_COMPUTER)  # a second companion started as --sysid 2
    other._tx.seq = 77
    rep = b.c.receive(Port.RADIO, other.relay(messages.local_position(123_450, _state(-3.0, 2.0, 1.2))))
    errs = [m for m in _of(rep, "STATUSTEXT", Port.RADIO) if m.severity == mav.MAV_SEVERITY_ERROR]
    text = "".join(_texts(rep))
    assert errs and "duplicate sysid 2: another source sends as vehicle 2 (LOCAL_POSITION_NED compid 191 seq 77, " \
        f"its time_boot_ms 123.450 s (ours {ours:.3f} s)); 1 frame(s) so far: check --sysid" == text
    assert b.c.duplicates.foreign == 1
    hb = other.relay(messages.heartbeat(True, FlightState.ARMED, True, mav.MAV_STATE_ACTIVE))
    assert b.c.receive(Port.RADIO, hb) == []  # reported less than 5 s ago: counted only
    assert b.c.duplicates.foreign == 2 and "HEARTBEAT" in b.c.duplicates.last
    assert not b.c.neighbours.entry(2)  # never taken as a neighbour
    for k in range(1, 520):
        b.state(own, t_ms=k * TICK_MS)
    rep = b.c.receive(Port.RADIO, other.relay(messages.attitude(5_200, own)))
    assert "3 frame(s) so far" in "".join(_texts(rep))


def test_neighbour_table_reports_each_lost_and_restored_transition_once():
    """The table's freshness transitions: a first hearing is no event, a silence past the
    timeout is one "lost" with its age, hearing again one "restored"; sysids outside the
    fleet and never-heard ones are skipped; the same answers from sysids or watch_rows."""
    from companion.neighbours import NeighbourTable
    from flightcore import step

    nb = NeighbourTable(own_sysid=1, timeout_s=0.5, n=4)
    rows = nb.watch_rows([2, 3, 4, 9])  # 9 is no vehicle of this fleet
    for s in (2, 3):
        nb.on_position(s, 1.0, 2.0, -1.0, 0.0, 0.0, 0.0, t=0.0)
        nb.on_attitude(s, 0.1, 0.0, t=0.0)
    assert nb.refresh_rows(0.1, rows) == []  # first heard: no event, but marked heard-fresh
    assert nb.table[1, step.NB_EVER] == 1.0 and nb.table[2, step.NB_EVER] == 1.0
    assert nb.table[3, step.NB_EVER] == 0.0  # 4: never heard
    nb.on_position(3, 1.0, 2.0, -1.0, 0.0, 0.0, 0.0, t=0.4)
    nb.on_attitude(3, 0.1, 0.0, t=0.4)
    ev = nb.refresh_rows(0.7, rows)  # 2 silent 0.7 s > 0.5 s; 3 heard 0.3 s ago
    assert [(s, f) for s, f, _ in ev] == [(2, False)] and ev[0][2] == pytest.approx(0.7, abs=1e-12)
    assert nb.refresh(0.8, [2, 3, 4, 9]) == []  # once per transition
    nb.on_position(2, 1.0, 2.0, -1.0, 0.0, 0.0, 0.0, t=0.9)
    nb.on_attitude(2, 0.1, 0.0, t=0.9)
    ev = nb.refresh(1.0, [2, 3, 4, 9])  # 2 back; 3 now silent 0.6 s
    assert [(s, f) for s, f, _ in ev] == [(2, True), (3, False)]
    assert ev[1][2] == pytest.approx(0.6, abs=1e-12)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 1e30])
def test_implausible_values_from_the_wire_are_refused_in_every_position(bad):
    from companion.checks import MAX_POSITION_M, MAX_SPEED_MPS, plausible_attitude, plausible_position

    good = [MAX_POSITION_M, -MAX_POSITION_M, 0.0, MAX_SPEED_MPS, -MAX_SPEED_MPS, 0.0]  # the bounds are allowed
    assert plausible_position(*good) and plausible_attitude(0.1, -6.29, 3.0, -100.0)
    for k in range(6):
        v = list(good)
        v[k] = bad
        assert not plausible_position(*v), (k, v)
    for k in range(4):
        v = [0.1, -6.29, 3.0, -100.0]
        v[k] = bad
        assert not plausible_attitude(*v), (k, v)
    assert not plausible_position(MAX_POSITION_M + 1e-9, 0, 0, 0, 0, 0)
    assert not plausible_attitude(0.0, 0.0, 0.0, 100.0 + 1e-9)


def test_a_neighbour_state_taken_from_its_fields_does_what_its_message_does():
    """companion.ground.take_neighbour_state (the radio link's direct reader) leaves the
    neighbour table, slot phases and counters as handing the same LOCAL_POSITION_NED and
    ATTITUDE to Companion.receive does, for plausible and implausible values, and declines
    (False, nothing changed) what receive must judge: this vehicle's own sysid, another
    component, a sysid outside the fleet, a frame before the first step."""
    from companion import ground

    rng = np.random.default_rng(7)
    by_message, by_fields = Bench(sysid=3), Bench(sysid=3)
    codec = FrameCodec(3, mav.MAV_COMP_ID_ONBOARD_COMPUTER)
    pos, att = mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mav.MAVLINK_MSG_ID_ATTITUDE
    for b in (by_message, by_fields):
        assert not ground.take_neighbour_state(b.c, pos, 1, mav.MAV_COMP_ID_ONBOARD_COMPUTER, (0,) + (0.0,) * 6)
        b.state(_state(0.0, 0.0, 1.0))
    for k in range(40):
        src = 1 + k % 2
        s = _state(*rng.uniform(-5, 5, 3), yaw=rng.uniform(-3, 3), vx=rng.uniform(-1, 1))
        if k == 17:
            s[0] = 1e6  # no vehicle is 1000 km away: refused and counted both ways
        codec = by_message.peers.setdefault(src, FrameCodec(src, mav.MAV_COMP_ID_ONBOARD_COMPUTER))
        t_ms = 10 * k
        for msg in (codec.relay(messages.local_position(t_ms, s)), codec.relay(messages.attitude(t_ms, s))):
            assert by_message.c.receive(Port.RADIO, msg) == []
            fields = tuple(getattr(msg, f) for f in msg.fieldnames)
            assert ground.take_neighbour_state(by_fields.c, msg.get_msgId(), src, mav.MAV_COMP_ID_ONBOARD_COMPUTER,
                                               fields)
        if k % 10 == 9:
            for b in (by_message, by_fields):
                b.state(_state(0.0, 0.0, 1.0))
    np.testing.assert_array_equal(by_fields.c.neighbours.table, by_message.c.neighbours.table)
    assert by_fields.c.counters == by_message.c.counters and by_fields.c.counters.out_of_range == 1
    assert by_fields.c.schedule.sync._offsets == by_message.c.schedule.sync._offsets
    table = by_fields.c.neighbours.table.copy()
    for src, comp in ((3, mav.MAV_COMP_ID_ONBOARD_COMPUTER), (1, mav.MAV_COMP_ID_AUTOPILOT1),
                      (by_fields.c.neighbours.n + 1, mav.MAV_COMP_ID_ONBOARD_COMPUTER)):
        for msgid in (pos, att):
            assert not ground.take_neighbour_state(by_fields.c, msgid, src, comp, (0,) + (1.0,) * 6)
    np.testing.assert_array_equal(by_fields.c.neighbours.table, table)


_ONBOARD = mav.MAV_COMP_ID_ONBOARD_COMPUTER


@pytest.mark.parametrize("src, comp", [(2, _ONBOARD), (3, _ONBOARD), (2, mav.MAV_COMP_ID_AUTOPILOT1), (255, 190),
                                       (9, _ONBOARD)])
def test_radio_frames_screened_out_unchecked_are_those_handle_does_nothing_with(src, comp):
    """companion.ground.wanted_from_radio drops (False) only frames Companion.receive would
    answer with nothing and only count as ignored or pass over: a neighbour's map position,
    battery and link-health reports; its fleet-agreement reports, this vehicle's own sysid
    (the duplicate-source check) and any other source are wanted. The counters move as
    receive moves them."""
    from companion import ground

    b = Bench(sysid=3)
    b.state(_state(0.0, 0.0, 1.0))
    codec = FrameCodec(src, comp)
    msgs = [messages.global_position_int(100, _state(1.0, 2.0, 1.0), b.c.origin),
            mav.MAVLink_sys_status_message(0, 0, 0, 500, 11800, 900, 60, 0, 0, 0, 0, 0, 0),
            messages.named_value_int(100, "SIG_DROP", 4), messages.named_value_int(100, "VAL_DROP", 0),
            messages.named_value_int(100, "CFG_VER", 1), messages.named_value_int(100, "CFG_ID", 1234)]
    for msg in msgs:
        frame = codec.encode(msg)
        assert frame[7] | frame[8] << 8 | frame[9] << 16 in ground.SCREENED_IDS
        before = b.c.counters.ignored
        wanted = ground.wanted_from_radio(b.c, frame)
        screened = b.c.counters.ignored - before
        b.c.counters.ignored = before
        out = b.c.receive(Port.RADIO, codec.relay(msg))
        name = messages.text_field(getattr(msg, "name", b""))
        expect_wanted = src in (3, 9, 255) or comp != mav.MAV_COMP_ID_ONBOARD_COMPUTER or name.startswith("CFG_")
        assert wanted == expect_wanted, (msg.get_type(), name)
        if not wanted:
            assert out == [] and screened == b.c.counters.ignored - before


def test_own_states_refused_for_two_seconds_enter_the_failsafe_said_once_and_recover():
    b = Bench(sysid=1)
    good = _state(3.0, 2.0, 1.0)
    for k in range(10):
        b.state(good, t_ms=10 * k)
    def flipped(t_ms):  # roll 450 rad: the simulator's vehicle flipped over and over
        out = b.c.receive(Port.AUTOPILOT, b.fc.relay(mav.MAVLink_attitude_message(t_ms, 450.0, 0, 0, 0, 0, 0)))
        return out + b.c.receive(Port.AUTOPILOT, b.fc.relay(messages.local_position(t_ms, good)))

    texts, beats, answered = [], [], []
    for k in range(10, 400):  # 3.9 s of refused states
        out = flipped(10 * k)
        answered.append(len(_of(out, "HIL_ACTUATOR_CONTROLS")))
        texts += _texts(out)
        beats += [(10 * k, m) for m in _of(out, "HEARTBEAT", Port.RADIO)]
    assert texts == ["autopilot states refused for 2.0 s (roll=450 rad implausible): failsafe"]
    # the held command for 2 s (a lockstep bridge goes on), then none: the autopilot's failsafe flies
    assert answered == [1] * 200 + [0] * 190, answered
    critical = [t for t, m in beats if m.system_status == mav.MAV_STATE_CRITICAL]
    assert b.c.failsafe and critical[0] == 2100 and len(critical) >= 2  # the entry's, then at 1 Hz
    assert all(b_ - a <= 1000 for a, b_ in zip(critical, critical[1:]))
    assert b.c.counters.out_of_range == 390 and b.c.counters.steps == 10
    out = b.state(good, t_ms=4000)
    assert "autopilot link restored" in _texts(out) and not b.c.failsafe
    # a refusal shorter than the threshold is no failsafe
    for k in range(401, 580):
        assert not _texts(flipped(10 * k))
    assert not b.c.failsafe


def test_attitude_broadcast_angles_stay_in_common_xml_ranges():
    s = _state(0.0, 0.0, 1.0, roll=5.16, pitch=-4.0)
    m = messages.attitude(0, s)
    # pitch -4.0 is 2.28 rad wound once: past the vertical, so pi - 2.28 with roll and yaw turned by pi
    assert abs(m.pitch - (math.pi - (2 * math.pi - 4.0))) < 1e-9
    assert abs(m.roll - math.remainder(5.16 + math.pi, 2 * math.pi)) < 1e-9
    assert -math.pi <= m.roll <= math.pi and -math.pi / 2 <= m.pitch <= math.pi / 2 and -math.pi <= m.yaw <= math.pi
    m = messages.attitude(0, _state(0.0, 0.0, 1.0, roll=0.1, pitch=-0.2))
    assert (m.roll, m.pitch) == pytest.approx((0.1, -0.2), abs=1e-7)  # (float32 on the wire)
