"""Loopback hardware-in-the-loop: real companion processes over serial ports.

* ``sim-bridge up --vehicles 3 --scenario paper-cyclic --lockstep --serial --baud 57600
  --duration 120``: every FC link and radio link over a pseudo-terminal pair, the radio
  through emulated XBee modems at 57600 baud; the paper's checkpoints as over UDP, no
  process, descriptor or pseudo-terminal left (the launcher runs in this process, so
  /proc/self/fd is its own);
* a congested radio (802.15.4 at 25 kb/s): the modems' txbuf falls and the companions slow
  their broadcasts, saying so;
* a serial radio link that drops mid-run (``socket://`` through a relay that closes both
  sides and listens again a second later): both ends reconnect, messages flow again, the
  companion keeps running and the formation closes again.
"""

from __future__ import annotations

import ast
import json
import math
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from sim_bridge import cli, launcher
from sim_bridge.udp import pick_port_block
from procs import alive, open_fds, positions_at, reap  # noqa: E402

pytestmark = pytest.mark.sitl
HOST = "127.0.0.1"
SIDE = math.sqrt(3.0)
ROOT = Path(__file__).resolve().parents[1]




def pairwise(p: np.ndarray) -> list[float]:
    return [float(np.linalg.norm(p[i, :2] - p[j, :2])) for i, j in ((0, 1), (1, 2), (0, 2))]


def _ports(seed: int) -> tuple[int, int]:
    base = pick_port_block(HOST, seed + (os.getpid() % 150) * 40, range(1, 4))
    radio = pick_port_block(HOST, base + 10, range(0, 4), avoid={base + 1, base + 2, base + 3})
    return base, radio


def up_serial(out: Path, *extra: str, duration: float = 120.0):
    """``sim-bridge up --serial`` in this process; returns (exit status, wall s, fds before, after)."""
    base, radio = _ports(33000)
    argv = ["up", "--vehicles", "3", "--scenario", "paper-cyclic", "--lockstep", "--serial", "--baud", "57600",
            "--duration", repr(duration), "--out", str(out), "--base-port", str(base),
            "--radio-base-port", str(radio + 1), "--gcs-url", f"udpout:{HOST}:{radio}", *extra]
    args = cli.build_parser().parse_args(argv)
    before = open_fds()
    start = time.monotonic()
    try:
        rc = launcher.cmd_up(args)
    finally:
        wall = time.monotonic() - start
        ep = out / "endpoints.json"
        if ep.exists():  # never leave a process behind, whatever happened
            for rec in json.loads(ep.read_text()):
                if rec["pid"] and alive(rec["pid"]):
                    os.kill(rec["pid"], signal.SIGKILL)
    return rc, wall, before, open_fds()


def pty_paths(out: Path) -> set[str]:
    paths = set()
    for rec in json.loads((out / "endpoints.json").read_text()):
        for s in rec["sends_to"]:
            if s.startswith("/dev/pts/"):
                paths.add(s.split(",")[0])
    return paths


@pytest.mark.slow
@pytest.mark.lockstep
@pytest.mark.xdist_group("hil-paper-cyclic")  # one stack for the class (make test: --dist loadgroup)
class TestPaperCyclicOverSerial:
    """The acceptance command over pseudo-terminals, run once for the class."""

    @pytest.fixture(scope="class")
    def run(self, tmp_path_factory):
        out = tmp_path_factory.mktemp("hil-paper-cyclic")
        rc, wall, before, after = up_serial(out)
        return out, rc, wall, before, after

    def test_exits_0_and_leaves_no_process_descriptor_or_pty(self, run):
        out, rc, wall, before, after = run
        assert rc == 0, (out / "companion-1.log").read_text()[-2000:]
        recs = json.loads((out / "endpoints.json").read_text())
        assert sorted(r["sysid"] or 0 for r in recs) == [0, 1, 2, 3]
        assert not [r for r in recs if alive(r["pid"])], "a process outlived `sim-bridge up --serial`"
        assert after == before, f"descriptors left: {sorted(after - before)}"
        paths = pty_paths(out)
        assert len(paths) == 6
        assert not [p for p in paths if os.path.exists(p)], "a pseudo-terminal outlived the run"

    def test_a_clean_end_is_not_a_lost_link(self, run):
        """The bridge's exit at the end of the run does not hang up the companions' ports:
        the launcher holds the pty masters until it has stopped them."""
        out, rc, *_ = run
        assert rc == 0
        for i in (1, 2, 3):
            log = (out / f"companion-{i}.log").read_text()
            assert "stopping after" in log
            assert "link lost" not in log and "autopilot link silent" not in log, log[-2000:]

    def test_every_link_was_serial(self, run):
        out, *_ = run
        recs = json.loads((out / "endpoints.json").read_text())
        bridge = next(r for r in recs if r["role"] == "bridge")
        assert sum(a.startswith("--fc-link") for a in bridge["argv"]) == 3
        assert sum(a.startswith("--radio-link") for a in bridge["argv"]) == 3
        for r in recs:
            if r["role"] == "companion":
                assert r["sends_to"][0].endswith(",921600") and r["sends_to"][1].endswith(",57600")

    def test_radio_tlog_holds_whole_frames_of_every_vehicle(self, run):
        """The modems cut the streams into RF packets; the tlog gets them back as frames."""
        from pymavlink import mavutil

        out, *_ = run
        log = mavutil.mavlink_connection(str(out / "radio.tlog"))
        seen = set()
        while (m := log.recv_match()) is not None:
            seen.add((m.get_type(), m.get_srcSystem()))
        for i in (1, 2, 3):
            assert {("HEARTBEAT", i), ("LOCAL_POSITION_NED", i), ("ATTITUDE", i)} <= seen, sorted(seen)
        assert ("RADIO_STATUS", 51) in seen

    @pytest.mark.parametrize("t, cm_ref", [(60.0, (3.0, 0.0)), (120.0, (10.0, 0.0))])
    def test_centre_of_mass_and_triangle(self, run, t, cm_ref):
        out, rc, *_ = run
        assert rc == 0
        p = positions_at(out, t)
        cm = p[:, :2].mean(axis=0)
        assert np.hypot(*(cm - np.array(cm_ref))) < 0.05, f"CM {cm} at t={t}"
        assert np.all(np.abs(np.array(pairwise(p)) - SIDE) < 0.05), f"distances {pairwise(p)} at t={t}"

    def test_uart_rates_fit_the_baud_rates(self, run):
        out, rc, wall, *_ = run
        sitl = json.loads((out / "summary.json").read_text())["sitl"]
        radio_cap, fc_cap = 57600 / 10, 921600 / 10
        lines = []
        for i in ("1", "2", "3"):
            s = sitl["serial"][i]
            for link, cap in (("fc", fc_cap), ("radio", radio_cap)):
                up_bps, down_bps = s[link]["to_bridge_Bps"], s[link]["from_bridge_Bps"]
                assert 0 < up_bps < cap and 0 < down_bps < cap, (i, link, s[link])
                lines.append(f"vehicle {i} {link}: companion->bridge {up_bps:.0f} B/s, "
                             f"bridge->companion {down_bps:.0f} B/s ({max(up_bps, down_bps) / cap:.0%} of {cap:.0f})")
            modem = sitl["radio"]["nodes"][i]["modem"]
            assert modem["packets"] > 0 and modem["uart_out_bytes"] > 0
            assert modem["di_overflow"] == 0 and modem["do_overflow_packets"] == 0, modem
        print(f"\nlockstep paper-cyclic over ptys: 120 s simulated, bridge wall {sitl['wall_s']:.1f} s "
              f"({sitl['sim_speed']:.2f} x real time), `up` wall {wall:.1f} s\n  " + "\n  ".join(lines))
        assert wall < 120.0

    def test_companions_see_almost_no_mangled_radio_frame(self, run):
        """With the broadcast slots that --serial turns on, bursts do not interleave in a UART
        (without them each companion counts about 2,600 malformed frames in this run)."""
        out, *_ = run
        for i in (1, 2, 3):
            last = [ln for ln in (out / f"companion-{i}.log").read_text().splitlines() if "stopping after" in ln]
            assert last, f"companion {i} did not log its link counters"
            links = ast.literal_eval(last[-1].split("links ", 1)[1])
            assert sum(links["radio"].values()) <= 10, links


def test_a_congested_radio_slows_the_broadcasts(tmp_path):
    """802.15.4 at 25 kb/s: the packets wait in the modems' DI buffers, txbuf falls below 50 %
    and the companions stretch their broadcast interval, with a log line and a STATUSTEXT."""
    rc, wall, before, after = up_serial(tmp_path, "--set", "radio.bitrate_bps=25000", duration=20.0)
    assert rc == 0
    assert after == before
    logs = "".join((tmp_path / f"companion-{i}.log").read_text() for i in (1, 2, 3))
    assert "radio congested: txbuf" in logs
    assert "broadcast interval 100 -> 120 ms" in logs
    tlog_texts = _tlog_texts(tmp_path / "radio.tlog")
    assert any(t.startswith("radio congested") for t in tlog_texts), tlog_texts


def _tlog_texts(path: Path) -> list[str]:
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(path))
    out = []
    while (m := log.recv_match(type="STATUSTEXT")) is not None:
        out.append(m.text)
    return out


# ------------------------------------------------------------------ a link that drops

class Relay:
    """Joins two TCP clients (the companion's ``socket://`` radio and the hub's) byte for byte.
    :meth:`drop` closes both connections and stops listening for ``down_s``; both sides must
    reconnect. Watches vehicle 2's LOCAL_POSITION_NED for its time to drop at ``drop_at_ms``."""

    def __init__(self, drop_at_ms: int, down_s: float = 1.0):
        from pymavlink.dialects.v20 import common as mav

        self.ports = [self._free_port(), self._free_port()]
        self.listeners = [None, None]
        self.conns = [None, None]
        self.drop_at_ms, self.down_s = drop_at_ms, down_s
        self.dropped_wall = None
        self.restored_wall = None
        self.bytes_after = [0, 0]  # forwarded after the restore, from side 0 / side 1
        self._parser = mav.MAVLink(None)
        self._parser.robust_parsing = True
        self._stop = False
        self._listen()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    @staticmethod
    def _free_port() -> int:
        with socket.socket() as s:
            s.bind((HOST, 0))
            return s.getsockname()[1]

    def _listen(self):
        for k, port in enumerate(self.ports):
            s = socket.socket()
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((HOST, port))
            s.listen(1)
            self.listeners[k] = s

    def _close_all(self):
        for group in (self.conns, self.listeners):
            for k, s in enumerate(group):
                if s is not None:
                    s.close()
                group[k] = None

    def _loop(self):
        while not self._stop:
            if self.dropped_wall is not None and self.restored_wall is None:
                if time.monotonic() - self.dropped_wall >= self.down_s:
                    self._listen()
                    self.restored_wall = time.monotonic()
                else:
                    time.sleep(0.01)
                    continue
            rd = [s for s in self.listeners + self.conns if s is not None]
            r, _, _ = select.select(rd, [], [], 0.02)
            for s in r:
                if s in self.listeners:
                    k = self.listeners.index(s)
                    c, _ = s.accept()
                    if self.conns[k] is not None:
                        self.conns[k].close()
                    self.conns[k] = c
                    continue
                if s not in self.conns:
                    continue
                k = self.conns.index(s)
                try:
                    data = s.recv(65536)
                except OSError:
                    data = b""
                if not data:
                    s.close()
                    self.conns[k] = None
                    continue
                other = self.conns[1 - k]
                if other is not None:
                    try:
                        other.sendall(data)
                    except OSError:
                        pass
                if self.restored_wall is not None:
                    self.bytes_after[k] += len(data)
                if k == 0 and self.dropped_wall is None:
                    for m in self._parser.parse_buffer(data) or []:
                        if m.get_type() == "LOCAL_POSITION_NED" and m.time_boot_ms >= self.drop_at_ms:
                            self.dropped_wall = time.monotonic()
                            self._close_all()
                            break
                    if self.dropped_wall is not None:
                        break

    def close(self):
        self._stop = True
        self.thread.join(3)
        self._close_all()


@pytest.fixture
def procs():
    started = []
    yield started
    reap(started)


def test_a_serial_radio_link_that_drops_and_comes_back(tmp_path, procs):
    base, radio = _ports(35000)
    relay = Relay(drop_at_ms=12_000, down_s=1.0)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    common = ["--scenario", "paper-cyclic"]
    bridge_cmd = [sys.executable, "-m", "sim_bridge.cli", "serve", "--vehicles", "3", *common, "--lockstep",
                  "--duration", "60", "--out", str(tmp_path), "--base-port", str(base),
                  "--radio-base-port", str(radio + 1), "--gcs-url", f"udpout:{HOST}:{radio}",
                  "--radio-link", f"2=socket://{HOST}:{relay.ports[1]}"]
    companion = [sys.executable, "-c", "import sys; from companion.cli import main; sys.exit(main())"]
    try:
        bridge = subprocess.Popen(bridge_cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                  env=env, start_new_session=True)
        procs.append(bridge)
        comps = {}
        for i in (1, 2, 3):
            rd = f"socket://{HOST}:{relay.ports[0]}" if i == 2 else f"udpout:{HOST}:{radio + 1 + i}"
            log = open(tmp_path / f"companion-{i}.log", "wb")
            comps[i] = subprocess.Popen(companion + ["--sysid", str(i), "--autopilot", f"udpout:{HOST}:{base + i}",
                                                     "--radio", rd, *common], stdout=log, stderr=subprocess.STDOUT,
                                        env=env, start_new_session=True)
            log.close()
            procs.append(comps[i])
        out, _ = bridge.communicate(timeout=300)
        assert bridge.returncode == 0, out
        running = {i: p.poll() is None for i, p in comps.items()}
        for p in comps.values():
            p.send_signal(signal.SIGTERM)
        codes = {i: p.wait(15) for i, p in comps.items()}
    finally:
        relay.close()
    assert running == {1: True, 2: True, 3: True}, "a companion died when its radio link dropped"
    assert codes == {1: 0, 2: 0, 3: 0}
    assert relay.dropped_wall is not None and relay.restored_wall is not None, "the link was never dropped"
    assert min(relay.bytes_after) > 1000, f"messages did not flow again: {relay.bytes_after}"
    log2 = (tmp_path / "companion-2.log").read_text()
    assert "link lost" in log2 and "link recovered" in log2, log2[-2000:]
    sitl = json.loads((tmp_path / "summary.json").read_text())["sitl"]
    node2 = sitl["radio"]["nodes"]["2"]["serial"]
    assert node2["disconnects"] >= 1 and node2["reconnects"] >= 1, node2
    assert sitl["vehicles"]["2"]["failsafe_ticks"] == 0  # the FC link never dropped
    log1 = (tmp_path / "companion-1.log").read_text()
    assert "neighbour 2 lost" in log1 and "neighbour 2 restored" in log1
    p = positions_at(tmp_path, 60.0)
    assert np.hypot(*(p[:, :2].mean(axis=0) - np.array([3.0, 0.0]))) < 0.05
    assert np.all(np.abs(np.array(pairwise(p)) - SIDE) < 0.05), pairwise(p)


def test_serve_refuses_an_fc_baud_too_slow_for_the_control_rate(tmp_path):
    p = subprocess.run([sys.executable, "-m", "sim_bridge.cli", "serve", "--scenario", "paper-cyclic",
                        "--out", str(tmp_path), "--fc-link", "1=/dev/ttyUSB0", "--fc-baud", "57600"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    assert "--fc-baud 57600" in p.stderr and "use --fc-baud >= 93210" in p.stderr, p.stderr


def test_standalone_radio_with_a_serial_node_in_real_time(tmp_path, procs):
    """``sim-bridge radio --nodes 1,2 --radio-link 2=fd:N``: node 1 on UDP, node 2 on a pty
    behind an emulated XBee; frames cross both ways on the wall clock."""
    import tty

    from pymavlink.dialects.v20 import common as mav

    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    base, _ = _ports(37000)
    try:
        p = subprocess.Popen([sys.executable, "-m", "sim_bridge.cli", "radio", "--nodes", "1,2",
                              "--radio-base-port", str(base), "--gcs-url", "none", "--duration", "6",
                              "--radio-link", f"2=fd:{master}", "--baud", "57600", "--out", str(tmp_path)],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, pass_fds=[master],
                             start_new_session=True)
        procs.append(p)
        os.close(master)
        master = -1
        udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        udp.setblocking(False)
        enc1, enc2 = mav.MAVLink(None, srcSystem=1, srcComponent=191), mav.MAVLink(None, srcSystem=2, srcComponent=191)
        parser = mav.MAVLink(None)
        parser.robust_parsing = True
        got_on_pty, got_on_udp = set(), set()
        os.set_blocking(slave, False)
        end = time.monotonic() + 5.0
        while time.monotonic() < end and not ({"HEARTBEAT", "RADIO_STATUS"} <= got_on_pty and got_on_udp):
            udp.sendto(bytes(mav.MAVLink_heartbeat_message(2, 0, 0, 0, 4, 3).pack(enc1)), (HOST, base + 1))
            os.write(slave, bytes(mav.MAVLink_local_position_ned_message(1, 1.0, 2.0, -1.0, 0, 0, 0).pack(enc2)))
            time.sleep(0.1)
            try:
                data = os.read(slave, 4096)
            except BlockingIOError:
                data = b""
            got_on_pty |= {m.get_type() for m in parser.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"}
            try:
                while True:
                    got_on_udp |= {m.get_type() for m in mav.MAVLink(None).parse_buffer(udp.recv(4096)) or []}
            except BlockingIOError:
                pass
        out, _ = p.communicate(timeout=30)
        udp.close()
    finally:
        for fd in (master, slave):
            if fd >= 0:
                os.close(fd)
    assert p.returncode == 0, out
    assert "2@fd:" in out
    assert {"HEARTBEAT", "RADIO_STATUS"} <= got_on_pty, got_on_pty
    assert "LOCAL_POSITION_NED" in got_on_udp, got_on_udp
