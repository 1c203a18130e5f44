"""Broadcast rate adaptation from RADIO_STATUS.txbuf (companion/ratecontrol.py) and the
broadcast slots for transparent-mode modems, on a Companion fed synthetic messages."""

from __future__ import annotations

import numpy as np
import pytest

from companion import messages, ratecontrol
from companion.config import Setup
from companion.model import Port
from companion.ratecontrol import MAX_SLOWDOWN_MS, REPORT_PERIOD_S, BroadcastRate
from companion.vehicle import Companion
from mavio.codec import FrameCodec
from mavio.link import MAV_COMP_ID_TELEMETRY_RADIO, RADIO_SYSID, mavlink2 as mav


@pytest.mark.parametrize("start, txbuf, after", [
    (0, 10, 60), (0, 19, 60), (0, 20, 20), (0, 49, 20), (0, 50, 0), (0, 90, 0), (0, 100, 0),
    (100, 96, 80), (300, 96, 260), (201, 100, 161), (200, 100, 180), (100, 91, 80), (10, 91, 0),
    (1990, 10, 2050), (2000, 10, 2000), (2000, 40, 2000), (500, 70, 500),
])
def test_slowdown_follows_ardupilot_rules(start, txbuf, after):
    r = BroadcastRate(slowdown_ms=start)
    assert r.update(txbuf) == after - start
    assert r.slowdown_ms == after


def test_slowdown_is_bounded_and_returns_to_zero():
    r = BroadcastRate()
    for _ in range(100):
        r.update(0)
    assert 2000 <= r.slowdown_ms < 2000 + 60
    assert r.interval_ms(100) == 100 + r.slowdown_ms
    for _ in range(200):
        r.update(100)
    assert r.slowdown_ms == 0 and r.rate_hz(100) == pytest.approx(10.0)


TICK_MS = 10  # the companion's step (its autopilot's state period)


def _state():
    s = np.zeros(12)
    s[2] = 1.0
    return s


class Vehicle:
    def __init__(self, sysid=2, overrides=()):
        self.c = Companion(sysid, Setup.load("paper-cyclic", list(overrides)))
        self.fc = FrameCodec(sysid, mav.MAV_COMP_ID_AUTOPILOT1)
        self.radio = FrameCodec(RADIO_SYSID, MAV_COMP_ID_TELEMETRY_RADIO)
        self.t_ms = 0

    def step(self):
        s = _state()
        out = self.c.receive(Port.AUTOPILOT, self.fc.relay(messages.attitude(self.t_ms, s)))
        out += self.c.receive(Port.AUTOPILOT, self.fc.relay(messages.local_position(self.t_ms, s)))
        self.t_ms += TICK_MS
        return out

    def radio_status(self, txbuf):
        msg = mav.MAVLink_radio_status_message(254, 254, txbuf, 0, 0, 0, 0)
        return self.c.receive(Port.RADIO, self.radio.relay(msg))

    def fly(self, seconds, txbuf=None):
        """Step for ``seconds`` with a RADIO_STATUS each second; (LOCAL_POSITION_NED count, texts)."""
        n, texts = 0, []
        for k in range(int(round(seconds * 100))):
            out = self.step()
            if txbuf is not None and k % 100 == 0:
                out += self.radio_status(txbuf)
            n += sum(1 for o in out if o.port == Port.RADIO and o.msg.get_type() == "LOCAL_POSITION_NED")
            texts += [o.msg.text for o in out if o.port == Port.RADIO and o.msg.get_type() == "STATUSTEXT"
                      and o.msg.text.startswith("radio")]
        return n, texts


def test_a_full_radio_buffer_slows_the_broadcasts_and_says_so():
    v = Vehicle()
    n_free, texts = v.fly(5.0, txbuf=100)
    assert n_free == 50 and not texts
    n_busy, texts = v.fly(20.0, txbuf=10)  # +60 ms per RADIO_STATUS
    assert v.c.schedule.rate.slowdown_ms == 20 * 60
    # each broadcast is due one interval (100 ms + the slowdown then) after the last, the
    # slowdown growing 60 ms a second from the first RADIO_STATUS (at 5 s): 40 in the 20 s
    due, slowdown, want = 5000 + 30, 0, 0  # vehicle 2's slot: 33 ms on the 10 ms step grid
    for t_ms in range(5000, 25000, TICK_MS):
        if t_ms >= due:
            want, due = want + 1, t_ms + 100 + slowdown
        if t_ms % 1000 == 0:
            slowdown += 60
    assert want == 40 and abs(n_busy - want) <= 1, (n_busy, want)  # +-1: where the slot falls on the grid
    assert texts[0].startswith("radio congested: txbuf 10%, broadcasts ")
    assert len(texts) == 1  # one report: the state did not change again


def test_the_radio_clearing_is_reported_and_the_rate_recovers():
    v = Vehicle()
    v.fly(5.0, txbuf=30)  # +20 ms each: 100 ms
    assert v.c.schedule.rate.slowdown_ms == 100
    n, texts = v.fly(REPORT_PERIOD_S + 5.0, txbuf=100)
    assert v.c.schedule.rate.slowdown_ms == 0
    assert "radio clear: txbuf 100%, broadcasts 10.0 Hz" in texts
    n_after, _ = v.fly(5.0, txbuf=100)
    assert n_after == 50


def test_a_slowed_rate_reported_with_a_free_buffer_does_not_say_congested():
    """txbuf is the free part of the modem's buffer (100 %: empty). A congestion held back by
    the report period and announced only once the buffer is free again says so, not
    "radio congested: txbuf 100%"."""
    v = Vehicle()
    assert v.fly(1.0, txbuf=10)[1] == ["radio congested: txbuf 10%, broadcasts 6.2 Hz"]  # 100 + 60 ms
    assert v.fly(REPORT_PERIOD_S, txbuf=100)[1] == ["radio clear: txbuf 100%, broadcasts 10.0 Hz"]  # at t = 10 s
    assert v.fly(5.0, txbuf=10)[1] == []  # slowed to 100 + 300 ms at t = 11..15 s: held back until t = 20 s
    _, texts = v.fly(5.0, txbuf=100)  # 300 -> 260, 220, 180, 160, 140 ms at t = 16..20 s
    assert v.c.schedule.rate.slowdown_ms == 140
    assert texts == ["radio buffer free (txbuf 100%): broadcasts 4.2 Hz"]  # 1000 / 240 ms


@pytest.mark.parametrize("txbuf, slowed, hz, severity, text", [
    (10, True, 6.25, mav.MAV_SEVERITY_WARNING, "radio congested: txbuf 10%, broadcasts 6.2 Hz"),
    (49, True, 8.3, mav.MAV_SEVERITY_WARNING, "radio congested: txbuf 49%, broadcasts 8.3 Hz"),
    (50, True, 8.3, mav.MAV_SEVERITY_NOTICE, "radio buffer 50% free: broadcasts held at 8.3 Hz"),
    (90, True, 8.3, mav.MAV_SEVERITY_NOTICE, "radio buffer 90% free: broadcasts held at 8.3 Hz"),
    (91, True, 7.1, mav.MAV_SEVERITY_INFO, "radio buffer free (txbuf 91%): broadcasts 7.1 Hz"),
    (100, True, 7.1, mav.MAV_SEVERITY_INFO, "radio buffer free (txbuf 100%): broadcasts 7.1 Hz"),
    (100, False, 10.0, mav.MAV_SEVERITY_INFO, "radio clear: txbuf 100%, broadcasts 10.0 Hz"),
])
def test_status_texts_say_what_txbuf_means(txbuf, slowed, hz, severity, text):
    assert ratecontrol.status_text(txbuf, slowed, hz) == (severity, text)


def test_every_status_text_fits_one_statustext():
    fastest_slowed = 1000.0 / (1 + 20)  # a 1 ms nominal interval slowed by the least step
    for txbuf in range(101):
        for slowed, hz in ((True, fastest_slowed), (True, 0.48), (False, 1000.0)):
            assert len(ratecontrol.status_text(txbuf, slowed, hz)[1]) <= 50


def test_reports_are_rate_limited_when_the_buffer_flaps():
    v = Vehicle()
    texts = []
    for k in range(30):  # congested / clear every other second
        out = v.fly(1.0, txbuf=30 if k % 2 == 0 else 100)[1]
        texts += [(k, t.split(":")[0]) for t in out]
    assert len(texts) <= 30 / REPORT_PERIOD_S + 1
    # a report at the first change, then at the first change of the other way at least
    # REPORT_PERIOD_S (10 s) after the last: congested at 0 s, clear at 11 s, congested at 22 s
    assert texts == [(0, "radio congested"), (11, "radio clear"), (22, "radio congested")]


def test_radio_status_from_another_sender_or_unknown_txbuf_is_ignored():
    v = Vehicle()
    v.step()
    fake = FrameCodec(3, 191).relay(mav.MAVLink_radio_status_message(254, 254, 0, 0, 0, 0, 0))
    assert v.c.receive(Port.RADIO, fake) == []
    v.radio_status(255)  # 255: unknown
    assert v.c.schedule.rate.slowdown_ms == 0 and v.c.schedule.rate.updates == 0


@pytest.mark.parametrize("sysid, first_bcast_ms, first_target_ms", [(1, 0, 300), (2, 33, 333), (3, 67, 367)])
def test_broadcast_slots_stagger_the_vehicles(sysid, first_bcast_ms, first_target_ms):
    v = Vehicle(sysid, ["companion.broadcast_slots=true"])
    first = {}
    for _ in range(120):
        t = v.t_ms
        for o in v.step():
            if o.port == Port.RADIO:
                first.setdefault(o.msg.get_type(), t)
    step = lambda ms: 10 * -(-ms // 10)  # noqa: E731 - the first 10 ms step at or after ms
    assert first["LOCAL_POSITION_NED"] == step(first_bcast_ms)
    assert first["HEARTBEAT"] == step(first_bcast_ms)
    assert first["POSITION_TARGET_LOCAL_NED"] == step(first_target_ms)


def test_slots_on_by_default_and_off_on_request():
    assert ratecontrol.slot_offset_ms("bcast", 2, 3, 100) == 33
    radio_lpn = lambda out: any(o.msg.get_type() == "LOCAL_POSITION_NED" for o in out if o.port == Port.RADIO)  # noqa: E731
    assert not radio_lpn(Vehicle(2).step())  # vehicle 2 of 3 waits a third of a period
    assert radio_lpn(Vehicle(2, ["companion.broadcast_slots=false"]).step())


@pytest.mark.parametrize("n, period_ms", [(3, 100), (7, 33), (20, 100), (10_000, 100), (101, 37)])
def test_slot_offsets_of_a_whole_fleet_at_once_equal_each_vehicles(n, period_ms):
    """The batch engine asks for every vehicle's offsets in one array call: the values the
    companion computes for itself (round half to even in both), for every message kind."""
    sysids = np.arange(1, n + 1)
    for name in (*ratecontrol.SLOTTED, "not-slotted"):
        fleet = ratecontrol.slot_offset_ms(name, sysids, n, period_ms)
        own = [ratecontrol.slot_offset_ms(name, s, n, period_ms) for s in range(1, n + 1)]
        assert fleet.dtype == np.int64 and fleet.tolist() == own, name
        assert all(type(v) is int for v in own[:3])


def test_max_slowdown_constant_is_ardupilots():
    assert MAX_SLOWDOWN_MS == 2000
