"""The radio hub over loopback UDP: frames in one node's socket come out of the others',
RADIO_STATUS reaches every node, the tlog reads back with pymavlink; the stand-alone
``sim-bridge radio`` does the same on the wall clock."""

from __future__ import annotations

import os
import select
import signal
import socket
import subprocess
import sys
import time

import pytest

from mavio.link import mavlink2
from sim_bridge.radio import RadioConfig
from sim_bridge.serve import open_radio_hub
from sim_bridge.udp import frame_header, pick_port_block, split_frames

from procs import reap  # tests/ is on sys.path (pytest rootdir-relative import)

pytestmark = pytest.mark.sitl
NODES = (1, 2, 3)
HOST = "127.0.0.1"


def encoder(sysid, compid=191):
    return mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)


def heartbeat_frame(sysid, compid=191) -> bytes:
    mav = encoder(sysid, compid)
    return bytes(mav.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_GENERIC,
                                      0, 0, mavlink2.MAV_STATE_ACTIVE).pack(mav))


def position_frame(sysid, ms=0) -> bytes:
    mav = encoder(sysid)
    return bytes(mav.local_position_ned_encode(ms, 1.0 * sysid, 2.0, -1.0, 0.0, 0.0, 0.0).pack(mav))


def recv_messages(sock, timeout_s=0.5) -> list:
    """Decoded messages arriving on ``sock`` within ``timeout_s``."""
    parser = mavlink2.MAVLink(None)
    out = []
    end = time.monotonic() + timeout_s
    while True:
        left = end - time.monotonic()
        if left <= 0 or not select.select([sock], [], [], left)[0]:
            return out
        data, _ = sock.recvfrom(65535)
        out.extend(parser.parse_buffer(data) or [])


@pytest.fixture
def ports():
    base = pick_port_block(HOST, 23000 + (os.getpid() % 200) * 40, range(0, 4))
    return base, base  # nodes on base + i, the ground station listens on base + 0


@pytest.fixture
def clients(ports):
    """One UDP socket per companion (ephemeral port) and the ground station bound on base."""
    base, gcs_port = ports
    socks = {}
    for n in NODES:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((HOST, 0))
        socks[n] = s
    g = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    g.bind((HOST, gcs_port))
    socks[255] = g
    yield socks
    for s in socks.values():
        s.close()


def make_hub(ports, tmp_path, **radio):
    base, gcs_port = ports
    return open_radio_hub(NODES, HOST, base, f"udpout:{HOST}:{gcs_port}", RadioConfig(**radio), 7,
                          tmp_path / "radio.tlog")


def cycle(hub, t):
    time.sleep(0.05)  # loopback datagrams have landed
    hub.read()
    hub.submit(t)
    return hub.deliver(t + 0.05)


def test_frames_from_one_node_reach_every_other_node_and_the_ground_station(ports, clients, tmp_path):
    base, _ = ports
    hub = make_hub(ports, tmp_path)
    try:
        for n in NODES:  # first contact: the hub learns each companion's address
            clients[n].sendto(heartbeat_frame(n), (HOST, base + n))
        cycle(hub, 0.0)
        got = {n: recv_messages(s) for n, s in clients.items()}
        for n, msgs in got.items():
            hb = sorted(m.get_srcSystem() for m in msgs if m.get_type() == "HEARTBEAT")
            assert hb == [m for m in NODES if m != n], f"node {n} heard {hb}"
            rs = [m for m in msgs if m.get_type() == "RADIO_STATUS"]
            assert len(rs) == 1 and rs[0].get_srcSystem() == 51 and rs[0].get_srcComponent() == 68
        # a datagram carrying two frames plus garbage: two deliveries per receiver
        clients[1].sendto(b"\x00\x01" + position_frame(1, 10) + position_frame(1, 20), (HOST, base + 1))
        clients[255].sendto(heartbeat_frame(255, 190), (HOST, hub.endpoints[255].local[1]))
        cycle(hub, 0.2)
        for n in (2, 3):
            msgs = recv_messages(clients[n])
            assert [m.time_boot_ms for m in msgs if m.get_type() == "LOCAL_POSITION_NED"] == [10, 20]
            assert [m.get_srcSystem() for m in msgs if m.get_type() == "HEARTBEAT"] == [255]
        assert hub.counters.garbage_bytes == 2
        # RADIO_STATUS again one second later, not before
        cycle(hub, 0.5)
        assert not [m for m in recv_messages(clients[1]) if m.get_type() == "RADIO_STATUS"]
        cycle(hub, 1.0)
        rs = [m for m in recv_messages(clients[1]) if m.get_type() == "RADIO_STATUS"]
        assert len(rs) == 1 and rs[0].rssi == 254 and rs[0].rxerrors == 0  # every frame heard
        anchor = hub.time_anchor_s
    finally:
        hub.close()
    log = __import__("pymavlink.mavutil", fromlist=["mavutil"]).mavlink_connection(str(tmp_path / "radio.tlog"))
    seen = []
    while (m := log.recv_match()) is not None:
        seen.append((m.get_type(), m.get_srcSystem(), m._timestamp))
    assert {s for k, s, _ in seen if k == "HEARTBEAT"} == {1, 2, 3, 255}
    assert sum(k == "LOCAL_POSITION_NED" for k, _, _ in seen) == 2
    assert sum(k == "RADIO_STATUS" for k, _, _ in seen) == 2 * 4  # 4 nodes at t = 0.05 and t = 1.05
    assert all(anchor - 1e-3 <= ts <= anchor + 2.0 for _, _, ts in seen)


def test_a_radio_status_from_a_node_or_the_ground_station_never_goes_on_the_air(ports, clients, tmp_path):
    """RADIO_STATUS describes the modem its receiver is wired to: the hub sends each node its
    own and drops every one it receives (unsigned or signed, the modem's ids or others),
    named in frames_dropped; a node's other frames in the same datagram go on."""
    base, _ = ports
    hub = make_hub(ports, tmp_path)
    radio = encoder(51, 68)
    forged = bytes(radio.radio_status_encode(200, 200, 0, 50, 50, 0, 0).pack(radio))
    mine = encoder(2, 191)
    relabelled = bytes(mine.radio_status_encode(200, 200, 0, 50, 50, 0, 0).pack(mine))
    try:
        for n in NODES:
            clients[n].sendto(heartbeat_frame(n), (HOST, base + n))
        cycle(hub, 0.0)
        for s in clients.values():
            recv_messages(s, 0.1)
        clients[255].sendto(forged, (HOST, hub.endpoints[255].local[1]))
        clients[1].sendto(forged + position_frame(1, 10), (HOST, base + 1))
        clients[2].sendto(relabelled, (HOST, base + 2))
        cycle(hub, 1.0)
        for n, s in clients.items():
            msgs = recv_messages(s)
            assert [m.txbuf for m in msgs if m.get_type() == "RADIO_STATUS"] == [100], n  # the hub's own
            if n != 1:
                assert [m.time_boot_ms for m in msgs if m.get_type() == "LOCAL_POSITION_NED"] == [10]
        assert hub.counters.frames_dropped == {"radio_status": 3}
    finally:
        hub.close()
    log = __import__("pymavlink.mavutil", fromlist=["mavutil"]).mavlink_connection(str(tmp_path / "radio.tlog"))
    txbufs = []
    while (m := log.recv_match()) is not None:
        if m.get_type() == "RADIO_STATUS":
            txbufs.append(m.txbuf)
    assert txbufs == [100] * 8  # 4 nodes' own at t = 0.05 and 1.05 s, nothing forged


def test_a_lossy_medium_drops_frames(ports, clients, tmp_path):
    base, _ = ports
    hub = make_hub(ports, tmp_path, loss=1.0)
    try:
        for n in NODES:
            clients[n].sendto(heartbeat_frame(n), (HOST, base + n))
        cycle(hub, 0.0)
        msgs = recv_messages(clients[2])
        assert [m.get_type() for m in msgs] == ["RADIO_STATUS"]
        assert hub.medium.status(2).lost_independent == 2
    finally:
        hub.close()


def test_split_frames_cuts_v1_v2_and_signed_frames():
    v2 = heartbeat_frame(4)
    mav1 = encoder(5)
    v1 = bytes(mav1.heartbeat_encode(2, 0, 0, 0, 4).pack(mav1, force_mavlink1=True))
    signed = bytearray(position_frame(6))
    signed[2] |= 0x01  # flag as signed and append a 13-byte signature
    signed = bytes(signed) + bytes(13)
    frames, skipped = split_frames(b"\x55" + v2 + v1 + signed + v2[:7])
    assert frames == [v2, v1, signed] and skipped == 1 + 7
    assert [frame_header(f) for f in frames] == [(4, 191, 0), (5, 191, 0), (6, 191, 32)]


@pytest.fixture
def procs():
    started = []
    yield started
    reap(started, 5.0)


def test_standalone_radio_relays_on_the_wall_clock(ports, clients, tmp_path, procs):
    base, gcs_port = ports
    p = subprocess.Popen([sys.executable, "-m", "sim_bridge.cli", "radio", "--nodes", "1,2,3",
                          "--radio-base-port", str(base), "--gcs-url", f"udpout:{HOST}:{gcs_port}",
                          "--set", "radio.loss=0", "--out", str(tmp_path)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    procs.append(p)
    heard = []
    end = time.monotonic() + 20.0
    while time.monotonic() < end and not heard:
        for n in NODES:
            clients[n].sendto(heartbeat_frame(n), (HOST, base + n))
        heard = [m for m in recv_messages(clients[2], 0.2) if m.get_type() == "HEARTBEAT"]
    assert heard, "no frame crossed the stand-alone radio within 20 s"
    msgs = recv_messages(clients[255], 1.5)
    assert {m.get_srcSystem() for m in msgs if m.get_type() == "HEARTBEAT"} <= {1, 2, 3}
    assert [m for m in msgs if m.get_type() == "RADIO_STATUS"], "no RADIO_STATUS within 1.5 s"
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=10)
    assert p.returncode == 128 + signal.SIGTERM, err
    assert "frames on the air" in out
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(tmp_path / "radio.tlog"))
    kinds = set()
    while (m := log.recv_match()) is not None:
        kinds.add((m.get_type(), m.get_srcSystem()))
    assert ("HEARTBEAT", 1) in kinds and ("RADIO_STATUS", 51) in kinds


def recv_datagrams(sock, timeout_s=0.3) -> list[bytes]:
    out = []
    end = time.monotonic() + timeout_s
    while (left := end - time.monotonic()) > 0 and select.select([sock], [], [], left)[0]:
        out.append(sock.recvfrom(65535)[0])
    return out


def hub_in_contact(ports, clients, tmp_path):
    """A hub that has heard every node once (it knows their addresses), the nodes' sockets
    drained of that cycle's RADIO_STATUS."""
    base, _ = ports
    hub = make_hub(ports, tmp_path)
    for n in NODES:
        clients[n].sendto(heartbeat_frame(n), (HOST, base + n))
    cycle(hub, 0.0)
    for sock in clients.values():  # first contact and RADIO_STATUS
        recv_datagrams(sock)
    return hub


def test_frames_due_together_reach_a_node_in_one_datagram_in_order(ports, clients, tmp_path):
    base, _ = ports
    hub = hub_in_contact(ports, clients, tmp_path)
    try:
        for ms in (10, 20, 30):  # three datagrams from node 1 within one cycle
            clients[1].sendto(position_frame(1, ms), (HOST, base + 1))
        assert cycle(hub, 0.2) == 3 * 3  # to nodes 2, 3 and the ground station
        for n in (2, 3, 255):
            grams = recv_datagrams(clients[n])
            assert len(grams) == 1, f"node {n} got {len(grams)} datagrams"
            msgs = mavlink2.MAVLink(None).parse_buffer(grams[0])
            assert [m.time_boot_ms for m in msgs] == [10, 20, 30]
    finally:
        hub.close()


def test_held_deliveries_wait_for_their_release_and_are_counted_then(ports, clients, tmp_path):
    """hold_nodes (the bridge's vehicles): what the radio delivers to such a node waits for
    release(node), which writes it as deliver would have (one datagram, in order) and counts
    it; the other nodes' go out at once; release_all writes the rest."""
    base, _ = ports
    hub = hub_in_contact(ports, clients, tmp_path)
    try:
        hub.hold_nodes = frozenset({2, 3})
        before = hub.counters.deliveries
        for ms in (10, 20):
            clients[1].sendto(position_frame(1, ms), (HOST, base + 1))
        assert cycle(hub, 0.2) == 2  # the ground station's, now
        assert hub.counters.deliveries == before + 2
        assert len(recv_datagrams(clients[255])) == 1
        assert recv_datagrams(clients[2], 0.1) == [] and recv_datagrams(clients[3], 0.1) == []
        assert hub.release(2) == 2 and hub.release(2) == 0  # released once
        grams = recv_datagrams(clients[2])
        assert len(grams) == 1 and [m.time_boot_ms for m in mavlink2.MAVLink(None).parse_buffer(grams[0])] == [10, 20]
        assert recv_datagrams(clients[3], 0.1) == []
        assert hub.release_all() == 2 and len(recv_datagrams(clients[3])) == 1
        assert hub.counters.deliveries == before + 6
    finally:
        hub.close()


class _Endpoint:
    def __init__(self, ok=True):
        self.grams, self.ok = [], ok

    def send(self, data):
        self.grams.append(data)
        return self.ok


def test_send_frames_packs_up_to_the_datagram_limit_and_counts_what_was_sent():
    from sim_bridge.hub import send_frames

    ep = _Endpoint()
    frames = [bytes([k]) * 40 for k in range(5)]
    assert send_frames(ep, frames, limit=100) == 5
    assert [len(g) for g in ep.grams] == [80, 80, 40]
    assert b"".join(ep.grams) == b"".join(frames)
    big = _Endpoint()
    assert send_frames(big, [b"x" * 300, b"y" * 10], limit=100) == 2  # an oversized frame goes alone
    assert [len(g) for g in big.grams] == [300, 10]
    assert send_frames(_Endpoint(ok=False), frames, limit=100) == 0


def boot_heartbeat_frame(sysid) -> bytes:
    mav = encoder(sysid)
    return bytes(mav.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_GENERIC,
                                      0, 0, mavlink2.MAV_STATE_BOOT).pack(mav))


def test_lockstep_keeps_boot_heartbeats_off_the_air_but_learns_the_peer(ports, clients, tmp_path):
    base, _ = ports
    hub = make_hub(ports, tmp_path)
    hub.lockstep = True  # what the lockstep bridge sets
    try:
        for n in NODES:  # a companion before its first state: wall-clock presence only
            clients[n].sendto(boot_heartbeat_frame(n), (HOST, base + n))
        cycle(hub, 0.0)
        assert hub.counters.boot_heartbeats == 3 and hub.counters.frames_on_air == 0
        assert all(hub.endpoints[n].peer is not None for n in NODES)  # deliveries can start
        for n in NODES:
            assert [m.get_type() for m in recv_messages(clients[n])] == ["RADIO_STATUS"]
        clients[1].sendto(heartbeat_frame(1), (HOST, base + 1))  # ACTIVE: on the air as before
        cycle(hub, 0.2)
        assert [m.get_srcSystem() for m in recv_messages(clients[2]) if m.get_type() == "HEARTBEAT"] == [1]
    finally:
        hub.close()
    hub = make_hub(ports, tmp_path)  # real time: a boot HEARTBEAT is a frame like any other
    try:
        clients[1].sendto(boot_heartbeat_frame(1), (HOST, base + 1))
        cycle(hub, 0.0)
        assert hub.counters.boot_heartbeats == 0 and hub.counters.frames_on_air == 1
    finally:
        hub.close()


def test_gcs_lockstep_timesync_request_after_deliveries_and_the_answer_stays_off_the_air(ports, clients, tmp_path):
    base, gcs_port = ports
    hub = make_hub(ports, tmp_path)
    hub.lockstep = hub.gcs_lockstep = True
    gcs = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    hub_gcs = (HOST, hub.endpoints[255].local[1])
    try:
        for n in NODES:
            clients[n].sendto(heartbeat_frame(n), (HOST, base + n))
        cycle(hub, 0.0)  # deliveries at 0.05 s: then the request, ts1 = 0.05 s in ns
        msgs = recv_messages(clients[255])
        assert [m.get_type() for m in msgs][-1] == "TIMESYNC"
        req = msgs[-1]
        assert (req.get_srcSystem(), req.tc1, req.ts1) == (51, 0, 50_000_000)
        assert hub.gcs_awaiting == 50_000_000 and hub.counters.gcs_syncs == 1
        assert not any(m.get_type() == "TIMESYNC" for n in NODES for m in recv_messages(clients[n], 0.1))
        # the GCS answers what the tick brought: a command, then the answer (ts1 echoed)
        cmd = bytes(gcs.command_long_encode(1, 191, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(gcs))
        wrong = bytes(gcs.timesync_encode(123, 49_000_000).pack(gcs))  # another tick: no match
        answer = bytes(gcs.timesync_encode(123, 50_000_000).pack(gcs))
        clients[255].sendto(cmd + wrong + answer, hub_gcs)
        time.sleep(0.05)
        hub.read()
        assert hub.gcs_awaiting is None and hub.counters.gcs_answers == 1
        hub.submit(0.1)
        hub.deliver(0.15)
        got = recv_messages(clients[1])
        assert [m.get_type() for m in got if m.get_srcSystem() == 255] == ["COMMAND_LONG"]  # no TIMESYNC
        assert hub.counters.frames_on_air == 3 + 1
        # a tick that delivered nothing to the ground station sends it no request
        assert hub.counters.gcs_syncs == 1 and hub.gcs_awaiting is None
        assert not recv_messages(clients[255], 0.1)
        clients[2].sendto(position_frame(2, 400), (HOST, base + 2))
        cycle(hub, 0.4)
        assert [m.get_type() for m in recv_messages(clients[255])] == ["LOCAL_POSITION_NED", "TIMESYNC"]
        assert hub.counters.gcs_syncs == 2 and hub.gcs_awaiting == 450_000_000
    finally:
        hub.close()


def test_two_senders_claiming_one_sysid_are_named_a_restart_is_not(ports, clients, tmp_path):
    """Companion 2 on node 2 and a second node sending as sysid 2 (into node 3's socket):
    their datagrams alternate, so the hub names both senders (log, summary counters, a
    STATUSTEXT error from the radio to every node); companion 2 restarting on a new address
    (one switch) is not a duplicate."""
    from sim_bridge.hub import SysidWatch

    w = SysidWatch()
    for k in range(50):
        assert w.on_datagram(2, (2, ("127.0.0.1", 40000))) is None
    for k in range(300):  # restarted: another address, once
        assert w.on_datagram(2, (2, ("127.0.0.1", 40001))) is None
    base, _ = ports
    logged = []
    hub = open_radio_hub(NODES, HOST, base, f"udpout:{HOST}:{base}", RadioConfig(), 7, tmp_path / "radio.tlog",
                         log=logged.append)
    rogue = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rogue.bind((HOST, 0))
    try:
        for k in range(3):
            for n in NODES:
                clients[n].sendto(position_frame(n, 100 * k), (HOST, base + n))
            cycle(hub, 0.2 * k)
        assert hub.counters.duplicate_sysids == {}
        for k in range(3, 8):
            clients[2].sendto(position_frame(2, 100 * k), (HOST, base + 2))
            cycle(hub, 0.2 * k)
            rogue.sendto(position_frame(2, 5), (HOST, base + 3))
            cycle(hub, 0.2 * k + 0.1)
        c2, r = clients[2].getsockname(), rogue.getsockname()
        text = f"duplicate sysid 2: node 2 from {c2[0]}:{c2[1]} and node 3 from {r[0]}:{r[1]} both send as vehicle 2"
        assert hub.counters.duplicate_sysids == {2: text}
        assert logged == [f"error: {text}"]
        got = recv_messages(clients[1]) + recv_messages(clients[255])
        said = [m for m in got if m.get_type() == "STATUSTEXT" and m.get_srcSystem() == 51]
        assert {m.severity for m in said} == {mavlink2.MAV_SEVERITY_ERROR}
        assert "".join(m.text for m in said[:len(said) // 2]) == text
        assert hub.stats()["duplicate_sysids"] == {2: text}
    finally:
        rogue.close()
        hub.close()


def test_a_radio_host_that_is_not_this_hosts_is_refused_as_a_usage_error_naming_it(tmp_path):
    """``--radio-host`` copied from another machine's address (separate hosts): exit 2 with
    the address named, not a bare 'Cannot assign requested address'."""
    from flightcore.errors import UsageError
    from sim_bridge.udp import open_udp

    with pytest.raises(UsageError, match=r"192\.0\.2\.1 is not an address of this host .*0\.0\.0\.0"):
        open_udp("udpin:192.0.2.1:14701")
    base = pick_port_block("127.0.0.1", 27000 + (os.getpid() % 200) * 40, range(1, 4))
    p = subprocess.run([sys.executable, "-m", "sim_bridge.cli", "serve", "--scenario", "paper-cyclic",
                        "--base-port", str(base), "--radio-host", "192.0.2.1", "--gcs-url", "none",
                        "--startup-timeout", "1", "--out", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, p.stderr
    assert "192.0.2.1 is not an address of this host" in p.stderr.strip().splitlines()[-1]
    p = subprocess.run([sys.executable, "-m", "sim_bridge.cli", "serve", "--scenario", "paper-cyclic",
                        "--fc-url-template", "udpin:192.0.2.1:{port}", "--gcs-url", "none", "--startup-timeout", "1",
                        "--out", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, p.stderr
    last = p.stderr.strip().splitlines()[-1]
    assert "FC link of vehicle 1" in last and "192.0.2.1 is not an address of this host" in last, last
