"""MAVProxy, a ground station nobody here wrote, against one signed real-time SITL stack.

One ``sim-bridge up`` (3 vehicles, paper-cyclic inside a geofence box it does not reach)
serves two MAVProxy sessions in turn, each driven on its stdin as an operator types
(``--non-interactive`` would ignore stdin), with the command lines docs/groundstation.md
gives:

* started with only ``--master`` and ``signing key``: it detects all three vehicles, its
  parameter download of the vehicle it targets ends within 3 s of MAVProxy connecting and
  that of each other vehicle within 3 s of ``vehicle N:191``, with no MAVFTP timeout (the
  vehicles refuse MAVFTP at once, so MAVProxy falls back to PARAM_REQUEST_LIST);
* with ``--target-system 1 --target-component 191`` (the leader): ``param set CONS_GAIN
  2.0`` is refused by the stability verdict and MAVProxy prints the STATUSTEXT; ``rc 4
  1800`` turns the leader's heading; ``fence list`` reads the fence; ``disarm`` is refused
  in flight, ``disarm force`` and ``arm throttle`` are accepted, with the HEARTBEAT armed
  bit following (MAVProxy's own mav.tlog).
"""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from companion import params
from flightcore.companion_settings import CompanionConfig
from sim_bridge.udp import pick_port_block

from mavproxy_peer import MAVPROXY, MavProxy
from procs import HostProbe, kill_run, stop_groups, wait_for_flight

pytestmark = [pytest.mark.sitl, pytest.mark.realtime,
              pytest.mark.skipif(not Path(MAVPROXY).exists(),
                                 reason="MAVProxy is not installed (pip install MAVProxy)")]
HOST = "127.0.0.1"
PASS = "mavproxy-test"
N_PARAMS = params.count()
RECEIVED = f"Received {N_PARAMS} parameters"
FENCE = ["geofence.enable=true", "geofence.x_min=-3", "geofence.x_max=12.5", "geofence.y_min=-4",
         "geofence.y_max=4"]
ARM_DISARM, DENIED, ACCEPTED, ARMED_BIT = 400, 2, 0, 128


class Stack:
    def __init__(self, tmp: Path):
        base = pick_port_block(HOST, 31000 + (os.getpid() % 100) * 40, range(1, 4))
        self.port = pick_port_block(HOST, base + 10, range(0, 4), avoid={base + 1, base + 2, base + 3})
        self.out = tmp / "run"
        sets = [a for kv in FENCE for a in ("--set", kv)]
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sim_bridge.cli", "up", "--vehicles", "3", "--scenario", "paper-cyclic",
             "--realtime", "--duration", "120", "--passphrase", PASS, "--out", str(self.out),
             "--base-port", str(base), "--radio-base-port", str(self.port + 1),
             "--gcs-url", f"udpout:{HOST}:{self.port}", *sets],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        # the budgets below are the stack's and MAVProxy's: a stall of the host inside one
        # (this bare loop in its own process woke late) is not charged to them
        self.probe = HostProbe()

    def stalled(self, t0_wall: float, t1_wall: float) -> float:
        return self.probe.longest_stall(t0_wall, t1_wall)


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    s = Stack(tmp_path_factory.mktemp("mavproxy"))
    try:
        with s.probe:
            wait_for_flight(s.out, 1.0, timeout_s=90.0)  # attach to a flying stack, as an operator does
            yield s
    finally:
        stop_groups((s.proc,))
        kill_run(s.out)


def test_mavproxy_detects_the_fleet_and_fetches_every_vehicles_parameters_without_ftp_timeouts(stack, tmp_path):
    mp = MavProxy(stack.port, tmp_path / "mp", "--cmd", f"signing key {PASS}")
    try:
        connected = mp.wait_for("Connect udpin:", 30.0)
        for sysid in (1, 2, 3):
            mp.wait_for(f"Detected vehicle {sysid}:191", 10.0)
        first = mp.wait_for(RECEIVED, 10.0)
        mp.wait_for("_191.parm", 5.0)  # "Saved 40 parameters to DIR/mav_1_191.parm": whose they are
        target = int(re.findall(r"mav_(\d)_191\.parm", mp.text)[0])
        fetch = {target: first - connected}
        for k, sysid in enumerate(s for s in (1, 2, 3) if s != target):
            typed = mp.type(f"vehicle {sysid}:191")
            fetch[sysid] = mp.wait_for(RECEIVED, 10.0, count=k + 2) - typed
            mp.wait_for("_191.parm", 5.0, count=k + 2)
        before_exit = mp.text
    finally:
        mp.close()
    ftp = [s for s in before_exit.splitlines() if "ftp" in s.lower() and "requested parameter list" not in s.lower()]
    assert not ftp, before_exit
    for sysid in (1, 2, 3):
        assert f"mav_{sysid}_191.parm" in before_exit, before_exit
    # MAVProxy's own tlog: each vehicle's MAVFTP open refused at once, then the parameter list
    opens: dict[int, list[float]] = {1: [], 2: [], 3: []}
    naks: dict[int, list[float]] = {1: [], 2: [], 3: []}
    plist: dict[int, list[float]] = {1: [], 2: [], 3: []}
    reads: dict[int, list[float]] = {1: [], 2: [], 3: []}
    values: dict[int, list[float]] = {1: [], 2: [], 3: []}
    for m in mp.tlog(["FILE_TRANSFER_PROTOCOL", "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_VALUE"]):
        if m.get_type() == "PARAM_VALUE":
            if m.get_srcSystem() in values:
                values[m.get_srcSystem()].append(m._timestamp)
        elif m.get_type() == "FILE_TRANSFER_PROTOCOL":
            op = bytes(m.payload)[3]
            if m.get_srcSystem() == 255 and op == 4:
                opens[m.target_system].append(m._timestamp)
            elif m.get_srcSystem() in naks and op == 129:
                naks[m.get_srcSystem()].append(m._timestamp)
        elif m.get_srcSystem() == 255 and m.target_system in plist:
            (plist if m.get_type() == "PARAM_REQUEST_LIST" else reads)[m.target_system].append(m._timestamp)
    for sysid in (1, 2, 3):
        o, n, p = opens[sysid], naks[sysid], plist[sysid]
        # an open is answered at once (one may be lost on the air: MAVProxy sends it again a second later)
        assert any(0.0 <= b - a < 0.5 + stack.stalled(a, b) for a in o for b in n), (sysid, o, n, stack.probe.stalls)
        # the parameter list follows the refusal at one of MAVProxy's once-a-second checks
        assert p and 0.0 < p[0] - min(n) < 2.5 + stack.stalled(min(n), p[0]), (sysid, o, n, p, stack.probe.stalls)
    # rounds MAVProxy had to repeat because a frame was lost on the shared air (an FTP open
    # sent again; the whole list asked again, 2 s after a request nothing answered; missing
    # values asked one by one)
    rounds = {s: len(opens[s]) - 1 + len(plist[s]) - 1
              + sum(1 for a, b in zip([0.0] + reads[s], reads[s]) if b - a > 0.5) for s in (1, 2, 3)}
    # where each download's time went (MAVProxy's tlog, s from its first FTP open)
    phases = {s: {"opens": [round(t - opens[s][0], 2) for t in opens[s]],
                  "naks": [round(t - opens[s][0], 2) for t in naks[s]],
                  "list": [round(t - opens[s][0], 2) for t in plist[s]],
                  "values": (round(min(values[s]) - opens[s][0], 2), round(max(values[s]) - opens[s][0], 2),
                             len(values[s])) if values[s] else None,
                  "reads": [round(t - opens[s][0], 2) for t in reads[s]]} for s in (1, 2, 3)}
    print(f"parameter downloads (s): {fetch}; repeated rounds: {rounds}; phases: {phases}")
    for s in (1, 2, 3):
        # ours: the 40 values stream out within 1 s of MAVProxy's request (0.3-0.4 s measured)
        assert values[s] and max(values[s]) - plist[s][0] < 1.0 + 2.0 * rounds[s] + stack.stalled(
            plist[s][0], max(values[s])), (s, phases, rounds, stack.probe.stalls)
        # the whole download (~2.5 s measured): up to a second before MAVProxy sends its first
        # open and after the last value before it prints (its once-a-second checks), its wait
        # between our refusal and its request (at most 2.5 s, asserted above), our stream, and
        # 2 s for every round it had to repeat; only the stream and the refusal are ours
        asked = plist[s][0] - opens[s][0]
        stalled = stack.stalled(opens[s][0] - 1.0, max(values[s]) + 1.0)
        assert 0.0 < fetch[s] < asked + 3.0 + 2.0 * rounds[s] + stalled, \
            (s, fetch, asked, rounds, phases, stack.probe.stalls, before_exit)


def test_mavproxy_commands_the_leader(stack, tmp_path):
    """The leader's session: a verdict refusal, the yaw stick, the fence, disarm / arm."""
    from flightcore import geodesy, scenario

    mp = MavProxy(stack.port, tmp_path / "mp", "--target-system", "1", "--target-component", "191",
                  "--cmd", f"signing key {PASS}")
    try:
        mp.wait_for(RECEIVED, 30.0)  # MAVProxy sets only parameters it has
        mp.type("param set CONS_GAIN 2.0")  # cyclic of 3 with gain 2 leaves the Hurwitz region
        stick_on = mp.type("rc 4 1800")  # held while the refusal runs its three attempts
        mp.wait_for("Failed to set CONS_GAIN to 2.0 (invalid returned value 1.0)", 15.0)
        time.sleep(max(0.0, stick_on + 3.0 - time.monotonic()))
        mp.type("rc 4 1500")
        # MAVProxy sends MISSION_REQUEST_LIST once and re-requests only missing items: a request
        # or a MISSION_COUNT lost on the air leaves it silent, and an operator types it again
        for _ in range(3):
            asked = mp.type("fence list")
            if mp.seen("Requesting ", 4.0, since=asked):
                break
        mp.wait_for("Saved fence items", 10.0)
        mp.type("rc 4 0")  # released
        time.sleep(max(0.0, stick_on + 6.5 - time.monotonic()))  # the heading settles towards the new one
        mp.type("disarm")
        mp.wait_for("Got COMMAND_ACK: COMPONENT_ARM_DISARM: DENIED", 10.0)
        # MAVProxy sends a command once; one that never gets on the air (the emulated channel
        # stayed busy through its CSMA back-offs: the medium's dropped_channel_access, seen once
        # in CI), or whose ACK MAVProxy never logs (seen once in CI: the ACK on the air and sent
        # to its port, none in its tlog), gets no ACK, and an operator types it again (a forced
        # disarm of a disarmed vehicle is ACCEPTED too)
        for _ in range(3):
            asked = mp.type("disarm force")
            if mp.seen("Got COMMAND_ACK: COMPONENT_ARM_DISARM: ACCEPTED", 5.0, since=asked):
                break
        mp.wait_for("Got COMMAND_ACK: COMPONENT_ARM_DISARM: ACCEPTED", 1.0)
        mp.wait_for("DISARMED", 10.0)
        acks = mp.text.count("Got COMMAND_ACK: COMPONENT_ARM_DISARM: ACCEPTED")  # the disarm's
        for _ in range(3):
            asked = mp.type("arm throttle")
            if mp.seen("Got COMMAND_ACK: COMPONENT_ARM_DISARM: ACCEPTED", 5.0, since=asked):
                break
        mp.wait_for("Got COMMAND_ACK: COMPONENT_ARM_DISARM: ACCEPTED", 1.0, count=acks + 1)
        time.sleep(1.5)  # a 1 Hz HEARTBEAT after the arm
        text = mp.text
    finally:
        mp.close()
    # the verdict's refusal, as MAVProxy prints the leader's STATUSTEXT (chunks joined)
    refusal = [s for s in text.splitlines() if "AP: CONS_GAIN refused: " in s]
    assert refusal and "cyclic topology of 3 vehicles" in refusal[0] and "is unstable" in refusal[0], text
    # the fence: four inclusion vertices (5001, param1 = 4) at the box's corners
    items = [m.group(1, 2) for s in text.splitlines() if (m := re.search(r"5001 0 (\S+) (\S+) \S+ p1=4\.0", s))]
    assert len(items) == 4, text
    o = scenario.load("paper-cyclic").origin
    origin = geodesy.Origin(o.lat_deg, o.lon_deg, o.alt_m)
    corners = scenario.load("paper-cyclic", FENCE).geofence.vertices()
    for (lat, lon), (x, y) in zip(items, corners):
        n, e, _ = geodesy.geodetic_to_ned(float(lat), float(lon), o.alt_m, origin)
        assert abs(n - x) < 0.05 and abs(e - y) < 0.05, (n, e, x, y)
    assert "AP: disarm refused: airborne" in text, text

    log = mp.tlog(["RC_CHANNELS_OVERRIDE", "POSITION_TARGET_LOCAL_NED", "ATTITUDE", "COMMAND_LONG",
                   "COMMAND_ACK", "HEARTBEAT", "STATUSTEXT", "RADIO_STATUS"])
    rc = [(m._timestamp, m.chan4_raw) for m in log if m.get_type() == "RC_CHANNELS_OVERRIDE"
          and m.get_srcSystem() == 255 and (m.target_system, m.target_component) == (1, 191)]
    t_on = min(t for t, ch in rc if ch == 1800)
    t_off = min(t for t, ch in rc if ch == 1500)
    commands = [m for m in log if m.get_type() == "COMMAND_LONG" and m.get_srcSystem() == 255
                and m.command == ARM_DISARM]
    t_disarm = commands[0]._timestamp
    # the kill's CRITICAL STATUSTEXT is sent once, on the shared air like everything else:
    # MAVProxy prints it, unless the air lost it, which the ground station's radio then
    # counts (RADIO_STATUS.rxerrors, 1 Hz) after the forced disarm
    forced = [m for m in log if m.get_type() == "STATUSTEXT" and m.get_srcSystem() == 1
              and m.text.startswith("forced disarm by 255/")]
    if forced:
        assert "AP: forced disarm by 255/" in text, text
    else:
        t_force_cmd = commands[1]._timestamp
        errs = [(m._timestamp, m.rxerrors) for m in log if m.get_type() == "RADIO_STATUS"]
        before = [e for t, e in errs if t < t_force_cmd]
        assert before and errs[-1][1] > before[-1], ("forced-disarm STATUSTEXT neither received nor "
                                                     "counted lost", errs, text)
    # the leader's heading reference (POSITION_TARGET_LOCAL_NED.yaw, 1 Hz) turns at
    # stick x YAW_STICK_RATE for as long as the stick was held
    ref = [(m._timestamp, m.yaw) for m in log if m.get_type() == "POSITION_TARGET_LOCAL_NED"
           and m.get_srcSystem() == 1]
    ref0 = [y for t, y in ref if t < t_on][-1]
    ref1 = [y for t, y in ref if t_off + 1.0 < t < t_disarm][-1]
    turn = 0.6 * CompanionConfig().yaw_stick_rate_radps * (t_off - t_on)
    assert abs(math.remainder(ref1 - ref0, 2 * math.pi) - turn) < 0.1, (ref0, ref1, turn, t_off - t_on)
    # and the leader turns towards it (ATTITUDE, NED yaw: 1800 us is right, clockwise)
    att = [(m._timestamp, m.yaw) for m in log if m.get_type() == "ATTITUDE" and m.get_srcSystem() == 1]
    yaw0 = [y for t, y in att if t < t_on][-1]
    yaw1 = [y for t, y in att if t < t_disarm][-1]
    turned = math.remainder(yaw1 - yaw0, 2 * math.pi)
    assert abs(math.remainder(yaw0 - ref0, 2 * math.pi)) < 0.05, (yaw0, ref0)
    assert 0.4 * turn < turned < turn + 0.05, (turned, turn)
    # disarm (refused in flight), disarm force, arm throttle: the ACKs in order, and the
    # HEARTBEAT armed bit cleared by the forced disarm and set again by the arm
    # (the arm typed again if it got no ACK: every later command is the arm too)
    sent = [(c.param1, c.param2) for c in commands]
    assert sent[:3] == [(0.0, 0.0), (0.0, 21196.0), (1.0, 0.0)] and set(sent[3:]) <= {(1.0, 0.0)}, commands
    acks = [m for m in log if m.get_type() == "COMMAND_ACK" and m.get_srcSystem() == 1 and m.command == ARM_DISARM]
    results = [a.result for a in acks]
    assert results[:3] == [DENIED, ACCEPTED, ACCEPTED] and set(results[3:]) <= {ACCEPTED}, acks
    # (a HEARTBEAT the leader sent before it took a command may arrive after the command left)
    t_force, t_arm = commands[1]._timestamp, commands[2]._timestamp
    t_forced, t_armed = acks[1]._timestamp, acks[2]._timestamp
    beats = [(m._timestamp, bool(m.base_mode & ARMED_BIT)) for m in log if m.get_type() == "HEARTBEAT"
             and (m.get_srcSystem(), m.get_srcComponent()) == (1, 191)]
    before = [a for t, a in beats if t < t_force]
    # between the force and the arm: the disarmed HEARTBEAT (the one MAVProxy printed
    # DISARMED for; announced at once, so it may reach MAVProxy before the COMMAND_ACK of
    # the same step) and, from it on, no armed one
    between = [a for t, a in beats if t_force < t < t_arm]
    after = [a for t, a in beats if t > t_armed]
    assert before and all(before), beats
    assert False in between and not any(between[between.index(False):]), (beats, t_force, t_forced, t_arm)
    assert after and all(after), beats
