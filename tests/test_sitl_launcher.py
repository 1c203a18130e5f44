"""``sim-bridge up`` with fake companions: endpoints.json, busy ports, teardown on the end of
the run, on a crashed child and on Ctrl-C, with no process left behind."""

from __future__ import annotations

import json
import os
import shlex
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sim_bridge.udp import pick_port_block
from procs import alive, batch_allowed, kill_run, needs_cpu_latency, reap, under_policy, wait_for_flight  # noqa: E402

pytestmark = pytest.mark.sitl
FAKE = Path(__file__).with_name("sitl_fakes.py")
HOST = "127.0.0.1"




@pytest.fixture
def launched():
    """Start ``sim-bridge up``; afterwards kill it and every pid of its endpoints.json."""
    started = []

    def start(out: Path, *args, fake: str = "", base: int | None = None):
        base = base or pick_port_block(HOST, 25000 + (os.getpid() % 200) * 40, range(1, 4))
        radio = pick_port_block(HOST, base + 10, range(0, 4), avoid={base + 1, base + 2, base + 3})
        cmd = [sys.executable, "-m", "sim_bridge.cli", "up", "--vehicles", "3", "--scenario", "paper-cyclic",
               "--out", str(out), "--base-port", str(base), "--radio-base-port", str(radio + 1),
               "--gcs-url", f"udpout:{HOST}:{radio}",
               "--companion-command", shlex.join([sys.executable, str(FAKE), *shlex.split(fake)]), *args]
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        started.append((p, out))
        return p

    yield start
    for p, out in started:
        reap([p])
        kill_run(out)


def wait_for(path: Path, timeout_s: float = 20.0) -> None:
    end = time.monotonic() + timeout_s
    while not path.exists():
        assert time.monotonic() < end, f"{path} did not appear within {timeout_s} s"
        time.sleep(0.05)


def endpoints(out: Path) -> list[dict]:
    return json.loads((out / "endpoints.json").read_text())


def test_up_runs_to_the_end_and_leaves_nothing_behind(tmp_path, launched):
    base = pick_port_block(HOST, 26000 + (os.getpid() % 200) * 40, range(1, 4))
    squat = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    squat.bind((HOST, base + 2))  # the default block is busy: up must move
    try:
        p = launched(tmp_path, "--lockstep", "--duration", "3", base=base)
        out, err = p.communicate(timeout=120)
    finally:
        squat.close()
    assert p.returncode == 0, err
    assert "mavproxy.py --master udpin:" in out
    recs = endpoints(tmp_path)
    assert [(r["role"], r["sysid"]) for r in recs] == [("bridge", None), ("companion", 1), ("companion", 2),
                                                      ("companion", 3)]
    bridge = recs[0]
    fc_ports = [int(u.rsplit(":", 1)[1]) for u in bridge["listens"][:3]]
    assert base + 2 not in fc_ports and fc_ports == [fc_ports[0] + k for k in range(3)]
    for r in recs[1:]:
        assert f"udpout:{HOST}:{fc_ports[r['sysid'] - 1]}" in r["sends_to"]
        assert "--sysid" in r["argv"] and str(r["sysid"]) in r["command"]
    assert not [r["pid"] for r in recs if alive(r["pid"])]
    assert (tmp_path / "trajectory.csv").read_text().startswith("t,vehicle,x,y,z,roll,pitch,yaw,vx,vy,vz\n")
    assert (tmp_path / "radio.tlog").stat().st_size > 0


def test_a_crashed_companion_tears_everything_down(tmp_path, launched):
    p = launched(tmp_path, "--lockstep", "--duration", "600", fake="--crash-sysid 2 --crash-after 2")
    out, err = p.communicate(timeout=120)
    assert p.returncode == 1
    assert "companion 2 (pid" in err and "exited with status 3" in err
    assert "crashing on purpose" in err  # the tail of its log
    assert not [r["pid"] for r in endpoints(tmp_path) if alive(r["pid"])]
    sitl = json.loads((tmp_path / "summary.json").read_text())["sitl"]
    assert sitl["stop"] == "signal" and sitl["stopped_by"].startswith("companion 2 (pid")
    assert sitl["stopped_by"].endswith("exited with status 3")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_the_bridge_first_then_the_rest(tmp_path, launched, sig):
    p = launched(tmp_path, "--realtime", "--duration", "600")
    wait_for(tmp_path / "endpoints.json")
    wait_for_flight(tmp_path, 1.0)
    p.send_signal(sig)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 128 + sig, err
    assert not [r["pid"] for r in endpoints(tmp_path) if alive(r["pid"])]
    summary = json.loads((tmp_path / "summary.json").read_text())  # the bridge wrote its files
    assert summary["sitl"]["stop"] == "signal" and summary["duration"] > 0.5
    assert summary["sitl"]["stopped_by"] == f"{signal.Signals(sig).name} to sim-bridge up"


@pytest.mark.parametrize("mode, sched, want", [("--lockstep", [], "batch"), ("--realtime", [], "normal"),
                                               ("--lockstep", ["--sched", "normal"], "normal")])
def test_every_process_runs_under_the_policy_of_its_mode_or_of_sched(tmp_path, launched, mode, sched, want):
    """Started from a parent under the other policy: the policy is set, not inherited."""
    if not batch_allowed():
        pytest.skip("this host allows no SCHED_BATCH")
    with under_policy("normal" if want == "batch" else "batch"):
        p = launched(tmp_path, mode, "--duration", "1", *sched)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 0, err
    assert json.loads((tmp_path / "summary.json").read_text())["sitl"]["scheduling"] == want
    assert ("every process under SCHED_BATCH" in err) is (want == "batch")


@needs_cpu_latency
def test_a_run_holds_the_cpu_latency_asked_for_and_records_it(tmp_path, launched):
    p = launched(tmp_path, "--lockstep", "--duration", "1", "--cpu-latency", "0")
    out, err = p.communicate(timeout=120)
    assert p.returncode == 0, err
    assert "holding a CPU wake-up latency request of 0 us for the run" in err
    assert json.loads((tmp_path / "summary.json").read_text())["sitl"]["cpu_latency_us"] == 0
    p = launched(tmp_path / "none", "--lockstep", "--duration", "1")
    _, err = p.communicate(timeout=120)
    assert p.returncode == 0, err
    assert "CPU wake-up latency" not in err
    assert json.loads((tmp_path / "none" / "summary.json").read_text())["sitl"]["cpu_latency_us"] is None
