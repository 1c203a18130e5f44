"""Hostile and malformed input on every kind of listening port: seeded fuzz of the links
(bridge-style udpin, companion-style udpout), the radio hub's sockets and a companion
process; nothing crashes, memory stays bounded, drops are counted, no garbage sender
becomes a peer; NaN, infinite and absurd values are refused by the companion."""

from __future__ import annotations

import math
import os
import select
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion import messages, params
from companion.config import Setup
from companion.model import Port
from companion.vehicle import Companion
from mavio import guard
from mavio.codec import FrameCodec
from mavio.fuzz import Fuzzer
from mavio.link import MAV_COMP_ID_AUTOPILOT1, mavlink2 as mav, open_link
from mavio.signing import Signer
from sim_bridge.radio import RadioConfig
from sim_bridge.serve import open_radio_hub
from sim_bridge.udp import pick_port_block

HOST = "127.0.0.1"
KEY = bytes(range(32))
ROOT = Path(__file__).resolve().parents[1]


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def attackers(n=4):
    socks = []
    for _ in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((HOST, 0))
        socks.append(s)
    return socks


def spray(socks, addr, fuzzer, count):
    for k in range(count):
        try:
            socks[k % len(socks)].sendto(fuzzer.next(), addr)
        except OSError:
            pass


@pytest.fixture
def base():
    return pick_port_block(HOST, 32000 + (os.getpid() % 200) * 20, range(0, 6))


# ------------------------------------------------------------------ parsers

@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600))
def test_any_bytes_decode_without_raising_and_unknown_ids_never_surface(data):
    codec = FrameCodec(1, 191)
    msgs = codec.decode(data)
    assert all(m.get_msgId() >= 0 for m in msgs)
    assert set(codec.drops) <= set(guard.REASONS)


def test_frame_problem_names_every_defect():
    f = FrameCodec(1, 191).encode(messages.heartbeat(True, 2, True, 4))
    assert guard.frame_problem(f) is None
    bad = bytearray(f)
    bad[-1] ^= 0xFF
    assert guard.frame_problem(bytes(bad)) == guard.BAD_CRC
    assert guard.frame_problem(f[:-3]) == guard.BAD_LENGTH
    flags = bytearray(f)
    flags[2] = 0x04
    assert guard.frame_problem(bytes(flags)) == guard.BAD_FLAGS
    unk = bytearray(f)
    unk[7:10] = (60000).to_bytes(3, "little")
    assert guard.frame_problem(bytes(unk)) == guard.UNKNOWN_ID
    assert guard.frame_problem(b"\x00" * 20) == guard.BAD_PREFIX


# ------------------------------------------------------------------ links

@pytest.mark.timing
@pytest.mark.parametrize("signed", [True, False])
def test_udpin_link_survives_fuzz_is_not_hijacked_and_stays_bounded(base, signed):
    signer = (lambda: Signer(KEY, unsigned_ok=())) if signed else (lambda: None)
    server = open_link(f"udpin:{HOST}:{base}", 1, MAV_COMP_ID_AUTOPILOT1, whole_datagrams=True, signer=signer())
    peer = open_link(f"udpout:{HOST}:{base}", 1, 191, whole_datagrams=True,
                     signer=Signer(KEY, link_id=1) if signed else None)
    socks = attackers()
    try:
        peer.send(messages.heartbeat(False, 2, True, 4))
        assert server.recv(1.0) is not None
        # unsigned, a well-formed frame from anyone is genuine: only malformed input then
        malformed = ("random", "truncated", "bad_crc", "unknown_id", "bad_flags", "bad_length")
        fz = Fuzzer(seed=11, sysids=(1, 255), kinds=Fuzzer(0).kinds if signed else malformed)
        genuine = 0
        for burst in range(100):  # bursts the socket buffer holds (a bigger flood drops in the kernel)
            spray(socks, (HOST, base), fz, 30)
            peer.send(messages.heartbeat(False, 2, True, 4))
            genuine += 1
            end = time.monotonic() + 0.5
            while time.monotonic() < end:
                if not server.drain():
                    if not select.select([server.fileno()], [], [], 0.02)[0]:
                        break
        conn = server.conn
        assert conn.clients == {(HOST, peer.conn.port.getsockname()[1])}, "a garbage sender became a peer"
        server.send(mav.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3))
        assert peer.recv(1.0) is not None
        for s in socks:
            s.setblocking(False)
            with pytest.raises(BlockingIOError):
                s.recv(65535)  # nothing was ever sent to an attacker
        drops = server.counters.drops
        assert sum(drops.values()) > 1000 and set(drops) <= set(guard.REASONS)
        assert drops.get(guard.UNKNOWN_ID, 0) > 0 and drops.get(guard.BAD_CRC, 0) > 0
        if signed:
            assert server.signer.counters.dropped > 0
            assert server.counters.by_type.get("HEARTBEAT", 0) >= 0.95 * genuine
        # pymavlink keeps one message per type and instance: no growth per distinct bad frame
        kept = sum(len(s.messages) for s in conn.sysid_state.values()) + len(conn.messages)
        assert kept < 80, sorted(conn.messages)
        assert len(server.counters.by_type) < 20
        assert server.counters.peers_refused > 0
    finally:
        for s in socks:
            s.close()
        server.close()
        peer.close()


# ------------------------------------------------------------------ radio hub

@pytest.mark.timing
def test_radio_hub_forwards_only_valid_frames_keeps_its_peers_and_bounds_floods(base, tmp_path):
    hub = open_radio_hub((1, 2, 3), HOST, base, f"udpout:{HOST}:{base}", RadioConfig(), 3,
                         tmp_path / "radio.tlog", key=KEY)
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind((HOST, base))
    nodes = {}
    codecs = {i: FrameCodec(i, 191, Signer(KEY, link_id=1)) for i in (1, 2, 3)}
    socks = attackers()
    try:
        for i in (1, 2, 3):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind((HOST, 0))
            s.setblocking(False)
            nodes[i] = s
            s.sendto(codecs[i].encode(messages.heartbeat(True, 2, True, 4)), (HOST, base + i))
        t = 0.0
        for _ in range(20):
            hub.read()
            hub.submit(t)
            hub.deliver(t)
            t += 0.01
            time.sleep(0.005)
        peers = {i: hub.endpoints[i].peer for i in (1, 2, 3)}
        assert peers == {i: nodes[i].getsockname() for i in (1, 2, 3)}
        fz = Fuzzer(seed=5, sysids=(1, 2, 3, 255))
        for i in (1, 2, 3):
            spray(socks, (HOST, base + i), fz, 400)
        # a flood of valid frames from one node between two submits
        flood = codecs[2].encode(messages.local_position(0, np.zeros(12)))
        for _ in range(2000):
            socks[0].sendto(flood, (HOST, base + 2))
        for _ in range(10):
            hub.read()
            assert all(n <= hub.max_pending_per_node for n in hub._pending_by_node.values())
            hub.submit(t)
            hub.deliver(t)
            t += 0.01
        assert {i: hub.endpoints[i].peer for i in (1, 2, 3)} == peers, "a garbage sender became a peer"
        nodes[1].sendto(codecs[1].encode(messages.local_position(10, np.ones(12))), (HOST, base + 1))
        time.sleep(0.05)
        for _ in range(50):
            hub.read()
            hub.submit(t)
            hub.deliver(t)
            t += 0.01
        got = []
        for _ in range(2000):
            try:
                got.append(nodes[3].recv(65535))
            except BlockingIOError:
                break
        frames = FrameCodec(3, 191).decode(b"".join(got))  # unsigned codec: just look
        assert any(m.get_type() == "LOCAL_POSITION_NED" and m.get_srcSystem() == 1 and m.x == 1.0 for m in frames)
        d = hub.counters.frames_dropped
        assert d.get("bad_crc", 0) > 0 and d.get("unknown_id", 0) > 0 and d.get("flood", 0) > 0
        assert hub.counters.peers_refused > 0
    finally:
        for s in list(nodes.values()) + socks + [gcs]:
            s.close()
        hub.close()


# ------------------------------------------------------------------ companion process

@pytest.mark.timing
def test_companion_process_survives_fuzz_on_both_links_keeps_answering_and_stays_bounded(base, tmp_path):
    key_file = tmp_path / "k"
    key_file.write_bytes(KEY)
    fc_port, radio_port = base + 1, base + 2
    log = open(tmp_path / "companion.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "companion.cli", "--sysid", "2",
                             "--autopilot", f"udpin:{HOST}:{fc_port}", "--radio", f"udpin:{HOST}:{radio_port}",
                             "--key", str(key_file), "--failsafe-timeout", "30"],
                            stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
    fc = open_link(f"udpout:{HOST}:{fc_port}", 2, MAV_COMP_ID_AUTOPILOT1, whole_datagrams=True,
                   signer=Signer(KEY, unsigned_ok=()))
    socks = attackers()
    weights = {k: (0.2 if k == "oversized" else 1.0) for k in Fuzzer(0).kinds}
    fz = Fuzzer(seed=21, sysids=(1, 2, 3, 255), weights=weights)
    try:
        s = np.zeros(12)
        s[2] = 1.0
        answers, sent, t_ms = 0, 0, 0
        rss = []
        end = time.monotonic() + 25.0
        while time.monotonic() < end and answers < 1200:
            fc.send(messages.attitude(t_ms, s))
            fc.send(messages.local_position(t_ms, s))
            sent += 1
            t_ms += 10
            wait_end = time.monotonic() + 0.5
            while time.monotonic() < wait_end:
                m = fc.recv(0.05)
                if m is not None and m.get_type() == "HIL_ACTUATOR_CONTROLS" and m.time_usec == (t_ms - 10) * 1000:
                    answers += 1
                    break
            if sent > 200:  # after warm-up: hostile traffic on both ports between states
                spray(socks, (HOST, fc_port), fz, 3)
                spray(socks, (HOST, radio_port), fz, 3)
            if sent % 200 == 0:
                rss.append(rss_kb(proc.pid))
        assert proc.poll() is None, (tmp_path / "companion.log").read_text()[-2000:]
        assert answers >= 1000 and answers >= 0.97 * sent, (answers, sent)
        assert rss[-1] - min(rss[1:]) < 30_000, f"RSS kB over the run: {rss}"
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
        for s in socks:
            s.close()
        fc.close()
        log.close()
    text = (tmp_path / "companion.log").read_text()
    assert proc.returncode == 0 and "Traceback" not in text, text[-3000:]
    assert "link health" in text or "links {" in text


# ------------------------------------------------------------------ values

class Bench:
    def __init__(self, sysid=1):
        self.c = Companion(sysid, Setup.load("paper-cyclic"))
        self.fc = FrameCodec(sysid, 1)
        self.gcs = FrameCodec(255, 190)
        self.peer = FrameCodec(2, 191)
        self.t = 0

    def state(self, x=0.0, z=1.0, **kw):
        s = np.zeros(12)
        s[0], s[2] = x, z
        for k, v in kw.items():
            s[{"vx": 6, "yaw": 5, "roll": 3}[k]] = v
        att = mav.MAVLink_attitude_message(self.t, *s[3:6], *s[9:12])  # as an FC sends it: no wrap
        out = self.c.receive(Port.AUTOPILOT, self.fc.relay(att))
        out += self.c.receive(Port.AUTOPILOT, self.fc.relay(messages.local_position(self.t, s)))
        self.t += 10
        return out

    def ground(self, msg):
        return self.c.receive(Port.RADIO, self.gcs.relay(msg))


def _actuators(out):
    return [o.msg for o in out if o.msg.get_type() == "HIL_ACTUATOR_CONTROLS"]


@pytest.mark.parametrize("bad", [dict(x=math.nan), dict(x=math.inf), dict(x=1e30), dict(vx=1e4),
                                 dict(yaw=100.0), dict(roll=math.nan)])
def test_bad_own_states_are_answered_with_the_held_command(bad):
    b = Bench()
    for _ in range(5):
        good = _actuators(b.state())[-1]
    held = _actuators(b.state(**bad))
    assert len(held) == 1 and list(held[0].controls[:4]) == list(good.controls[:4])
    finite = all(math.isfinite(v) for v in bad.values())
    counted = b.c.counters.out_of_range if finite else b.c.counters.nan_dropped
    assert counted == 1 and b.c.counters.nan_dropped + b.c.counters.out_of_range == 1
    assert b.c.counters.steps == 5


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, 1e30, -5.0])
def test_param_set_with_a_bad_value_answers_the_unchanged_value(value):
    b = Bench()
    k = params.find("FORM_RADIUS")
    before = params.value(b.c.setup, k)
    out = b.ground(mav.MAVLink_param_set_message(1, 191, b"FORM_RADIUS", value, mav.MAV_PARAM_TYPE_REAL32))
    pv = [o.msg for o in out if o.msg.get_type() == "PARAM_VALUE"]
    assert len(pv) == 1 and pv[0].param_value == before
    assert any(o.msg.get_type() == "STATUSTEXT" and "refused" in str(o.msg.text) for o in out)
    assert params.value(b.c.setup, k) == before


@pytest.mark.parametrize("field, value", [("x", math.nan), ("x", 1e30), ("y", -1e9), ("z", math.inf),
                                          ("z", 5.0), ("yaw", 1e6)])
def test_set_position_target_with_a_bad_value_changes_nothing(field, value):
    b = Bench()
    b.state()
    before = b.c.reference()
    vals = dict(x=2.0, y=1.0, z=-1.0, yaw=0.0)
    vals[field] = value
    out = b.ground(mav.MAVLink_set_position_target_local_ned_message(
        0, 1, 191, mav.MAV_FRAME_LOCAL_NED, 0b0000_1001_1111_1000, vals["x"], vals["y"], vals["z"],
        0, 0, 0, 0, 0, 0, vals["yaw"], 0))
    assert b.c.reference() == before
    # a non-finite value is a NaN drop, one past the wire's bounds out of range; z = 5 (NED: 5 m
    # below the ground) is a plausible number refused as an altitude: neither counter
    want = (1, 0) if not math.isfinite(value) else (0, 0) if field == "z" else (0, 1)
    assert (b.c.counters.nan_dropped, b.c.counters.out_of_range) == want
    texts = [str(o.msg.text) for o in out if o.msg.get_type() == "STATUSTEXT"]
    assert any(t.startswith(f"SET_POSITION_TARGET {field}=") and "refuse" in t for t in texts), texts


@pytest.mark.parametrize("x, vx", [(math.nan, 0.0), (1e30, 0.0), (0.0, 1e4)])
def test_absurd_neighbour_states_are_refused(x, vx):
    b = Bench(1)
    b.state()
    lp = b.peer.relay(mav.MAVLink_local_position_ned_message(0, x, 0.0, -1.0, vx, 0.0, 0.0))
    b.c.receive(Port.RADIO, lp)
    assert 2 not in b.c.neighbours
    assert b.c.counters.nan_dropped + b.c.counters.out_of_range == 1


def test_commands_with_non_finite_params_are_denied():
    b = Bench()
    b.state()
    out = b.ground(mav.MAVLink_command_long_message(1, 191, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, math.inf))
    acks = [o.msg for o in out if o.msg.get_type() == "COMMAND_ACK"]
    assert acks[0].result == mav.MAV_RESULT_DENIED


@pytest.mark.parametrize("bad", [math.nan, math.inf, 1e9])
def test_the_bridge_refuses_actuator_commands_it_cannot_fly(base, bad):
    from flightcore import scenario
    from sim_bridge.bridge import Bridge, BridgeOptions
    from sim_bridge.fleet import FleetSim

    mission = scenario.load("paper-cyclic").resolve()
    links = {i: open_link(f"udpin:{HOST}:{base + i}", i, MAV_COMP_ID_AUTOPILOT1, whole_datagrams=True)
             for i in (1, 2, 3)}
    try:
        b = Bridge(FleetSim(mission), links, None, BridgeOptions())
        v = b.fc[1]
        codec = FrameCodec(1, 191)
        b._handle(v, codec.relay(messages.actuator(0, [bad, 0.0, 0.0, 0.0], True, True)))
        assert v.bad_controls == 1 and v.answers == 0 and v.answered_tick == -1
        assert np.all(np.isfinite(v.controls))
        b._handle(v, codec.relay(messages.actuator(0, [1.0, 0.0, 0.0, 0.0], True, True)))
        assert v.answers == 1 and v.answered_tick == 0
    finally:
        for link in links.values():
            link.close()
