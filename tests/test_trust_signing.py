"""MAVLink 2 signing (mavio.signing): key files, keygen, passphrases, drop reasons, the
pymavlink lock-out weakness and its guard, signed links over loopback UDP, and the
companion's drop counters on the radio (NAMED_VALUE_INT)."""

from __future__ import annotations

import hashlib
import os
import select
import socket
import stat
import subprocess
import sys
import time

import pytest

from companion import messages
from companion.config import Setup
from companion.model import Port
from companion.runner import Runner
from companion.vehicle import Companion
from mavio import signing
from mavio.codec import FrameCodec
from mavio.link import MAV_COMP_ID_AUTOPILOT1, mavlink2 as mav, open_link
from mavio.signing import FUTURE, REPLAY, Signer, SigningKeyError, TICKS_PER_S
from sim_bridge.udp import pick_port_block
from sitl_fakes import QuietLink  # tests/ is on sys.path (pytest rootdir-relative import)

KEY = bytes(range(32))
OTHER = bytes(range(1, 33))


def heartbeat():
    return mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)


def target_msg(x=5.0, y=-4.0):
    return mav.MAVLink_set_position_target_local_ned_message(
        0, 1, 191, mav.MAV_FRAME_LOCAL_NED, 0b0000_1111_1111_1000 | mav.POSITION_TARGET_TYPEMASK_YAW_IGNORE,
        x, y, -1.0, 0, 0, 0, 0, 0, 0, 0, 0)


class Clock:
    def __init__(self, t=1.7e9):
        self.t = t

    def __call__(self):
        return self.t


# ------------------------------------------------------------------ keys

def test_keygen_writes_64_hex_characters_mode_0600_and_refuses_to_overwrite(tmp_path):
    p = tmp_path / "k.key"
    signing.keygen(p)
    assert stat.S_IMODE(p.stat().st_mode) == 0o600
    text = p.read_text()
    assert len(text.strip()) == 64 and text.endswith("\n")
    key = signing.load_key(p)
    assert len(key) == 32 and key.hex() == text.strip()
    with pytest.raises(FileExistsError, match="not overwriting"):
        signing.keygen(p)
    assert signing.load_key(p) == key  # untouched
    signing.keygen(p, force=True)
    assert signing.load_key(p) != key and stat.S_IMODE(p.stat().st_mode) == 0o600
    assert not list(tmp_path.glob("*.part"))


def test_key_files_hold_raw_bytes_or_hex_and_bad_ones_are_named(tmp_path):
    raw, hexed, bad = tmp_path / "raw", tmp_path / "hex", tmp_path / "bad"
    raw.write_bytes(KEY)
    hexed.write_text("  " + KEY.hex().upper() + "\n")
    bad.write_text("not a key\n")
    assert signing.load_key(raw) == KEY == signing.load_key(hexed)
    with pytest.raises(SigningKeyError, match=r"bad.*32 raw bytes or 64 hex"):
        signing.load_key(bad)
    with pytest.raises(SigningKeyError, match="missing"):
        signing.load_key(tmp_path / "missing")
    raw.chmod(0o644)
    assert "readable by others" in signing.key_file_warning(raw)


def test_passphrase_key_is_sha256_as_mavproxy_signing_setup():
    assert signing.key_from_passphrase("correct horse") == hashlib.sha256(b"correct horse").digest()
    with pytest.raises(SigningKeyError):
        signing.resolve_key("f", "p")
    with pytest.raises(SigningKeyError):
        signing.key_from_passphrase("")


def test_python_m_mavio_signing_keygen(tmp_path):
    p = tmp_path / "cli.key"
    r = subprocess.run([sys.executable, "-m", "mavio.signing", "keygen", str(p)], capture_output=True, text=True)
    assert r.returncode == 0 and str(p) in r.stdout
    assert stat.S_IMODE(p.stat().st_mode) == 0o600
    r2 = subprocess.run([sys.executable, "-m", "mavio.signing", "keygen", str(p)], capture_output=True, text=True)
    assert r2.returncode == 2 and "exists" in r2.stderr


# ------------------------------------------------------------------ verification

def signed_pair(clock=None, **kw):
    clock = clock or Clock()
    tx = FrameCodec(255, 190, Signer(KEY, link_id=3, clock=clock))
    rx = FrameCodec(1, 191, Signer(KEY, clock=clock, **kw))
    return tx, rx, clock


def test_genuine_frames_pass_and_every_other_kind_is_dropped_by_reason():
    tx, rx, clock = signed_pair()
    good = tx.encode(heartbeat())
    assert len(rx.decode(good)) == 1
    assert rx.decode(good) == []  # the same frame again: replay
    assert rx.decode(FrameCodec(255, 190).encode(heartbeat())) == []  # unsigned
    wrong = FrameCodec(255, 190, Signer(OTHER, link_id=3, clock=clock)).encode(heartbeat())
    assert rx.decode(wrong) == []  # another key
    tampered = bytearray(tx.encode(target_msg()))
    tampered[-1] ^= 1
    assert rx.decode(bytes(tampered)) == []
    c = rx.signer.counters
    assert (c.accepted, c.replay, c.unsigned, c.bad_signature) == (1, 1, 1, 2)
    assert rx.drops == {"signature": 4} and rx.bad_frames == 0


def test_radio_status_may_come_unsigned_because_a_radio_modem_cannot_sign():
    tx, rx, _ = signed_pair()
    status = FrameCodec(51, 68).encode(mav.MAVLink_radio_status_message(200, 190, 100, 0, 0, 0, 0))
    assert [m.get_type() for m in rx.decode(status)] == ["RADIO_STATUS"]
    assert rx.signer.counters.unsigned_allowed == 1
    # but not with a bad signature
    forged = bytearray(FrameCodec(51, 68, Signer(OTHER)).encode(mav.MAVLink_radio_status_message(1, 1, 1, 0, 0, 0, 0)))
    assert rx.decode(bytes(forged)) == []


def test_a_new_stream_older_than_a_minute_is_a_replay_and_the_future_is_bounded():
    clock = Clock()
    rx = FrameCodec(1, 191, Signer(KEY, clock=clock))
    old_clock = Clock(clock.t - 61)
    assert rx.decode(FrameCodec(255, 190, Signer(KEY, clock=old_clock)).encode(heartbeat())) == []
    assert rx.signer.last_reason == REPLAY
    ahead = Clock(clock.t + 3600)
    assert rx.decode(FrameCodec(255, 190, Signer(KEY, clock=ahead)).encode(heartbeat())) == []
    assert rx.signer.last_reason == FUTURE
    near = Clock(clock.t + 30)  # a peer's clock 30 s fast is accepted
    assert len(rx.decode(FrameCodec(255, 190, Signer(KEY, clock=near)).encode(heartbeat()))) == 1


def forged_future_frame(genuine: bytes, ahead_s: float) -> bytes:
    """The genuine frame's stream (link id, sysid, compid) with a far-future timestamp and
    a signature made without the key (random bytes): what anyone on the radio can send."""
    stamp = min(2**48 - 1, int.from_bytes(genuine[-12:-6], "little") + int(ahead_s * TICKS_PER_S))
    return genuine[:-12] + stamp.to_bytes(6, "little") + os.urandom(6)


def test_pymavlink_own_check_is_locked_out_by_one_forged_future_frame():
    """The weakness: pymavlink stores the stream timestamp before comparing the signature."""
    clock = Clock()
    tx = FrameCodec(255, 190, Signer(KEY, link_id=3, clock=clock))
    stock = mav.MAVLink(None)
    stock.robust_parsing = True
    stock.signing.secret_key = KEY  # pymavlink's own verification (check_signature)
    stock.signing.timestamp = signing.now_ticks(clock)
    first = tx.encode(heartbeat())
    assert [m.get_type() for m in stock.parse_buffer(first)] == ["HEARTBEAT"]
    stock.parse_buffer(forged_future_frame(first, 3600 * 24 * 365))
    clock.t += 1.0
    later = tx.encode(heartbeat())
    assert [m.get_type() for m in stock.parse_buffer(later)] == ["BAD_DATA"], "pymavlink was fixed?"


def test_our_verifier_is_not_locked_out_by_forged_future_frames():
    clock = Clock()
    tx = FrameCodec(255, 190, Signer(KEY, link_id=3, clock=clock))
    rx = FrameCodec(1, 191, Signer(KEY, clock=clock))
    first = tx.encode(heartbeat())
    assert len(rx.decode(first)) == 1
    for ahead in (10.0, 3600.0, 3600 * 24 * 365 * 1000):
        assert rx.decode(forged_future_frame(first, ahead)) == []
    assert rx.signer.counters.bad_signature == 3
    clock.t += 0.01
    assert [m.get_type() for m in rx.decode(tx.encode(heartbeat()))] == ["HEARTBEAT"]
    # a genuinely signed far-future frame (a peer with a wrong clock) does not lock out either
    ahead = FrameCodec(255, 190, Signer(KEY, link_id=3, clock=Clock(clock.t + 3600)))
    assert rx.decode(ahead.encode(heartbeat())) == [] and rx.signer.last_reason == FUTURE
    clock.t += 0.01
    assert len(rx.decode(tx.encode(heartbeat()))) == 1


def test_outgoing_stamps_follow_the_clock_and_never_go_back():
    clock = Clock()
    tx = FrameCodec(1, 191, Signer(KEY, clock=clock))
    stamps = []
    for dt in (0.0, 0.0, 5.0, -3.0, 0.0):
        clock.t += dt
        f = tx.encode(heartbeat())
        stamps.append(int.from_bytes(f[-12:-6], "little"))
    assert all(b > a for a, b in zip(stamps, stamps[1:]))
    # MAVLink 2 signing: 10 us units since 2015-01-01 00:00 UTC (1420070400 s); a stamp is the
    # clock's, or one more than the last when the clock stood still or went back
    s0 = (1_700_000_000 - 1_420_070_400) * 100_000
    assert stamps == [s0, s0 + 1, s0 + 500_000, s0 + 500_001, s0 + 500_002]  # 5 s later, then +1, +1


def test_stream_table_is_bounded():
    clock = Clock()
    rx = Signer(KEY, clock=clock, max_streams=8)
    for sysid in range(1, 50):
        f = FrameCodec(sysid, 191, Signer(KEY, clock=clock)).encode(heartbeat())
        assert rx.check(f, sysid, 191) is None
    assert len(rx.streams) == 8


def test_the_stream_table_forgets_the_stream_heard_longest_ago():
    """LRU: a stream heard again moves to the newest end, so the one heard longest ago is
    forgotten when a new one comes (and a replay of the kept one is still refused)."""
    clock = Clock()
    rx = Signer(KEY, clock=clock, max_streams=3)
    codecs = {s: FrameCodec(s, 191, Signer(KEY, clock=clock)) for s in (1, 2, 3, 4)}
    first = {}
    for s in (1, 2, 3):
        first[s] = codecs[s].encode(heartbeat())
        assert rx.check(first[s], s, 191) is None
    clock.t += 0.01
    assert rx.check(codecs[1].encode(heartbeat()), 1, 191) is None  # 1 heard again: now the newest
    assert rx.check(codecs[4].encode(heartbeat()), 4, 191) is None  # a new one: 2 is forgotten
    assert [k[1] for k in rx.streams] == [3, 1, 4]
    assert rx.check(first[1], 1, 191) == "replay"


# ------------------------------------------------------------------ links over UDP

@pytest.fixture
def port():
    return pick_port_block("127.0.0.1", 31000 + (os.getpid() % 200) * 20, [0])


def test_signed_udp_links_drop_unsigned_and_foreign_keys_and_count_per_reason(port):
    server = open_link(f"udpin:127.0.0.1:{port}", 1, MAV_COMP_ID_AUTOPILOT1, whole_datagrams=True,
                       signer=Signer(KEY, unsigned_ok=()))
    good = open_link(f"udpout:127.0.0.1:{port}", 1, 191, whole_datagrams=True, signer=Signer(KEY, link_id=1))
    plain = open_link(f"udpout:127.0.0.1:{port}", 1, 191, whole_datagrams=True)
    foreign = open_link(f"udpout:127.0.0.1:{port}", 1, 191, whole_datagrams=True, signer=Signer(OTHER, link_id=1))
    try:
        for link in (plain, foreign, good, plain):
            link.send(heartbeat())
        got = []
        end = time.monotonic() + 2.0
        while time.monotonic() < end and sum(server.counters.drops.values()) + len(got) < 4:
            m = server.recv(0.1)
            if m is not None:
                got.append(m)
        assert [m.get_type() for m in got] == ["HEARTBEAT"] and got[0].get_signed()
        assert server.signer.counters.unsigned == 2 and server.signer.counters.bad_signature == 1
        assert server.counters.drops == {"signature": 3} and server.counters.bad_frames == 0
        # only the signed sender became the peer: replies reach it and not the others
        server.send(mav.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3))
        assert good.recv(1.0) is not None
        assert plain.recv(0.2) is None and foreign.recv(0.2) is None
    finally:
        for link in (server, good, plain, foreign):
            link.close()


def radio_status_attack():
    """The reviewer's frame: an unsigned RADIO_STATUS (txbuf 0 %) with the radio modem's ids."""
    return FrameCodec(51, 68).encode(mav.MAVLink_radio_status_message(200, 200, 0, 50, 50, 0, 0))


def _drain(link, want: int, timeout_s: float = 2.0) -> list:
    """Messages of ``link`` until ``want`` frames were received or dropped by signing."""
    got: list = []
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and len(got) + link.signer.counters.dropped < want:
        m = link.recv(0.05)
        if m is not None:
            got.append(m)
    return got


def test_an_unsigned_radio_status_is_accepted_only_from_the_udpout_links_own_modem(port):
    """udpout (a companion's radio link to the hub): only a datagram from the address it
    sends to is its modem's; the same frame from any other socket is dropped as unsigned."""
    modem, attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    modem.bind(("127.0.0.1", port))
    link = open_link(f"udpout:127.0.0.1:{port}", 2, 191, whole_datagrams=True, signer=Signer(KEY, link_id=1))
    link.restrict_unsigned_to_modem()
    try:
        link.send(heartbeat())
        modem.settimeout(2.0)
        _, addr = modem.recvfrom(65535)
        for sender in (attacker, modem, attacker):
            sender.sendto(radio_status_attack(), addr)
        got = _drain(link, 3)
        c = link.signer.counters
        assert [m.get_type() for m in got] == ["RADIO_STATUS"]
        assert (c.unsigned_allowed, c.unsigned, c.unsigned_not_modem) == (1, 2, 2)
    finally:
        link.close()
        modem.close()
        attacker.close()


def test_an_unsigned_radio_status_is_accepted_only_from_a_udpin_links_signed_peer(port):
    """udpin: the modem is a peer learnt from a signed frame; before that, and from any
    other sender, an unsigned RADIO_STATUS is dropped."""
    link = open_link(f"udpin:127.0.0.1:{port}", 2, 191, whole_datagrams=True, signer=Signer(KEY, link_id=1))
    link.restrict_unsigned_to_modem()
    modem, attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    dst = ("127.0.0.1", port)
    try:
        modem.sendto(radio_status_attack(), dst)  # no peer yet: not known to be the modem
        assert _drain(link, 1) == []
        modem.sendto(FrameCodec(1, 191, Signer(KEY, link_id=4)).encode(heartbeat()), dst)
        assert [m.get_type() for m in _drain(link, 2)] == ["HEARTBEAT"]
        modem.sendto(radio_status_attack(), dst)
        attacker.sendto(radio_status_attack(), dst)
        got = _drain(link, 3)
        c = link.signer.counters
        assert [m.get_type() for m in got] == ["RADIO_STATUS"]
        assert (c.accepted, c.unsigned_allowed, c.unsigned, c.unsigned_not_modem) == (1, 1, 2, 2)
    finally:
        link.close()
        modem.close()
        attacker.close()


def test_restricting_unsigned_frames_to_the_modem_needs_signing_and_whole_datagrams(port):
    plain = open_link(f"udpout:127.0.0.1:{port}", 2, 191, whole_datagrams=True)
    stream = open_link(f"udpout:127.0.0.1:{port}", 2, 191, signer=Signer(KEY))
    try:
        with pytest.raises(ValueError, match="signing"):
            plain.restrict_unsigned_to_modem()
        with pytest.raises(ValueError, match="whole datagrams"):
            stream.restrict_unsigned_to_modem()
    finally:
        plain.close()
        stream.close()


def test_an_unsigned_radio_status_injected_by_anyone_changes_no_companions_broadcast_interval():
    """The reviewer's attack on a signed fleet, in-process: the emulated radio hub (real
    sockets) and three companions on signed udpout radio links, as `sim-bridge up` wires
    them. 240 unsigned RADIO_STATUS (txbuf 0 %, sysid 51 / compid 68) go to the hub's
    ground-station socket and 240 straight to each companion's radio socket (20 Hz for 12 s,
    sent in 3 s of hub time). None goes on the air, every companion drops the ones sent to
    it, and each keeps its 100 ms broadcast interval while its own modem's statuses (the
    hub's, txbuf 100 %) still reach it."""
    from sim_bridge.radio import RadioConfig
    from sim_bridge.serve import open_radio_hub

    host, nodes, cycles, per_cycle = "127.0.0.1", (1, 2, 3), 60, 4
    base = pick_port_block(host, 35000 + (os.getpid() % 100) * 8, range(0, 4))
    hub = open_radio_hub(nodes, host, base, f"udpout:{host}:{base}", RadioConfig(), 7, None, key=KEY)
    links = {i: open_link(f"udpout:{host}:{base + i}", i, 191, whole_datagrams=True, signer=Signer(KEY, link_id=1))
             for i in nodes}
    comps = {i: Companion(i, Setup.load("paper-cyclic")) for i in nodes}
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    statuses = dict.fromkeys(nodes, 0)
    try:
        for i, link in links.items():
            link.restrict_unsigned_to_modem()
            link.send(heartbeat())  # the hub learns each companion's address
        gcs_socket = (host, hub.endpoints[255].local[1])
        companion_sockets = {i: link.conn.port.getsockname() for i, link in links.items()}
        for k in range(cycles):
            for _ in range(per_cycle):
                attacker.sendto(radio_status_attack(), gcs_socket)
                for addr in companion_sockets.values():
                    attacker.sendto(radio_status_attack(), addr)
            time.sleep(0.02)  # loopback datagrams have landed
            t = 0.05 * k
            hub.read()
            hub.submit(t)
            hub.deliver(t)
            time.sleep(0.005)
            for i, link in links.items():
                while select.select([link.fileno()], [], [], 0.0)[0]:  # (a dropped datagram ends a drain)
                    for m in link.drain():
                        if m.get_type() == "RADIO_STATUS":
                            statuses[i] += 1
                            comps[i].receive(Port.RADIO, m)
        total = cycles * per_cycle
        assert hub.counters.frames_dropped.get("radio_status") == total  # none on the air
        for i in nodes:
            sched, c = comps[i].schedule, links[i].signer.counters
            assert sched.base_ms == 100
            assert sched.rate.interval_ms(sched.base_ms) == 100 and sched.rate.slowdown_ms == 0
            assert statuses[i] == 3 and sched.rate.updates == 3  # the hub's own at t = 0, 1, 2 s
            assert sched.rate.last_txbuf == 100
            assert c.unsigned_not_modem == total and c.unsigned == total
    finally:
        hub.close()
        attacker.close()
        for link in links.values():
            link.close()


# ------------------------------------------------------------------ companion report


def test_companion_reports_drop_counters_as_named_value_int_at_1_hz():
    c = Companion(2, Setup.load("paper-cyclic", ["companion.broadcast_slots=false"]))  # reports at t = 0, 1 s
    radio = QuietLink(Signer(KEY))
    radio.counters.drops.update({"bad_crc": 4, "unknown_id": 3, "signature": 9})
    radio.signer.counters.unsigned, radio.signer.counters.replay = 7, 2
    ap = QuietLink()
    runner = Runner(c, ap, radio)
    runner.sync_health()
    fc = FrameCodec(2, 1)
    sent = {}
    for k in range(150):  # 1.5 s of states at 100 Hz
        s = [0.0] * 12
        s[2] = 1.0
        for o in c.receive(Port.AUTOPILOT, fc.relay(messages.attitude(k * 10, s))) + \
                c.receive(Port.AUTOPILOT, fc.relay(messages.local_position(k * 10, s))):
            if o.port == Port.RADIO and o.msg.get_type() == "NAMED_VALUE_INT":
                name = o.msg.name if isinstance(o.msg.name, str) else o.msg.name.decode()
                sent.setdefault(name, []).append((k * 10, o.msg.value))
    assert [v for _, v in sent["SIG_DROP"]] == [9, 9]
    assert [t for t, _ in sent["SIG_DROP"]] == [0, 1000]
    assert sent["BAD_FRM"][0][1] == 7
    assert sent["SIG_UNSGN"] == [(0, 7)] and sent["SIG_REPLAY"] == [(0, 2)]  # only when changed
    assert sent["VAL_DROP"][0][1] == 0
    assert runner.link_report()["radio"] == {"bad_crc": 4, "replay": 2, "unknown_id": 3, "unsigned": 7}


@pytest.mark.parametrize("argv", [
    ["-m", "companion.cli", "--sysid", "1", "--autopilot", "udpout:127.0.0.1:9", "--radio", "udpout:127.0.0.1:9"],
    ["-m", "sim_bridge.cli", "up", "--scenario", "paper-cyclic"],
    ["-m", "sim_bridge.cli", "serve", "--scenario", "paper-cyclic"],
])
def test_a_bad_key_file_is_a_usage_error_naming_it(tmp_path, argv):
    bad = tmp_path / "bad.key"
    bad.write_text("short\n")
    r = subprocess.run([sys.executable, *argv, "--key", str(bad), *(["--out", str(tmp_path / "o")] if "up" in argv
                        or "serve" in argv else [])], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "bad.key" in r.stderr and "64 hex" in r.stderr, r.stderr
