"""The companion process over loopback UDP (127.0.0.1), driven by plain pymavlink clients.

One companion subprocess per test module: a ground station on its radio link runs the
parameter protocol; a fake flight controller on its autopilot link sends states and reads
HIL_ACTUATOR_CONTROLS. The fixture always terminates the process it starts.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from companion import cli, messages, params
from mavio.link import MAV_COMP_ID_ONBOARD_COMPUTER, mavlink2 as mav, open_link
from pymavlink import mavutil

HOST = "127.0.0.1"
STARTUP_S = 30.0
REPLY_S = 5.0
SCENARIO = ["--scenario", "paper-cyclic", "--set", "vehicles.count=6", "--set", "formation.shape='polygon'"]


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


def _client(port: int, sysid: int, compid: int):
    return mavutil.mavlink_connection(f"udpout:{HOST}:{port}", source_system=sysid, source_component=compid,
                                      dialect="common")


def _recv(conn, mtype, timeout_s=REPLY_S, cond=lambda m: True, poke=None):
    """The next ``mtype`` message satisfying ``cond`` within ``timeout_s`` (None if none)."""
    end = time.monotonic() + timeout_s
    next_poke = 0.0
    while time.monotonic() < end:
        if poke is not None and time.monotonic() >= next_poke:
            poke()
            next_poke = time.monotonic() + 0.5
        m = conn.recv_match(type=mtype, blocking=True, timeout=0.1)
        if m is not None and cond(m):
            return m
    return None


def _statustexts(conn, timeout_s=REPLY_S, until=lambda text: True) -> list[str]:
    """Collect STATUSTEXTs (chunks joined) until one satisfies ``until``."""
    texts, chunks = [], {}
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        m = conn.recv_match(type="STATUSTEXT", blocking=True, timeout=0.1)
        if m is None:
            continue
        if m.id == 0:
            text = m.text
        else:
            chunks.setdefault(m.id, []).append(m.text)
            if len(m.text) == 50:
                continue
            text = "".join(chunks.pop(m.id))
        texts.append((m.severity, text))
        if until(text):
            break
    return texts


@pytest.fixture(scope="module")
def proc():
    ap, radio, direct = _free_udp_port(), _free_udp_port(), _free_udp_port()
    cmd = [sys.executable, "-m", "companion.cli", "--sysid", "1", "--autopilot", f"udpin:{HOST}:{ap}",
           "--radio", f"udpin:{HOST}:{radio}", "--gcs", f"udpout:{HOST}:{direct}",
           "--failsafe-timeout", "0.5", "--log-level", "warning", *SCENARIO]
    direct_gcs = mavutil.mavlink_connection(f"udpin:{HOST}:{direct}", source_system=255, source_component=190,
                                            dialect="common")
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    gcs = _client(radio, 255, 190)
    fc = _client(ap, 1, mav.MAV_COMP_ID_AUTOPILOT1)
    try:
        hb = _recv(gcs, "HEARTBEAT", STARTUP_S, cond=lambda m: m.get_srcSystem() == 1,
                   poke=lambda: gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0))
        assert hb is not None, f"no HEARTBEAT from the companion: {p.poll()=}"
        p.direct_gcs = direct_gcs
        yield p, gcs, fc
    finally:
        direct_gcs.close()
        if p.poll() is None:
            p.terminate()
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)
        gcs.close()
        fc.close()


def _param(gcs, name, timeout_s=REPLY_S):
    return _recv(gcs, "PARAM_VALUE", timeout_s, cond=lambda m: m.param_id == name)


@pytest.mark.sitl
def test_param_list_read_and_set(proc):
    p, gcs, fc = proc
    gcs.mav.param_request_list_send(1, 191)
    got = {}
    end = time.monotonic() + REPLY_S
    while len(got) < params.count() and time.monotonic() < end:
        m = gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.1)
        if m is not None:
            assert m.param_count == params.count() and m.param_type == mav.MAV_PARAM_TYPE_REAL32
            got[m.param_index] = (m.param_id, m.param_value)
    assert sorted(got) == list(range(params.count()))
    assert [got[k][0] for k in sorted(got)] == [q.name for q in params.PARAMS]
    assert got[params.find("FORM_RADIUS")][1] == pytest.approx(1.0)
    assert got[params.find("TOPO_KIND")][1] == 1.0  # cyclic

    gcs.mav.param_request_read_send(1, 191, b"CM_K", -1)
    m = _param(gcs, "CM_K")
    assert m is not None and m.param_value == pytest.approx(1.5) and m.param_index == params.find("CM_K")
    gcs.mav.param_request_read_send(1, 191, b"", params.find("BCAST_RATE"))
    assert _param(gcs, "BCAST_RATE").param_value == pytest.approx(10.0)

    gcs.mav.param_set_send(1, 191, b"BCAST_RATE", 5.0, mav.MAV_PARAM_TYPE_REAL32)  # per vehicle: at once
    m = _param(gcs, "BCAST_RATE")
    assert m is not None and m.param_value == pytest.approx(5.0, abs=1e-6)
    # fleet-wide: a change for the whole fleet, and this vehicle hears none of the other five
    gcs.mav.param_set_send(1, 191, b"FORM_RADIUS", 1.5, mav.MAV_PARAM_TYPE_REAL32)
    m = _param(gcs, "FORM_RADIUS")
    assert m is not None and m.param_value == pytest.approx(1.0, abs=1e-6)
    texts = _statustexts(gcs, until=lambda t: "FORM_RADIUS" in t)
    assert any("FORM_RADIUS refused: a fleet-wide change needs a majority of the 6 vehicles" in t
               for _, t in texts), texts


@pytest.mark.sitl
@pytest.mark.parametrize("name, value, why", [
    ("FORM_RADIUS", -1.0, "out of range"),
    ("CM_K", math.nan, "not a finite number"),
    ("TOPO_KIND", 2.0, "unstable"),  # complete graph of 6 vehicles with unit gains
])
def test_invalid_param_set_is_refused_with_a_statustext(proc, name, value, why):
    p, gcs, fc = proc
    gcs.mav.param_request_read_send(1, 191, name.encode(), -1)
    before = _param(gcs, name).param_value
    gcs.mav.param_set_send(1, 191, name.encode(), value, mav.MAV_PARAM_TYPE_REAL32)
    m = _param(gcs, name)
    assert m is not None and m.param_value == before
    texts = _statustexts(gcs, until=lambda t: name in t)
    assert any(sev == mav.MAV_SEVERITY_WARNING and name in t and why in t for sev, t in texts), texts


@pytest.mark.sitl
def test_state_in_actuator_command_out(proc):
    p, gcs, fc = proc
    s = [3.0, 2.0, 0.5, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    for t_ms in (120, 130):
        fc.mav.send(messages.attitude(t_ms, s))
        fc.mav.send(messages.local_position(t_ms, s))
        m = _recv(fc, "HIL_ACTUATOR_CONTROLS", cond=lambda m: m.time_usec == t_ms * 1000)
        assert m is not None, f"no HIL_ACTUATOR_CONTROLS for t={t_ms} ms"
        assert m.flags & mav.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP and 0.0 < m.controls[0] <= 2.0
    assert _recv(gcs, "LOCAL_POSITION_NED", cond=lambda m: m.get_srcSystem() == 1) is not None
    # silence on the autopilot link: reported once, the process keeps serving
    texts = _statustexts(gcs, timeout_s=5.0, until=lambda t: "failsafe" in t)
    assert any(sev == mav.MAV_SEVERITY_CRITICAL and "failsafe" in t for sev, t in texts), texts
    fc.mav.send(messages.attitude(140, s))
    fc.mav.send(messages.local_position(140, s))
    assert _recv(fc, "HIL_ACTUATOR_CONTROLS", cond=lambda m: m.time_usec == 140_000) is not None


@pytest.mark.sitl
def test_garbage_frames_do_not_stop_it(proc):
    p, gcs, fc = proc
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        dest = gcs.destination_addr  # the companion's radio port
        for blob in (b"\xfd\xff\x00\x00\x00\x01\x02" + os.urandom(40), os.urandom(300), b"\xfe" * 20,
                     b"\xfd\x09\x00\x00\x00\xff\xbe\x00\x00\x00" + os.urandom(11)):
            raw.sendto(blob, dest)
    finally:
        raw.close()
    # each datagram is parsed on its own: the first request after the garbage is answered
    gcs.mav.param_request_read_send(1, 191, b"FORM_ALT", -1)
    m = _param(gcs, "FORM_ALT")
    assert m is not None and m.param_value == pytest.approx(1.0)
    assert p.poll() is None


@pytest.mark.sitl
def test_direct_gcs_link_is_served_like_the_radio(proc):
    p, gcs, fc = proc
    direct = p.direct_gcs
    hb = _recv(direct, "HEARTBEAT", cond=lambda m: m.get_srcSystem() == 1)  # udpout: sent from the start
    assert hb is not None and hb.type == mav.MAV_TYPE_QUADROTOR
    direct.mav.param_request_read_send(1, 191, b"LEADER_SYSID", -1)
    m = _param(direct, "LEADER_SYSID")
    assert m is not None and m.param_value == 1.0


@pytest.mark.sitl
def test_sigterm_exits_cleanly(proc):
    p, gcs, fc = proc
    p.send_signal(signal.SIGTERM)
    assert p.wait(timeout=10) == 0


@pytest.mark.sitl
def test_exit_after_silent_ends_a_companion_whose_autopilot_is_gone():
    """Started by hand with no bridge, it exits 0 once the autopilot link has been silent for
    --exit-after-silent; states keep it running, and their end starts the count again."""
    silent_s = 1.5
    nobody = _free_udp_port()  # nothing listens here: no bridge
    cmd = [sys.executable, "-m", "companion.cli", "--sysid", "1", "--autopilot", f"udpout:{HOST}:{nobody}",
           "--radio", f"udpout:{HOST}:{_free_udp_port()}", "--exit-after-silent", str(silent_s), *SCENARIO]
    t0 = time.monotonic()
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=STARTUP_S + 30)
    wall = time.monotonic() - t0
    assert p.returncode == 0, p.stderr
    assert "autopilot link silent for" in p.stderr and "(--exit-after-silent 1.5): exiting" in p.stderr
    assert wall >= silent_s
    # with a flight controller sending states it runs on, and exits silent_s after they stop
    ap = _free_udp_port()
    p = subprocess.Popen([*cmd[:6], f"udpin:{HOST}:{ap}", *cmd[7:]], stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True)
    fc = _client(ap, 1, mav.MAV_COMP_ID_AUTOPILOT1)
    try:
        got = _recv(fc, "HIL_ACTUATOR_CONTROLS", STARTUP_S,
                    poke=lambda: (fc.mav.attitude_send(0, 0, 0, 0, 0, 0, 0),
                                  fc.mav.local_position_ned_send(0, 0, 0, -1, 0, 0, 0)))
        assert got is not None, "no answer to the first state"
        start = time.monotonic()
        ms = 0
        while time.monotonic() - start < 2 * silent_s:  # states at 100 Hz for twice the limit
            ms += 10
            fc.mav.attitude_send(ms, 0, 0, 0, 0, 0, 0)
            fc.mav.local_position_ned_send(ms, 0, 0, -1, 0, 0, 0)
            time.sleep(0.01)
        assert p.poll() is None, "exited although states were arriving"
        stopped = time.monotonic()
        assert p.wait(timeout=silent_s + 10) == 0
        assert time.monotonic() - stopped >= silent_s - 0.1
    finally:
        if p.poll() is None:
            p.kill()
        p.communicate()
        fc.close()


# ------------------------------------------------------------------ flags (in process)

@pytest.mark.parametrize("argv, named", [
    (["--sysid", "0"], "0"),
    (["--sysid", "7"], "--sysid 7"),
    (["--scenario", "nope"], "nope"),
    (["--set", "formation.radius=-1"], "formation.radius"),
    (["--set", "companion.bogus=1"], "companion.bogus"),
    (["--set", "companion.broadcast_rate_hz=0"], "companion.broadcast_rate_hz"),
    (["--failsafe-timeout", "nan"], "nan"),
    (["--radio", "udpin:127.0.0.1:notaport"], "udpin:127.0.0.1:notaport"),
    (["--log-level", "loud"], "loud"),
    (["--exit-after-silent", "0"], "'0' must be a positive number of seconds"),
])
def test_bad_flags_exit_2_naming_the_value(capsys, argv, named):
    base = {"--sysid": "1", "--autopilot": f"udpin:{HOST}:0", "--radio": f"udpin:{HOST}:0"}
    args = []
    for k, v in base.items():
        if k not in argv:
            args += [k, v]
    try:
        rc = cli.main(args + argv)
    except SystemExit as exc:
        rc = exc.code
    assert rc == 2
    assert named in capsys.readouterr().err


# ------------------------------------------------------------------ mavio: whole datagrams

def test_whole_datagram_link_loses_no_frame_to_garbage():
    port = _free_udp_port()
    link = open_link(f"udpin:{HOST}:{port}", 1, MAV_COMP_ID_ONBOARD_COMPUTER, whole_datagrams=True)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx = mav.MAVLink(None, srcSystem=255, srcComponent=190)
    try:
        frames = [mav.MAVLink_param_request_read_message(1, 191, f"P{k}".encode(), -1).pack(tx) for k in range(3)]
        raw.sendto(b"\xfe" * 20, (HOST, port))  # a v1 header claiming 254 bytes
        raw.sendto(frames[0], (HOST, port))
        raw.sendto(frames[1] + frames[2], (HOST, port))  # two frames in one datagram
        got, end = [], time.monotonic() + REPLY_S
        while len(got) < 3 and time.monotonic() < end:
            m = link.recv(0.1)
            if m is not None:
                got.append(m.param_id)
        assert got == ["P0", "P1", "P2"]
        assert link.counters.bad_frames >= 1 and not link.pending()
    finally:
        raw.close()
        link.close()
