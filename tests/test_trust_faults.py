"""Faults, in process (companions + paper dynamics, lockstep; see test_companion_closed_loop):
a silent neighbour leaves and rejoins the consensus, a vehicle that hears no one holds its
position, a lost ground station means hold then land (never when no GCS was heard), a lost
leader means hold or, with ``companion.leader_failover``, the lowest live sysid tracks the
CM; every event is a STATUSTEXT."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config import Setup
from companion.model import FlightState, Port
from companion.runner import Runner
from companion.vehicle import Companion
from mavio.link import mavlink2 as mav

from sitl_fakes import QuietLink  # tests/ is on sys.path (pytest rootdir-relative import)
from test_companion_closed_loop import Fleet, _distances

SIDE = math.sqrt(3.0)


class EventFleet(Fleet):
    """The closed-loop fleet, keeping every STATUSTEXT each companion sent: (t, sysid, text)."""

    def __init__(self, setup):
        super().__init__(setup)
        self.events: list[tuple[float, int, str]] = []
        for i, c in enumerate(self.comps):
            c.status = self._recording(c.status, i + 1)

    def _recording(self, status, sysid):
        def wrapped(severity, text):
            self.events.append((self.t, sysid, text))
            return status(severity, text)
        return wrapped

    def texts(self, sysid=None):
        return [e[2] for e in self.events if sysid is None or e[1] == sysid]

    def gcs_heartbeat(self):
        hb = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
        for c in self.comps:
            c.receive(Port.RADIO, self.gcs.relay(hb))


def fleet(*overrides):
    return EventFleet(Setup.load("paper-cyclic", list(overrides)))


def virtual_cm(f: Fleet, sysids) -> np.ndarray:
    """Mean of p_j - s_j over ``sysids``: the formation centre those vehicles stand for."""
    s = f.mission.slots
    return np.mean([f.states[j - 1, :2] - s[j - 1, :2] for j in sysids], axis=0)


def test_silent_neighbour_leaves_the_consensus_and_rejoins_with_events():
    f = fleet()
    f.run(30.0)
    f.muted.append((3, 30.0, 35.0))
    f.run(10.0)
    assert any(t.startswith("neighbour 3 lost") for t in f.texts(1))  # the leader watches everyone
    assert "neighbour 3 restored" in f.texts(1)
    f.run(80.0)  # the reference jumps at 60 s; converged again at 120 s
    assert np.all(np.abs(_distances(f.states[:, :2]) - SIDE) < 0.05)


def test_a_vehicle_that_hears_no_one_holds_its_position():
    f = fleet()
    f.run(66.0)  # the formation is moving towards (10, 0) since t = 60 s
    f.muted += [(1, 66.0, 1e9), (3, 66.0, 1e9)]
    f.run(2.0)
    c2 = f.comps[1]
    assert c2.hold_reason == "hears no one" and "hears no one: holding position" in f.texts(2)
    hold = np.array(c2.hold_point[:2])
    assert np.linalg.norm(f.states[1, 6:8]) > 0.05  # it was moving when the hold began
    f.run(25.0)
    assert np.linalg.norm(f.states[1, :2] - hold) < 0.05, (f.states[1, :2], hold)
    assert abs(f.states[1, 2] - 1.0) < 0.05
    f.muted.clear()
    f.run(1.0)
    assert "hears no one no more: formation resumed" in f.texts(2) and c2.hold_point is None


def test_ground_station_loss_holds_then_lands_after_the_timeout():
    f = fleet("companion.gcs_loss_land_s=10")
    for _ in range(40):  # a GCS heard at 1 Hz for 40 s
        f.gcs_heartbeat()
        f.run(1.0)
    for c in f.comps:
        f.events += [(f.t, c.sysid, "runner: gcs lost")]
        c.gcs_lost(5.0)
    cm0 = f.states[:, :2].mean(axis=0)
    f.run(9.0)  # hold: the reference no longer follows the schedule
    assert np.linalg.norm(f.states[:, :2].mean(axis=0) - cm0) < 0.05
    assert all(c.flight.state == FlightState.FLYING for c in f.comps)
    assert any(t.startswith("ground station lost (5.0 s): holding, landing in 10 s") for t in f.texts(1))
    f.run(25.0)  # passes t = 60 s, when the schedule would move the CM to (10, 0)
    assert all(c.flight.state == FlightState.DISARMED for c in f.comps)
    assert np.all(f.states[:, 2] < 0.05)
    assert np.linalg.norm(f.states[:, :2].mean(axis=0) - cm0) < 0.1
    assert "ground station lost 10 s: landing" in f.texts(2)


def test_ground_station_back_cancels_the_landing_and_no_gcs_means_no_failsafe():
    f = fleet("companion.gcs_loss_land_s=5")
    f.run(5.0)
    c = f.comps[0]
    c.gcs_lost(5.0)
    f.run(2.0)
    c.gcs_restored()
    f.run(10.0)
    assert c.flight.state == FlightState.FLYING
    assert "ground station back: holding until commanded, landing cancelled" in f.texts(1)


def test_ground_station_back_after_the_landing_began_says_the_landing_continues():
    f = fleet("companion.gcs_loss_land_s=2")
    f.run(5.0)
    c = f.comps[0]
    c.gcs_lost(5.0)
    f.run(2.5)
    assert c.flight.state == FlightState.LANDING and "ground station lost 2 s: landing" in f.texts(1)
    c.gcs_restored()
    assert "ground station back: landing continues" in f.texts(1)
    assert not any("landing cancelled" in t for t in f.texts(1))
    f.run(15.0)  # it goes on to the ground, as the text says
    assert c.flight.state == FlightState.DISARMED and f.states[0, 2] < 0.05
    assert not c.faults.gcs_landed  # a later loss lands again


def test_runner_declares_the_gcs_lost_on_the_wall_clock_only_after_hearing_one():
    now = [0.0]
    c = Companion(1, Setup.load("paper-cyclic", ["companion.gcs_timeout_s=3"]))
    r = Runner(c, QuietLink(), QuietLink(), clock=lambda: now[0], failsafe_timeout_s=100)
    for _ in range(100):  # 10 s with no GCS at all: nothing
        now[0] += 0.1
        r._timers()
    assert c.faults.gcs_lost_t is None
    c.faults.gcs_heartbeats += 1
    r._timers()
    now[0] += 2.9
    r._timers()
    assert c.faults.gcs_lost_t is None
    now[0] += 0.2
    r._timers()
    assert c.faults.gcs_lost_t is not None
    c.faults.gcs_heartbeats += 1
    r._timers()
    assert c.faults.gcs_lost_t is None


class QueuedLink(QuietLink):
    """A link with messages waiting in it (its socket's backlog), read one by one."""

    def __init__(self):
        super().__init__()
        self.queue = []

    def recv(self, timeout_s=0.0):
        return self.queue.pop(0) if self.queue else None

    def pending(self):
        return bool(self.queue)


def _gcs_hb():
    from mavio.codec import FrameCodec
    return FrameCodec(255, 190).relay(
        mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))


def test_a_stalled_runner_reads_the_waiting_heartbeats_before_declaring_the_gcs_lost():
    # SIGSTOP for 6.5 s, then SIGCONT: the pass's select returned nothing (CPython returns
    # empty once its deadline passed) and the timers run with the GCS's HEARTBEATs unread
    now = [0.0]
    c = Companion(1, Setup.load("paper-cyclic", ["companion.gcs_timeout_s=5"]))
    gcs = QueuedLink()
    r = Runner(c, QuietLink(), QuietLink(), gcs=gcs, clock=lambda: now[0], failsafe_timeout_s=100)
    gcs.queue.append(_gcs_hb())
    r._drain(Port.GCS)
    r._timers()
    assert c.faults.gcs_heartbeats == 1
    now[0] += 7.4
    gcs.queue += [_gcs_hb() for _ in range(6)]  # sent at 1 Hz while the process was stopped
    r._timers()
    assert c.faults.gcs_lost_t is None and not gcs.queue and c.faults.gcs_heartbeats == 7
    assert not [m for m in gcs.sent if m.get_type() == "STATUSTEXT"]
    now[0] += 5.1  # a genuine silence is still declared, once
    r._timers()
    lost = "".join(m.text for m in gcs.sent if m.get_type() == "STATUSTEXT")  # one text, in chunks
    assert c.faults.gcs_lost_t is not None and lost == "ground station lost (5.1 s): holding, landing in 30 s"


def _fc_state(t_ms: int) -> list:
    """An autopilot state (ATTITUDE, LOCAL_POSITION_NED at t_ms, hovering at 1 m) as received."""
    from mavio.codec import FrameCodec
    fc = FrameCodec(1, 1)
    return [fc.relay(mav.MAVLink_attitude_message(t_ms, 0, 0, 0, 0, 0, 0)),
            fc.relay(mav.MAVLink_local_position_ned_message(t_ms, 0, 0, -1.0, 0, 0, 0))]


def test_a_stalled_runner_does_not_call_a_waiting_autopilot_state_a_silence():
    now = [0.0]
    c = Companion(1, Setup.load("paper-cyclic"))
    ap, gcs = QueuedLink(), QueuedLink()
    r = Runner(c, ap, QuietLink(), gcs=gcs, clock=lambda: now[0], failsafe_timeout_s=2.0)
    r._last_state = 0.0
    now[0] += 6.5
    ap.queue += _fc_state(6500)  # a state waiting in the socket: read before the silence is judged
    r._timers()
    assert not r._silence_reported and not c.failsafe and not ap.queue and r._last_state == 6.5
    now[0] += 2.5
    r._timers()  # nothing waiting: a silence
    assert r._silence_reported


def test_a_flood_of_other_frames_on_the_autopilot_link_does_not_put_off_the_silence_notice():
    now = [0.0]
    c = Companion(1, Setup.load("paper-cyclic"))
    ap = QueuedLink()
    r = Runner(c, ap, QuietLink(), clock=lambda: now[0], failsafe_timeout_s=2.0)
    r._last_state = 0.0
    now[0] += 3.0
    ap.queue += [_gcs_hb() for _ in range(5000)]  # always something waiting, never a state
    r._timers()
    assert r._silence_reported and len(ap.queue) < 5000


def test_leader_loss_makes_the_followers_hold():
    f = fleet()
    f.run(61.0)
    f.muted.append((1, 61.0, 1e9))
    f.run(2.0)
    assert "leader 1 lost: holding position" in f.texts(2)
    holds = {i: np.array(f.comps[i - 1].hold_point[:2]) for i in (2, 3)}
    f.run(20.0)
    for i in (2, 3):
        assert np.linalg.norm(f.states[i - 1, :2] - holds[i]) < 0.05, i
    assert abs(np.linalg.norm(f.states[1, :2] - f.states[2, :2]) - SIDE) < 0.05


def test_leader_failover_hands_cm_tracking_to_the_lowest_live_sysid():
    f = fleet("companion.leader_failover=true")
    f.run(20.0)
    f.muted.append((1, 20.0, 1e9))
    f.run(90.0)  # the schedule moves the CM to (10, 0) at t = 60 s
    assert f.comps[1].acting_leader == 2 and f.comps[2].acting_leader == 2
    assert "leader 1 lost: vehicle 2 takes over CM tracking" in f.texts(2)
    cm = virtual_cm(f, (2, 3))
    assert np.linalg.norm(cm - np.array([10.0, 0.0])) < 0.05, cm
    assert abs(np.linalg.norm(f.states[1, :2] - f.states[2, :2]) - SIDE) < 0.05
    f.muted.clear()  # the leader is heard again
    f.run(2.0)
    assert f.comps[1].acting_leader == 1 and "leader 1 back: CM tracking by 1" in f.texts(2)


@pytest.mark.parametrize("key, bad", [("gcs_loss_land_s", -1), ("gcs_timeout_s", 0)])
def test_fault_settings_are_checked(key, bad):
    from flightcore.errors import FormationError

    with pytest.raises(FormationError, match=key):
        Setup.load("paper-cyclic", [f"companion.{key}={bad}"])


def test_a_lost_vehicle_is_contracted_out_of_the_graph():
    """Cyclic graph of 4 (i hears i + 1): when 3 falls silent, 2 listens to 4, 3's neighbour;
    when 4 falls silent as well, to 1."""
    from companion import messages
    from mavio.codec import FrameCodec

    c = Companion(2, Setup.load("paper-cyclic", ["vehicles.count=4", "formation.shape='polygon'",
                                                 "vehicles.initial_positions=[[0,0,0],[1,0,0],[2,0,0],[3,0,0]]"]))
    fc, peers = FrameCodec(2, 1), {j: FrameCodec(j, 191) for j in (1, 3, 4)}
    s = np.zeros(12)
    s[2] = 1.0

    def step(t_ms, talking):
        for j in talking:
            for m in (messages.local_position(t_ms, s), messages.attitude(t_ms, s)):
                c.receive(Port.RADIO, peers[j].relay(m))
        c.receive(Port.AUTOPILOT, fc.relay(messages.attitude(t_ms, s)))
        c.receive(Port.AUTOPILOT, fc.relay(messages.local_position(t_ms, s)))

    for k in range(50):
        step(k * 10, (1, 3, 4))
    assert c.row == [2]  # 0-based: vehicle 3
    for k in range(50, 200):
        step(k * 10, (1, 4))
    assert c.row == [3]  # vehicle 4
    for k in range(200, 350):
        step(k * 10, (1,))
    assert c.row == [0] and c.hold_reason is None  # vehicle 1, and it is heard: no hold


class _Feed(QuietLink):
    """QuietLink that hands out queued messages, over a stand-in serial port."""

    def __init__(self):
        super().__init__()
        self.queue = []

        class _Conn:
            port = type("Port", (), {"expect_hangup": False})()

        self.conn = _Conn()

    def recv(self, timeout_s=0.0):
        return self.queue.pop(0) if self.queue else None

    def pending(self):
        return bool(self.queue)


def test_an_autopilot_powering_off_is_the_end_of_the_run_not_a_lost_link(caplog):
    """The bridge's last HEARTBEAT says MAV_STATE_POWEROFF: the silence that follows is not
    reported (no STATUSTEXT, no WARNING) and the serial ports take a hang-up for the end."""
    import logging

    from mavio.link import mavlink2

    now = [0.0]
    c = Companion(1, Setup.load("paper-cyclic"))
    ap, radio = _Feed(), _Feed()
    r = Runner(c, ap, radio, clock=lambda: now[0], failsafe_timeout_s=2.0)
    hb = mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_GENERIC, 0, 0,
                                            mavlink2.MAV_STATE_POWEROFF, 3)
    ap.queue.append(hb)
    with caplog.at_level(logging.INFO, logger="companion"):
        r._drain_autopilot()
        assert r.autopilot_off and ap.conn.port.expect_hangup and radio.conn.port.expect_hangup
        now[0] += 5.0
        r._timers()
    assert not [m for m in radio.sent if m.get_type() == "STATUSTEXT"]
    assert "powering off (the end of the run)" in caplog.text and "since the autopilot powered off" in caplog.text
    assert not [rec for rec in caplog.records if rec.levelno >= logging.WARNING]
    # without the announcement, the same silence is reported: before a first state to the log
    # and a ground-station link (not the radio: docs/sitl.md, Determinism), in flight on the radio
    c2, ap2, radio2, gcs2 = Companion(1, Setup.load("paper-cyclic")), _Feed(), _Feed(), _Feed()
    r2 = Runner(c2, ap2, radio2, gcs2, clock=lambda: now[0], failsafe_timeout_s=2.0)
    now[0] += 5.0
    r2._timers()
    assert [m.text for m in gcs2.sent if m.get_type() == "STATUSTEXT"] == [
        "waiting for the autopilot: no state for 5.0 s"]
    assert not [m for m in radio2.sent if m.get_type() == "STATUSTEXT"]
    c3, ap3, radio3 = Companion(1, Setup.load("paper-cyclic")), _Feed(), _Feed()
    r3 = Runner(c3, ap3, radio3, clock=lambda: now[0], failsafe_timeout_s=2.0)
    ap3.queue += [mavlink2.MAVLink_attitude_message(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
                  mavlink2.MAVLink_local_position_ned_message(0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0)]
    r3._drain_autopilot()
    assert c3.counters.steps == 1
    now[0] += 5.0
    r3._timers()
    assert any("autopilot link silent" in m.text for m in radio3.sent if m.get_type() == "STATUSTEXT")


def test_a_serial_hang_up_announced_is_logged_at_info(caplog):
    import logging
    import os
    import tty

    from mavio.serialport import SerialPort, parse_serial_url

    master, slave = os.openpty()
    tty.setraw(master)
    port = SerialPort(parse_serial_url(f"{os.ttyname(slave)},57600"), retry_s=60.0)
    os.close(slave)
    try:
        port.expect_hangup = True
        os.close(master)
        with caplog.at_level(logging.INFO, logger="mavio"):
            for _ in range(50):
                port.read()
                if not port.connected:
                    break
        assert not port.connected
        assert "closed by the other side at its end" in caplog.text
        assert not [rec for rec in caplog.records if rec.levelno >= logging.WARNING]
    finally:
        port.close()


def test_ground_station_loss_on_the_ground_announces_no_hold_or_landing():
    f = fleet("companion.gcs_loss_land_s=30")
    f.run(2.0)
    c = f.comps[0]
    c.flight.state = FlightState.DISARMED  # landed and disarmed (as after a landing)
    c.gcs_lost(5.0)
    assert "ground station lost (5.0 s): on the ground" in f.texts(1)
    assert not any("landing in" in t for t in f.texts(1))
    c.gcs_restored()
    assert "ground station back" in f.texts(1) and not any("landing cancelled" in t for t in f.texts(1))


def test_a_runner_that_was_not_run_for_a_neighbours_timeout_tells_the_companion():
    now = [0.0]
    c = Companion(1, Setup.load("paper-cyclic"))
    r = Runner(c, QueuedLink(), QuietLink(), clock=lambda: now[0], failsafe_timeout_s=2.0, max_wait_s=0.0)
    r.run_once()
    now[0] += 0.5  # between passes, as a busy host allows: no stall
    r.run_once()
    assert not c._stalled
    now[0] += 6.5  # SIGSTOP / SIGCONT between two passes
    r.run_once()
    assert c._stalled


def test_after_a_stall_in_real_time_only_the_newest_queued_state_is_stepped():
    now = [0.0]
    c = Companion(1, Setup.load("paper-cyclic"))
    ap = QueuedLink()
    r = Runner(c, ap, QuietLink(), clock=lambda: now[0], failsafe_timeout_s=2.0, max_wait_s=0.0)
    ap.queue += _fc_state(0)
    r.run_once()
    r.run_once()
    assert c.counters.steps == 1
    now[0] += 6.5  # not run for 6.5 s: 650 states queued (5 here)
    for k in range(1, 6):
        ap.queue += _fc_state(1000 * k)
    for _ in range(12):
        r.run_once()
    assert c.counters.steps == 2 and r.skipped_states == 4 and c.clock_s == 5.0
    ap.queue += _fc_state(5010) + _fc_state(5020)  # caught up: one state per pass again, each stepped
    for _ in range(6):
        r.run_once()
    assert c.counters.steps == 4 and r.skipped_states == 4
