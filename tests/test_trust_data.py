"""Nothing lost: a tlog survives a SIGKILL of its writer losing at most about 1 s (a plain
TlogWriter and the radio hub's radio.tlog), trajectory.csv survives a SIGKILL of the bridge,
and a full disk (/dev/full) gives one clear warning while the flight goes on."""

from __future__ import annotations

import json
import os
import shlex
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from companion import messages
from mavio.codec import FrameCodec
from mavio.tlog import TlogWriter, read_tlog
from sim_bridge.output import TRAJECTORY_COLUMNS, TrajectoryStream
from sim_bridge.radio import RadioConfig
from sim_bridge.serve import open_radio_hub
from sim_bridge.udp import pick_port_block
from procs import alive, wait_for_flight  # noqa: E402

pytestmark = pytest.mark.timing  # writers killed mid-run, losses bounded in seconds: run alone
HOST = "127.0.0.1"
ROOT = Path(__file__).resolve().parents[1]
FAKE = Path(__file__).with_name("sitl_fakes.py")


def frame(k=0):
    return FrameCodec(1, 191).encode(messages.heartbeat(True, 2, True, 4))




def last_stamp(path: Path) -> float:
    stamps = [t for t, _ in read_tlog(path)]
    assert stamps, f"{path} is empty"
    return max(stamps)


def test_a_killed_tlog_writer_loses_at_most_about_one_second(tmp_path):
    path = tmp_path / "w.tlog"
    code = textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {str(ROOT)!r})
        from mavio.tlog import TlogWriter
        from mavio.codec import FrameCodec
        from companion import messages
        w = TlogWriter({str(path)!r}, flush_s=1.0)
        f = FrameCodec(1, 191)
        print("ready", flush=True)
        while True:
            w.write(f.encode(messages.heartbeat(True, 2, True, 4)))
            time.sleep(0.005)
    """)
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "ready"
        time.sleep(3.3)
        killed_at = time.time()
        p.send_signal(signal.SIGKILL)
        p.wait(10)
    finally:
        if p.poll() is None:
            p.kill()
    lost = killed_at - last_stamp(path)
    assert 0 <= lost < 1.3, f"lost {lost:.2f} s of records"


def test_the_radio_hub_tlog_survives_a_sigkill_of_sim_bridge_radio(tmp_path):
    base = pick_port_block(HOST, 34000 + (os.getpid() % 200) * 20, range(0, 3))
    p = subprocess.Popen([sys.executable, "-m", "sim_bridge.cli", "radio", "--nodes", "1,2", "--radio-base-port",
                          str(base), "--gcs-url", "none", "--out", str(tmp_path)],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        assert "sim-bridge radio: nodes" in p.stdout.readline()
        codec = FrameCodec(1, 191)
        end = time.monotonic() + 3.5
        while time.monotonic() < end:
            s.sendto(codec.encode(messages.heartbeat(True, 2, True, 4)), (HOST, base + 1))
            time.sleep(0.01)
        killed_at = time.time()
        p.send_signal(signal.SIGKILL)
        p.wait(10)
    finally:
        s.close()
        if p.poll() is None:
            p.kill()
    lost = killed_at - last_stamp(tmp_path / "radio.tlog")
    assert 0 <= lost < 1.3, f"radio.tlog lost {lost:.2f} s"


def test_a_full_disk_warns_once_and_writing_goes_on_without_raising():
    warnings = []
    w = TlogWriter("/dev/full", flush_s=0.0, on_error=warnings.append)
    for k in range(5000):
        w.write(frame(k))
    w.close()
    assert w.errors > 0 and len(warnings) == 1
    assert "No space left on device" in warnings[0] and "the flight goes on" in warnings[0]
    t_warn = []
    stream = TrajectoryStream(Path("/dev/full"), flush_s=0.0, on_error=t_warn.append)
    for k in range(100):
        stream(k * 0.01, np.zeros((3, 12)))
    stream.close()
    assert len(t_warn) == 1 and "No space left on device" in t_warn[0] and stream.lost_rows == 300


def test_the_hub_tells_every_node_when_radio_tlog_cannot_be_written(tmp_path):
    base = pick_port_block(HOST, 35000 + (os.getpid() % 200) * 20, range(0, 3))
    logged = []
    hub = open_radio_hub((1, 2), HOST, base, None, RadioConfig(), 1, tmp_path / "radio.tlog", log=logged.append)
    hub.tlog._fh.close()
    hub.tlog._fh = open("/dev/full", "ab", buffering=0)  # the disk is now full
    socks = {}
    try:
        for i in (1, 2):
            socks[i] = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socks[i].bind((HOST, 0))
            socks[i].settimeout(0.5)
        t = 0.0
        for k in range(50):
            for i in (1, 2):
                socks[i].sendto(FrameCodec(i, 191).encode(messages.heartbeat(True, 2, True, 4)), (HOST, base + i))
            time.sleep(0.002)
            hub.read()
            hub.submit(t)
            hub.deliver(t)
            t += 0.02
        got = []
        socks[2].setblocking(False)
        while True:
            try:
                got.append(socks[2].recv(65535))
            except BlockingIOError:
                break
        msgs = FrameCodec(2, 191).decode(b"".join(got))
        texts = [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
        assert texts and "No space left" in texts[0] and texts[0].startswith("radio.tlog")
        assert any(m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1 for m in msgs)  # the radio goes on
        assert len(logged) == 1 and "No space left on device" in logged[0]
        assert hub.counters.warnings == 1
    finally:
        for s in socks.values():
            s.close()
        hub.close()


@pytest.mark.sitl
def test_trajectory_csv_survives_a_sigkill_of_the_bridge(tmp_path):
    base = pick_port_block(HOST, 36000 + (os.getpid() % 200) * 40, range(1, 4))
    radio = pick_port_block(HOST, base + 10, range(0, 4), avoid={base + 1, base + 2, base + 3})
    cmd = [sys.executable, "-m", "sim_bridge.cli", "up", "--vehicles", "3", "--scenario", "paper-cyclic",
           "--realtime", "--duration", "600", "--out", str(tmp_path), "--base-port", str(base),
           "--radio-base-port", str(radio + 1), "--gcs-url", f"udpout:{HOST}:{radio}",
           "--companion-command", shlex.join([sys.executable, str(FAKE)])]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    recs = []
    try:
        ep = tmp_path / "endpoints.json"
        end = time.monotonic() + 30
        while not ep.exists():
            assert time.monotonic() < end
            time.sleep(0.05)
        recs = json.loads(ep.read_text())
        wait_for_flight(tmp_path, 3.0)  # and so more than 2 s of trajectory written
        bridge = recs[0]["pid"]
        os.kill(bridge, signal.SIGKILL)
        killed_at = time.time()
        p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(10)
        for r in recs:
            if alive(r["pid"]):
                os.kill(r["pid"], signal.SIGKILL)
    assert p.returncode == 1
    lines = (tmp_path / "trajectory.csv").read_text().splitlines()
    assert lines[0] == ",".join(TRAJECTORY_COLUMNS)
    rows = np.array([[float(x) for x in ln.split(",")] for ln in lines[1:]])
    assert rows.shape[1] == len(TRAJECTORY_COLUMNS)  # whole rows only
    t_last = rows[:, 0].max()
    assert t_last > 2.0, f"only {t_last} s of trajectory before the kill"
    assert np.all(np.bincount(rows[:, 1].astype(int))[1:] == len(np.unique(rows[:, 0])))  # whole samples
    # rows reach the file every second: the last write is at most about 1 s before the kill
    assert killed_at - (tmp_path / "trajectory.csv").stat().st_mtime < 1.3
    assert not (tmp_path / "summary.json").exists()
