"""The fleet configuration over the real stack: `sim-bridge up`, companion processes, the
emulated radio, signed; a ground station on the radio's ground-station node.

* lockstep, 30 % bursty loss: the console's mechanism (groundstation Controls + FleetModel
  on a live socket) changes the radius mid-flight; every vehicle flies it from one time;
* lockstep: companion 3 is killed and restarted with ``--set formation.radius=3``; it adopts
  the fleet's radius; the live console model and radio.tlog show the disagreement;
* real time: MAVProxy's ``param set FORM_RADIUS 2.0`` to vehicle 1 (``--cmd``, signing
  with ``signing key PASSPHRASE``) ends with every pairwise distance at 2 sqrt 3.

Every process is stopped at the end (the run's endpoints.json pids are killed if alive).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shlex
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from flightcore import fleetconfig, scenario
from groundstation.controls import Controls
from groundstation.fleet import FleetModel
from groundstation.formation import FormationContext
from mavio.codec import FrameCodec
from mavio.signing import Signer, keygen, load_key
from mavio.tlog import read_tlog
from sim_bridge.udp import pick_port_block

from mavproxy_peer import MAVPROXY, MavProxy
from procs import positions_at, stop_run

pytestmark = [pytest.mark.sitl, pytest.mark.slow]
HOST = "127.0.0.1"
ROOT = Path(__file__).resolve().parents[1]
STILL = "reference.waypoints=[{t = 0.0, x = 3.0, y = 0.0}]"  # no second leg: the formation settles
BURSTY_30 = ["--set", "radio.burst_p_good_to_bad=0.0857", "--set", "radio.burst_p_bad_to_good=0.2",
             "--set", "radio.burst_loss_bad=1.0"]
SIDE_1, SIDE_2 = math.sqrt(3.0), 2.0 * math.sqrt(3.0)


def distances(p) -> list[float]:
    return [float(np.linalg.norm(p[i] - p[j])) for i, j in ((0, 1), (1, 2), (0, 2))]


class Stack:
    """``sim-bridge up`` for 3 vehicles on free ports; ``gcs_port`` is its ground-station node."""

    def __init__(self, out: Path, *args, port_base: int):
        self.out = out
        base = pick_port_block(HOST, port_base + (os.getpid() % 100) * 60, range(1, 4))
        radio = pick_port_block(HOST, base + 10, range(0, 4), avoid={base + 1, base + 2, base + 3})
        self.gcs_port = radio
        cmd = [sys.executable, "-m", "sim_bridge.cli", "up", "--vehicles", "3", "--scenario", "paper-cyclic",
               "--out", str(out), "--base-port", str(base), "--radio-base-port", str(radio + 1),
               "--gcs-url", f"udpout:{HOST}:{radio}", *args]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        self.stdout = self.stderr = ""

    def endpoints(self, timeout_s: float = 30.0) -> list[dict]:
        ep = self.out / "endpoints.json"
        end = time.monotonic() + timeout_s
        while not ep.exists():
            assert time.monotonic() < end, "no endpoints.json"
            assert self.proc.poll() is None, self.proc.communicate()
            time.sleep(0.05)
        return json.loads(ep.read_text())

    def wait(self, timeout_s: float) -> int:
        try:
            self.stdout, self.stderr = self.proc.communicate(timeout=timeout_s)
        finally:
            self.close()
        return self.proc.returncode

    def close(self) -> None:
        stop_run(self.proc, self.out)


class Console:
    """The console's FleetModel + Controls on a signed socket at the ground-station node; its
    clock is the fleet's simulated time (as heard), so its retries keep pace with a lockstep run."""

    def __init__(self, port: int, key: bytes):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((HOST, port))
        self.sock.settimeout(0.02)
        self.codec = FrameCodec(255, 190, signer=Signer(key, 0))
        self.addr = None
        self.model = FleetModel(leader_sysid=1)
        self.controls = Controls(self.model, self, FormationContext("paper-cyclic", (STILL,), 3),
                                 lambda: self.model.sim_time_s or 0.0)
        self._next_tick = 0.0
        self._next_request = 0.0

    def send(self, msg) -> bool:  # the Controls' sender
        if self.addr is None:
            return False
        self.sock.sendto(self.codec.encode(msg), self.addr)
        return True

    def poll(self, duration_s: float) -> None:
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            try:
                data, self.addr = self.sock.recvfrom(65535)
                now = time.monotonic()
                for m in self.codec.decode(data):
                    self.model.ingest(m, now)
            except (socket.timeout, BlockingIOError):
                pass
            now = time.monotonic()
            if now >= self._next_tick:
                self._next_tick = now + 0.05
                self.controls.tick()
            if now >= self._next_request:
                self._next_request = now + 1.0
                self.controls.request_params()

    def close(self) -> None:
        self.sock.close()


def tlog_messages(path: Path, types: set[str]) -> list:
    return [m for _, m in read_tlog(path) if m.get_type() in types]


def config_reports(path: Path) -> dict[int, list[tuple[int, int, int]]]:
    """sysid -> [(time_boot_ms, version, hash)] of the CFG_VER + CFG_ID pairs in a tlog."""
    out: dict[int, list] = {}
    ver: dict[int, tuple[int, int]] = {}
    for m in tlog_messages(path, {"NAMED_VALUE_INT"}):
        s = m.get_srcSystem()
        if m.name == "CFG_VER":
            ver[s] = (m.time_boot_ms, m.value)
        elif m.name == "CFG_ID" and s in ver and ver[s][0] == m.time_boot_ms:
            out.setdefault(s, []).append((m.time_boot_ms, ver[s][1], m.value))
    return out


def texts(path: Path) -> list[tuple[int, str]]:
    """(sysid, STATUSTEXT with its chunks joined) in a tlog."""
    out, chunks = [], {}
    for m in tlog_messages(path, {"STATUSTEXT"}):
        key = (m.get_srcSystem(), m.id)
        if m.id:
            chunks.setdefault(key, []).append(m.text)
            if len(m.text) == 50:
                continue
            out.append((m.get_srcSystem(), "".join(chunks.pop(key))))
        else:
            out.append((m.get_srcSystem(), m.text))
    return out


def assert_one_switch(reports: dict, old: int, new: int, commit_ms: int) -> None:
    """Every vehicle reported ``old`` before the commit time and ``new`` from it on: the
    fleet never flew a mix (up to a lost report)."""
    for sysid in (1, 2, 3):
        before = {h for t, _, h in reports[sysid] if t < commit_ms}
        after = {h for t, _, h in reports[sysid] if t >= commit_ms}
        assert before == {old} and after == {new}, (sysid, before, after, commit_ms)


# ------------------------------------------------------------------ lockstep, bursty loss, the console

def test_console_changes_the_radius_mid_flight_in_lockstep_under_30_percent_bursty_loss(tmp_path):
    key_file = tmp_path / "signing.key"
    keygen(key_file)
    out = tmp_path / "run"
    stack = Stack(out, "--lockstep", "--duration", "100", "--key", str(key_file), "--set", STILL, *BURSTY_30,
                  port_base=41000)
    con = Console(stack.gcs_port, load_key(key_file))
    applies = 0
    try:
        stack.endpoints()
        end = time.monotonic() + 300
        plan = None
        while stack.proc.poll() is None and time.monotonic() < end:
            con.poll(0.05)
            gave_up = any(status == "no echo" for _, status in con.controls.fleet_done)
            if (con.model.sim_time_s or 0.0) >= 20.0 and (plan is None or gave_up) and applies < 3:
                # An operator applies again when the console reports no echo: the Gilbert-Elliott
                # chain of a link steps per frame, so on the console's sparse link to the leader
                # (a frame every 2 s) one bad burst can swallow all ten PARAM_SETs of an apply
                con.controls.fleet_done.clear()
                plan = con.controls.apply_formation(dataclasses.replace(con.controls.current_settings(),
                                                                        radius_m=2.0))
                applies += 1
                assert plan.ok, plan
        assert stack.wait(60) == 0, stack.stderr
    finally:
        con.close()
        stack.close()
    assert plan is not None
    reqs = {k: (r.status, r.reason) for k, r in con.model.params.items() if k[1] == "FORM_RADIUS"}
    assert {k: v[0] for k, v in reqs.items()} == {(i, "FORM_RADIUS"): "accepted" for i in (1, 2, 3)}, (reqs, applies)
    nodes = json.loads((out / "summary.json").read_text())["sitl"]["radio"]["nodes"].values()
    lost = sum(n["lost_burst"] for n in nodes)
    assert 0.25 < lost / (lost + sum(n["delivered"] for n in nodes)) < 0.35  # the channel is what it says
    reports = config_reports(out / "radio.tlog")
    commits = tlog_messages(out / "radio.tlog", {"COMMAND_LONG"})
    commits = [m for m in commits if m.command == 31011]
    # one change with one commit time: coordinated by the leader, or the lowest live sysid
    # while the leader was not heard (companion/agreement.py; under bursty loss vehicle 2 can
    # lose the leader just as the PARAM_SET arrives, seen in a run with another test beside
    # it), or both at once, each committing the very same change (hash and time: seen once)
    coordinators = {m.get_srcSystem() for m in commits}
    assert commits and coordinators <= {1, 2}, coordinators
    first = {}  # each coordinator's first commit: (hash halves, commit time halves)
    for m in commits:
        first.setdefault(m.get_srcSystem(), (m.param4, m.param5, m.param6, m.param7))
    assert len(set(first.values())) == 1, first
    for coordinator in sorted(coordinators - {1}):
        lines = (out / f"companion-{coordinator}.log").read_text().splitlines()
        proposed = [n for n, line in enumerate(lines) if ": proposing v1 #" in line]
        assert coordinator == 2 and proposed, lines[-20:]
        leader_events = [line for line in lines[:proposed[0]] if "leader 1 lost" in line or "leader 1 back" in line]
        assert leader_events and "lost:" in leader_events[-1], leader_events[-5:]  # lost, not back yet
    commit_ms = (int(commits[0].param6) << 16) | int(commits[0].param7)
    new = fleetconfig.join_hash(commits[0].param4, commits[0].param5)
    old = reports[1][0][2]
    assert new != old and 20_000 <= commit_ms <= 20_000 + 22_000 * applies
    assert_one_switch(reports, old, new, commit_ms)
    for sysid in (1, 2, 3):
        log = (out / f"companion-{sysid}.log").read_text()
        assert f"configuration {fleetconfig.id_text(1, new)} applied: FORM_RADIUS=2" in log
    p = positions_at(out, 100.0, n=3)
    d = distances(p)
    assert np.all(np.abs(np.array(d) - SIDE_2) < 0.05), (d, commit_ms, applies)


# ------------------------------------------------------------------ a companion restarted with other settings

WRAPPER = """\
import os, sys
marker, args = sys.argv[1], sys.argv[2:]
if args[args.index("--sysid") + 1] == "3":
    if os.path.exists(marker):
        args += ["--set", "formation.radius=3"]  # the restart: other settings
    else:
        open(marker, "w").close()
os.execv(sys.executable, [sys.executable, "-m", "companion.cli"] + args)
"""


def test_a_companion_restarted_with_another_radius_rejoins_at_the_fleets(tmp_path):
    key_file = tmp_path / "signing.key"
    keygen(key_file)
    wrapper = tmp_path / "wrapper.py"
    wrapper.write_text(WRAPPER)
    out = tmp_path / "run"
    cmd = shlex.join([sys.executable, str(wrapper), str(tmp_path / "started-3")])
    stack = Stack(out, "--lockstep", "--duration", "100", "--key", str(key_file), "--set", STILL,
                  "--companion-exit", "restart", "--companion-command", cmd, port_base=43000)
    con = Console(stack.gcs_port, load_key(key_file))
    odd_seen: list[float] = []
    try:
        first = {r["sysid"]: r["pid"] for r in stack.endpoints()}
        end = time.monotonic() + 300
        killed = False
        while stack.proc.poll() is None and time.monotonic() < end:
            con.poll(0.05)
            t = con.model.sim_time_s or 0.0
            if not killed and t >= 30.0:
                os.kill(first[3], signal.SIGTERM)
                killed = True
            v3 = con.model.vehicles.get(3)
            if v3 is not None and v3.odd:
                odd_seen.append(t)
        assert stack.wait(60) == 0, stack.stderr
    finally:
        con.close()
        stack.close()
    assert killed
    fleet_h = fleetconfig.config_hash(scenario.load("paper-cyclic", [STILL]))
    odd_h = fleetconfig.config_hash(scenario.load("paper-cyclic", [STILL, "formation.radius=3"]))
    reports = config_reports(out / "radio.tlog")
    seen3 = [h for _, _, h in reports[3]]
    assert odd_h in seen3 and seen3[-1] == fleet_h  # the tlog: its other id while it lasted, then the fleet's
    odd_ms = [t for t, _, h in reports[3] if h == odd_h]
    assert max(odd_ms) - min(odd_ms) < 3000  # adopted within a few seconds of its first report
    said = texts(out / "radio.tlog")
    mine, theirs = fleetconfig.id_text(0, odd_h), fleetconfig.id_text(0, fleet_h)
    for s in (1, 2):
        assert (s, f"configuration mismatch: vehicle 3 flies {mine}, vehicle {s} {theirs}: 3 out of the "
                   f"consensus") in said, [x for x in said if "configuration" in x[1]]
    assert any(s == 3 and "adopted from vehicle" in x for s, x in said)
    # the console saw it: the vehicle marked odd, the split and the agreement in the event log
    assert odd_seen, "the console never marked vehicle 3"
    events = [e.text for e in con.model.events if e.kind == "config"]
    assert any(e.startswith("fleet configuration split: 1, 2 v0 #") and mine in e for e in events), events
    assert any(e.startswith("fleet configuration agreed") for e in events), events
    log3 = (out / "companion-3.log").read_text()
    assert "adopted from vehicle" in log3
    p = positions_at(out, 100.0, n=3)
    d = distances(p)
    assert np.all(np.abs(np.array(d) - SIDE_1) < 0.05), d  # the fleet's radius, 1


# ------------------------------------------------------------------ MAVProxy, real time



AT_SLOTS = "vehicles.initial_positions=[[4.0, 0.0, 0.0], [2.5, -0.866, 0.0], [2.5, 0.866, 0.0]]"


V1_RADIUS_2 = ("AP: FORM_RADIUS=2: proposing v1 #", "acknowledged: commit at t=")  # vehicle 1's alone


@pytest.mark.realtime
@pytest.mark.skipif(not Path(MAVPROXY).exists(), reason="MAVProxy not installed (the test extras)")
def test_mavproxy_param_set_on_vehicle_1_resizes_the_whole_fleet_in_real_time(tmp_path):
    """MAVProxy addresses vehicle 1 only. On a 3-vehicle real-time stack (starting under its
    radius-1 slots): `param set FORM_RADIUS 0.1` (slots too close) prints the refusal and
    changes nothing; `param set FORM_RADIUS 2.0` ends with every pairwise distance within
    0.05 m of 2 sqrt 3."""
    out = tmp_path / "run"
    passphrase = "fleet-config-test"
    stack = Stack(out, "--realtime", "--duration", "60", "--passphrase", passphrase, "--set", STILL,
                  "--set", AT_SLOTS, port_base=45000)
    mp = None
    refused_out = mp_out = ""
    try:
        stack.endpoints()
        # MAVProxy runs --cmd at start, before it has the parameters, so `repeat` tries the set
        # again every 5 s (a set expires after its three attempts, 1 s apart, so it is not reset
        # before MAVProxy reports it); its MAVFTP request is refused at once
        mp = MavProxy(stack.gcs_port, tmp_path / "mp-refused", "--non-interactive", "--no-state", "--cmd",
                      f"signing key {passphrase}; repeat add 5 param set FORM_RADIUS 0.1")
        mp.wait_for("AP: FORM_RADIUS refused: ", 30.0)
        mp.wait_for("Failed to set FORM_RADIUS to 0.1", 30.0)
        refused_out, mp = mp.stop(), None
        assert stack.proc.poll() is None, stack.proc.communicate()
        mp = MavProxy(stack.gcs_port, tmp_path / "mp-set", "--non-interactive", "--no-state", "--cmd",
                      f"signing key {passphrase}; repeat add 5 param set FORM_RADIUS 2.0")
        mp.wait_for_any(V1_RADIUS_2, 30.0)
        assert stack.wait(90) == 0, stack.stderr
    finally:
        if mp is not None:
            mp_out = mp.stop()
        stack.close()
    assert "AP: FORM_RADIUS refused: " in refused_out and "min_separation" in refused_out, refused_out
    assert "Failed to set FORM_RADIUS to 0.1 (invalid returned value 1.0)" in refused_out, refused_out
    assert "Failed to set FORM_RADIUS" not in mp_out, mp_out
    # vehicle 1's STATUSTEXTs of the change, as MAVProxy prints them (each crosses the emulated
    # air once: one may be lost to the channel access, as on a real radio)
    assert any(x in mp_out for x in V1_RADIUS_2), mp_out
    reports = config_reports(out / "radio.tlog")
    commits = [m for m in tlog_messages(out / "radio.tlog", {"COMMAND_LONG"}) if m.command == 31011]
    commit_ms = (int(commits[0].param6) << 16) | int(commits[0].param7)
    new = fleetconfig.join_hash(commits[0].param4, commits[0].param5)
    assert_one_switch(reports, reports[1][0][2], new, commit_ms)
    assert commit_ms < 25_000, commit_ms  # early enough to settle by the end
    assert all(h == reports[1][0][2] for t, _, h in reports[1] if t < commit_ms)  # the refusal changed nothing
    p = positions_at(out, 60.0, n=3)
    d = distances(p)
    assert np.all(np.abs(np.array(d) - SIDE_2) < 0.05), d
