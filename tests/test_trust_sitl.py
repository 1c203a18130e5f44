"""End to end over loopback: ``sim-bridge up`` (lockstep, real companions) under attack and
faults.

* signing: a SET_POSITION_TARGET_LOCAL_NED to the leader, unsigned or signed with another
  key, does not change the target it reports; signed with the run's key, it does;
* garbage into every endpoint of endpoints.json during the paper run: every process keeps
  running and the run stays within its checkpoints;
* a follower's companion killed mid-run: the run completes, the others keep formation;
  killed and restarted by the launcher: it rejoins the formation;
* 30 % frame loss in bursts (Gilbert-Elliott): the formation still closes.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from mavio.codec import FrameCodec
from mavio.fuzz import KINDS, Fuzzer
from mavio.link import mavlink2 as mav
from mavio.signing import Signer, keygen, load_key
from sim_bridge.udp import pick_port_block
from procs import batch_allowed, positions_at, stop_run  # noqa: E402

pytestmark = [pytest.mark.sitl, pytest.mark.lockstep, pytest.mark.slow]
HOST = "127.0.0.1"
SIDE = math.sqrt(3.0)
ROOT = Path(__file__).resolve().parents[1]




class Up:
    """``sim-bridge up`` on free ports with the ground-station node sending to our socket."""

    def __init__(self, out: Path, *args):
        self.out = out
        base = pick_port_block(HOST, 37000 + (os.getpid() % 100) * 60, range(1, 4))
        radio = pick_port_block(HOST, base + 10, range(0, 4), avoid={base + 1, base + 2, base + 3})
        self.gcs_port = radio
        self.gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.gcs.bind((HOST, radio))
        self.gcs.settimeout(0.2)
        self.hub_addr = None
        self.cmd = [sys.executable, "-m", "sim_bridge.cli", "up", "--vehicles", "3", "--scenario", "paper-cyclic",
                    "--lockstep", "--out", str(out), "--base-port", str(base), "--radio-base-port", str(radio + 1),
                    "--gcs-url", f"udpout:{HOST}:{radio}", *args]
        self.proc = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        self.parser = FrameCodec(0, 0)
        self.stdout = self.stderr = ""

    def endpoints(self, timeout_s=30.0) -> list[dict]:
        ep = self.out / "endpoints.json"
        end = time.monotonic() + timeout_s
        while not ep.exists():
            assert time.monotonic() < end, "no endpoints.json"
            time.sleep(0.05)
        return json.loads(ep.read_text())

    def recv(self) -> list:
        try:
            data, addr = self.gcs.recvfrom(65535)
        except (socket.timeout, BlockingIOError):
            return []
        self.hub_addr = addr
        return self.parser.decode(data)

    def send(self, frame: bytes) -> None:
        self.gcs.sendto(frame, self.hub_addr)

    def wait(self, timeout_s=400.0) -> int:
        try:
            self.stdout, self.stderr = self.proc.communicate(timeout=timeout_s)
        finally:
            self.close()
        return self.proc.returncode

    def close(self) -> None:
        stop_run(self.proc, self.out)
        self.gcs.close()


@pytest.fixture
def up(tmp_path):
    started = []

    def start(*args, out=None):
        u = Up(out or tmp_path, *args)
        started.append(u)
        return u

    yield start
    for u in started:
        u.close()


def pairwise(p: np.ndarray) -> np.ndarray:
    return np.array([np.linalg.norm(p[i, :2] - p[j, :2]) for i, j in ((0, 1), (1, 2), (0, 2))])


def summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def assert_paper_checkpoints(out: Path, tol=0.05):
    for t, ref in ((60.0, (3.0, 0.0)), (120.0, (10.0, 0.0))):
        p = positions_at(out, t)
        cm = p[:, :2].mean(axis=0)
        assert np.hypot(*(cm - ref)) < tol, f"CM {cm} at t={t}"
        assert np.all(np.abs(pairwise(p) - SIDE) < tol), f"distances {pairwise(p)} at t={t}"


def wait_sim_time(u: Up, t_s: float, timeout_s=120.0) -> None:
    """Until a vehicle's broadcast says the simulated time has reached ``t_s``."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        for m in u.recv():
            if m.get_type() == "LOCAL_POSITION_NED" and m.time_boot_ms >= t_s * 1000:
                return
        assert u.proc.poll() is None, u.proc.communicate()
    raise AssertionError(f"simulated time never reached {t_s} s")


# ------------------------------------------------------------------ signing

def test_only_commands_signed_with_the_runs_key_move_the_leader_target(up, tmp_path):
    key_file = tmp_path / "run.key"
    keygen(key_file)
    key = load_key(key_file)
    u = up("--duration", "600", "--key", str(key_file), out=tmp_path / "run")  # ended by SIGINT
    targets = []  # (sim ms, x) of the leader's POSITION_TARGET_LOCAL_NED
    drops = {}

    def listen(seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            for m in u.recv():
                if m.get_srcSystem() == 1 and m.get_type() == "POSITION_TARGET_LOCAL_NED":
                    targets.append((m.time_boot_ms, m.x))
                elif m.get_srcSystem() == 1 and m.get_type() == "NAMED_VALUE_INT":
                    drops[m.name] = m.value

    end = time.monotonic() + 60.0
    while not targets and time.monotonic() < end and u.proc.poll() is None:
        listen(0.2)
    listen(0.5)
    assert targets and u.hub_addr is not None, u.proc.poll()
    cmd = mav.MAVLink_set_position_target_local_ned_message(
        0, 1, 191, mav.MAV_FRAME_LOCAL_NED, 0b0000_1101_1111_1000, -4.0, 5.0, -1.0, 0, 0, 0, 0, 0, 0, 0, 0)
    for codec, label in ((FrameCodec(255, 190), "unsigned"),
                         (FrameCodec(255, 190, Signer(bytes(range(32)), link_id=7)), "another key")):
        n = len(targets)
        for _ in range(3):
            u.send(codec.encode(cmd))
            listen(0.5)
        listen(1.0)
        assert len(targets) > n + 3, "the leader stopped reporting its target"
        assert all(x > 0 for _, x in targets), f"an {label} command moved the target: {targets[n:]}"
    assert drops.get("SIG_DROP", 0) >= 6, drops
    n = len(targets)
    u.send(FrameCodec(255, 190, Signer(key, link_id=7)).encode(cmd))
    listen(1.5)
    moved = [x for _, x in targets[n:]]
    assert moved and -5.0 <= moved[-1] <= -3.0, f"the signed command did not move the target: {moved}"
    u.proc.send_signal(signal.SIGINT)  # the checks are done: the rest of the flight adds nothing
    assert u.wait(60) == 128 + signal.SIGINT, u.stderr[-3000:]
    recs = json.loads((tmp_path / "run" / "endpoints.json").read_text())
    assert all(r["signing_key"] == str(key_file.resolve()) for r in recs)
    assert f"signing key {key_file.resolve()}" in u.stdout


def test_default_up_signs_with_a_fresh_run_key_and_no_signing_turns_it_off(up, tmp_path):
    u = up("--duration", "5", out=tmp_path / "a")
    assert u.wait() == 0, u.stderr[-2000:]
    key = tmp_path / "a" / "signing.key"
    assert key.exists() and (key.stat().st_mode & 0o777) == 0o600
    assert json.loads((tmp_path / "a" / "endpoints.json").read_text())[0]["signing_key"] == str(key.resolve())
    s = summary(tmp_path / "a")
    assert all(v["signing"]["accepted"] > 0 and v["signing"]["unsigned"] == 0
               for v in s["sitl"]["vehicles"].values())
    u2 = up("--duration", "5", "--no-signing", out=tmp_path / "b")
    assert u2.wait() == 0, u2.stderr[-2000:]
    assert not (tmp_path / "b" / "signing.key").exists()
    assert json.loads((tmp_path / "b" / "endpoints.json").read_text())[0]["signing_key"] is None


# ------------------------------------------------------------------ garbage everywhere

def test_garbage_into_every_endpoint_leaves_every_process_running_and_the_run_on_target(up, tmp_path):
    u = up("--duration", "120", out=tmp_path / "run")
    recs = u.endpoints()
    wait_sim_time(u, 1.0)
    targets = [("127.0.0.1", int(url.rsplit(":", 1)[1])) for r in recs for url in r["listens"]]
    targets.append(u.hub_addr)  # the hub's ground-station socket
    weights = {k: (0.02 if k == "oversized" else 1.0) for k in KINDS}
    stop = threading.Event()
    sent = [0]

    def attack():
        fz = Fuzzer(seed=99, weights=weights, oversize_bytes=20_000)
        socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(3)]
        try:
            while not stop.is_set():
                for k, addr in enumerate(targets):
                    try:
                        socks[k % 3].sendto(fz.next(), addr)
                        sent[0] += 1
                    except OSError:
                        pass
                time.sleep(0.004)
        finally:
            for s in socks:
                s.close()

    th = threading.Thread(target=attack, daemon=True)
    th.start()
    try:
        while u.proc.poll() is None:  # with --companion-exit stop any death ends the run with 1
            u.recv()
    finally:
        stop.set()
        th.join(5)
    assert u.wait() == 0, u.stderr[-3000:]
    out = tmp_path / "run"
    assert_paper_checkpoints(out)
    s = summary(out)
    assert sent[0] > 5000
    radio = s["sitl"]["radio"]
    assert sum(radio["frames_dropped"].values()) > 1000 and radio["peers_refused"] > 100
    for v in s["sitl"]["vehicles"].values():
        assert sum(v["drops"].values()) > 100 and v["failsafe_ticks"] == 0
    logs = "".join((out / f"companion-{i}.log").read_text() for i in (1, 2, 3))
    assert "Traceback" not in logs


# ------------------------------------------------------------------ killed companions

def _kill_companion(u: Up, sysid: int) -> int:
    pid = next(r["pid"] for r in u.endpoints() if r["sysid"] == sysid)
    os.kill(pid, signal.SIGKILL)
    return pid


def test_a_killed_follower_does_not_stop_the_run_and_the_others_keep_formation(up, tmp_path):
    u = up("--duration", "120", "--companion-exit", "continue", out=tmp_path / "run")
    wait_sim_time(u, 40.0)
    _kill_companion(u, 3)
    assert u.wait() == 0, u.stderr[-3000:]
    out = tmp_path / "run"
    assert "companion 3 (pid" in u.stderr and "going on without it" in u.stderr
    s = summary(out)
    v3 = s["sitl"]["vehicles"]["3"]
    assert v3["failsafe_ticks"] > 0 and v3["events"][0]["event"] == "lost"
    p = positions_at(out, 120.0)
    slots = np.array(s["slots"])
    rel = (p[0, :2] - p[1, :2]) - (slots[0, :2] - slots[1, :2])
    assert np.linalg.norm(rel) < 0.1, f"vehicles 1 and 2 off their relative slots by {rel}"
    assert p[2, 2] < 0.1  # vehicle 3 came down on the bridge's failsafe
    log1 = (out / "companion-1.log").read_text()
    assert "neighbour 3 lost" in log1


def test_a_killed_and_restarted_follower_rejoins_the_formation(up, tmp_path):
    u = up("--duration", "120", "--companion-exit", "restart", out=tmp_path / "run")
    wait_sim_time(u, 20.0)
    old = _kill_companion(u, 3)
    assert u.wait() == 0, u.stderr[-3000:]
    out = tmp_path / "run"
    assert "restarting it" in u.stderr and "companion 3 restarted" in u.stderr
    new = next(r["pid"] for r in json.loads((out / "endpoints.json").read_text()) if r["sysid"] == 3)
    assert new != old
    events = [e["event"] for e in summary(out)["sitl"]["vehicles"]["3"]["events"]]
    assert events[:2] == ["lost", "rejoined"], events
    p = positions_at(out, 120.0)
    assert np.all(np.abs(pairwise(p) - SIDE) < 0.1), pairwise(p)
    assert np.hypot(*(p[:, :2].mean(axis=0) - (10.0, 0.0))) < 0.1
    assert np.all(np.abs(p[:, 2] - 1.0) < 0.1)
    if batch_allowed():  # the restarted companion runs under the lockstep's policy too
        assert (out / "companion-3.log").read_text().count("; scheduling batch)") == 2


# ------------------------------------------------------------------ bursty loss

def test_formation_closes_with_30_percent_bursty_loss(up, tmp_path):
    # Gilbert-Elliott: P(bad) = 0.1 / (0.1 + 0.3) = 0.25, loss 0.25 * 1 + 0.75 * 0.0667 = 0.30
    u = up("--duration", "120", "--set", "radio.burst_p_good_to_bad=0.1", "--set", "radio.burst_p_bad_to_good=0.3",
           "--set", "radio.burst_loss_good=0.0667", "--set", "radio.burst_loss_bad=1.0", out=tmp_path / "run")
    assert u.wait() == 0, u.stderr[-3000:]
    out = tmp_path / "run"
    nodes = summary(out)["sitl"]["radio"]["nodes"]
    lost = sum(n["lost_burst"] for n in nodes.values())
    delivered = sum(n["delivered"] for n in nodes.values())
    assert 0.25 < lost / (lost + delivered) < 0.35, (lost, delivered)
    p = positions_at(out, 120.0)
    assert np.all(np.abs(pairwise(p) - SIDE) < 0.1), pairwise(p)
    assert np.hypot(*(p[:, :2].mean(axis=0) - (10.0, 0.0))) < 0.1
