"""The fast paths of the SITL loops: waiting by polling, a settled garbage collector, one
datagram per batch, kernel receive times, the companion's write order and warm law."""

from __future__ import annotations

import gc
import select
import socket
import sys
import time

import pytest

from companion.model import Outgoing, Port
from companion.runner import Runner
from companion.vehicle import Companion
from flightcore._compile import JIT_ENABLED
from mavio.link import open_link
from mavio.link import mavlink2
from mavio.loop import settle_gc, spin_ready

pytestmark = pytest.mark.timing  # spin windows and kernel receive times: run alone


def _udp_pair():
    a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    a.bind(("127.0.0.1", 0))
    b.bind(("127.0.0.1", 0))
    return a, b


def test_spin_ready_returns_at_once_when_readable_and_gives_up_after_its_window():
    a, b = _udp_pair()
    try:
        t0 = time.monotonic()
        assert spin_ready([b.fileno()], 0.02) == []
        waited = time.monotonic() - t0
        assert 0.02 <= waited < 0.5
        a.sendto(b"x", b.getsockname())
        select.select([b], [], [], 1.0)  # it has landed
        t0 = time.monotonic()
        assert spin_ready([b.fileno()], 0.5) == [b.fileno()]
        assert time.monotonic() - t0 < 0.1
    finally:
        a.close()
        b.close()


def test_settle_gc_freezes_what_is_alive():
    kept = [[k] for k in range(1000)]  # noqa: F841 - alive across the call
    before = gc.get_freeze_count()
    try:
        settle_gc()
        assert gc.get_freeze_count() >= before + 1000
    finally:
        gc.unfreeze()


def _receiver_and_link():
    """A bound UDP socket and a udpout link (sysid 7) sending to it."""
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    return rx, open_link(f"udpout:127.0.0.1:{rx.getsockname()[1]}", 7, 1)


def _datagrams(rx) -> list[bytes]:
    grams = []
    while select.select([rx], [], [], 0.5)[0]:
        grams.append(rx.recv(65535))
    return grams


def test_a_udp_batch_is_one_datagram_that_pymavlink_reads_as_every_frame():
    rx, link = _receiver_and_link()
    try:
        with link.batch():
            link.send(link.mav.attitude_encode(10, 0.1, 0.2, 0.3, 0, 0, 0))
            with link.batch():  # nested: still the same datagram
                link.send(link.mav.local_position_ned_encode(10, 1, 2, -3, 0, 0, 0))
        link.send(link.mav.heartbeat_encode(2, 0, 0, 0, 0))  # outside: a datagram of its own
        grams = _datagrams(rx)
        assert len(grams) == 2
        msgs = mavlink2.MAVLink(None).parse_buffer(grams[0])
        assert [m.get_type() for m in msgs] == ["ATTITUDE", "LOCAL_POSITION_NED"]
        assert [m.get_seq() for m in msgs] == [0, 1]
        assert link.counters.sent == 3
    finally:
        link.close()
        rx.close()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SO_TIMESTAMPNS is Linux's")
def test_receive_timestamps_are_the_kernel_arrival_time_not_the_read_time():
    link = open_link("udpin:127.0.0.1:0", 1, 1, whole_datagrams=True)
    tx = open_link(f"udpout:127.0.0.1:{link.conn.port.getsockname()[1]}", 2, 191)
    try:
        assert link.enable_rx_timestamps()
        # the kernel turns receive stamping on a moment after the first socket asks for it
        # (until then it stamps at read time): one datagram first
        tx.send(tx.mav.heartbeat_encode(2, 0, 0, 0, 0))
        time.sleep(0.1)
        assert link.recv(1.0) is not None
        sent = time.time()
        tx.send(tx.mav.heartbeat_encode(2, 0, 0, 0, 0))
        time.sleep(0.3)  # the reader is busy elsewhere
        read = time.time()
        msg = link.recv(1.0)
        assert msg is not None and msg.get_type() == "HEARTBEAT"
        assert sent - 0.01 <= msg._timestamp <= read - 0.2
    finally:
        link.close()
        tx.close()
    plain = open_link("udpout:127.0.0.1:9", 1, 1)
    try:
        assert not plain.enable_rx_timestamps()  # only udpin links parsed by datagram
    finally:
        plain.close()


class _Recorder:
    """A link stand-in that records which batch each message went out in."""

    def __init__(self, name, log):
        self.name, self.log, self.open = name, log, 0

    def send(self, msg):
        self.log.append((self.name, msg.get_type(), self.open))

    def batch(self):
        rec = self

        class _Ctx:
            def __enter__(self):
                rec.open += 1
                rec.log.append((rec.name, "begin", rec.open))

            def __exit__(self, *exc):
                rec.log.append((rec.name, "end", rec.open))
                rec.open -= 1

        return _Ctx()

    def pending(self):
        return False

    def fileno(self):
        raise OSError("no descriptor")


def test_runner_writes_once_per_link_with_the_autopilot_last():
    log = []
    c = Companion.from_scenario(1, "paper-cyclic")
    runner = Runner(c, _Recorder("ap", log), _Recorder("radio", log))
    mav = mavlink2.MAVLink(None)
    runner.send([Outgoing(Port.AUTOPILOT, mav.heartbeat_encode(2, 0, 0, 0, 0)),
                 Outgoing(Port.RADIO, mav.attitude_encode(0, 0, 0, 0, 0, 0, 0)),
                 Outgoing(Port.GCS, mav.attitude_encode(0, 0, 0, 0, 0, 0, 0)),  # no GCS link: skipped
                 Outgoing(Port.RADIO, mav.local_position_ned_encode(0, 0, 0, 0, 0, 0, 0))])
    assert log == [("radio", "begin", 1), ("radio", "ATTITUDE", 1), ("radio", "LOCAL_POSITION_NED", 1),
                   ("radio", "end", 1), ("ap", "begin", 1), ("ap", "HEARTBEAT", 1), ("ap", "end", 1)]


WARM_FLIGHT = r"""
from companion.model import Port
from companion.vehicle import Companion
from companion import messages
from flightcore import law, step
from mavio.codec import FrameCodec
names = ("law.vehicle_law", "law.accumulate_pair_error", "law.reference_at", "law.wrap_pi",
         "step.update_mode", "step.control_step", "step.entry_live", "step.entry_fresh", "step.entry_heard",
         "step.dead_reckon", "step.fresh_transitions")
mods = {"law": law, "step": step}
def fn(n):
    m, f = n.split(".")
    return getattr(mods[m], f)
c = Companion.from_scenario(1, "paper-cyclic")
assert all(not fn(n).signatures for n in names), "loaded before warm_up"
c.warm_up()
before = {n: list(fn(n).signatures) for n in names}
fc, peer = FrameCodec(1, 1), FrameCodec(2, 191)
s = [0.0] * 12
s[2] = 1.0
for k in range(60):
    for m in (messages.attitude(k * 10, s), messages.local_position(k * 10, s)):
        c.receive(Port.RADIO, peer.relay(m))
        c.receive(Port.AUTOPILOT, fc.relay(m))
assert c.counters.steps == 60
after = {n: list(fn(n).signatures) for n in names}
assert after == before, (before, after)
print("ok", sum(map(len, before.values())))
"""


@pytest.mark.skipif(not JIT_ENABLED, reason="nothing to load without numba")
def test_warm_up_loads_every_law_signature_a_flight_uses():
    import subprocess

    p = subprocess.run([sys.executable, "-c", WARM_FLIGHT], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.split() == ["ok", "9"]


def test_the_companion_spins_only_while_states_come_back_within_its_window():
    c = Companion.from_scenario(1, "paper-cyclic")
    log = []
    runner = Runner(c, _Recorder("ap", log), _Recorder("radio", log), spin_s=0.001)
    assert not runner._spinning()  # no state yet
    runner._state_gap_s = 0.0004  # lockstep: the next state came 0.4 ms after the answer
    assert runner._spinning()
    runner._state_gap_s = 0.009  # real time at 100 Hz
    assert not runner._spinning()
    assert not Runner(c, _Recorder("ap", log), None, spin_s=0.0)._spinning()
    for bad in (-0.001, 0.5, float("nan")):
        with pytest.raises(ValueError, match="spin_s"):
            Runner(c, _Recorder("ap", log), None, spin_s=bad)


def test_bridge_and_companion_refuse_a_bad_spin_window():
    import subprocess

    from sim_bridge.bridge import BridgeOptions

    with pytest.raises(ValueError, match="spin_s"):
        BridgeOptions(spin_s=float("nan"))
    p = subprocess.run([sys.executable, "-m", "companion.cli", "--sysid", "1", "--autopilot", "udpout:127.0.0.1:9",
                        "--radio", "udpout:127.0.0.1:9", "--spin-wait", "-1"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "'-1' must be in [0, 0.1] seconds" in p.stderr


def test_a_long_udp_batch_is_split_into_datagrams_of_whole_frames():
    rx, link = _receiver_and_link()
    try:
        with link.batch():
            for k in range(60):  # 60 x 40-byte frames: 2,400 bytes
                link.send(link.mav.local_position_ned_encode(k, 1, 2, -3, 0, 0, 0))
        grams = _datagrams(rx)
        assert len(grams) == 2 and all(len(g) <= link.MAX_BATCH_DATAGRAM for g in grams)
        msgs = [m for g in grams for m in mavlink2.MAVLink(None).parse_buffer(g)]
        assert [m.time_boot_ms for m in msgs] == list(range(60))
        assert link.mav.file is link.conn
    finally:
        link.close()
        rx.close()


def test_the_nothing_heard_hint_is_not_logged_when_frames_came_and_were_dropped(caplog):
    """'nothing received on the autopilot link' is for a link on which not a frame arrived,
    good or bad (docs/companion.md): frames dropped for their signature (another key) count
    in the link's drops, not in bad_frames, and are something received."""
    from types import SimpleNamespace

    from mavio.link import LinkCounters

    c = Companion.from_scenario(1, "paper-cyclic")
    link = SimpleNamespace(url="udpout:10.0.0.1:14601", counters=LinkCounters())
    runner = Runner(c, link, None)
    with caplog.at_level("WARNING", logger="companion"):
        link.counters.drops["signature"] = 4
        runner._nothing_heard_hint(10.0)
        assert not any("nothing received" in r.getMessage() for r in caplog.records)
        link.counters.drops.clear()
        runner._nothing_heard_hint(10.0)
        assert any("nothing received on the autopilot link udpout:10.0.0.1:14601" in r.getMessage()
                   for r in caplog.records)


def test_the_link_health_line_is_logged_only_when_the_drops_changed(caplog):
    """``link health {...}`` every 10 s when the counters changed (docs/companion.md): a
    companion whose links dropped nothing logs none (it logged an empty report at 10 s)."""
    from types import SimpleNamespace

    from mavio.link import LinkCounters

    c = Companion.from_scenario(1, "paper-cyclic")
    link = SimpleNamespace(url="udpout:127.0.0.1:9", counters=LinkCounters())
    runner = Runner(c, link, None)

    def lines():
        return [r.getMessage() for r in caplog.records if "link health" in r.getMessage()]

    with caplog.at_level("INFO", logger="companion"):
        runner._report_links()
        assert lines() == []
        link.counters.drops["bad_crc"] = 3
        runner._report_links()
        runner._report_links()  # unchanged: no second line
        assert lines() == ["vehicle 1: link health {'autopilot': {'bad_crc': 3}}"]
