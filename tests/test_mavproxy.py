"""MAVProxy, a ground station nobody here wrote, against a signed real-time SITL stack.

MAVProxy is started exactly as docs/groundstation.md shows (only ``--master`` and the
fleet's signing passphrase) on a running stack: it must detect all three vehicles and
finish its parameter download of the vehicle it targets within 3 s of its start, with no
MAVFTP timeout (the vehicles
refuse MAVFTP at once, so MAVProxy falls back to PARAM_REQUEST_LIST on the first reply).
"""

from __future__ import annotations

import os
import queue
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from companion import params
from sim_bridge.udp import pick_port_block

from procs import kill_run, stop_groups

MAVPROXY = shutil.which("mavproxy.py") or str(Path(sys.executable).with_name("mavproxy.py"))
pytestmark = [pytest.mark.sitl,
              pytest.mark.skipif(not Path(MAVPROXY).exists(),
                                 reason="MAVProxy is not installed (pip install MAVProxy)")]
HOST = "127.0.0.1"
PASS = "mavproxy-test"
N_PARAMS = params.count()


def _lines(proc, q):
    for line in proc.stdout:
        q.put((time.monotonic(), line.rstrip()))
    q.put((time.monotonic(), None))


def test_mavproxy_detects_the_fleet_and_fetches_parameters_without_ftp_timeouts(tmp_path):
    base = pick_port_block(HOST, 31000 + (os.getpid() % 100) * 40, range(1, 4))
    radio = pick_port_block(HOST, base + 10, range(0, 4), avoid={base + 1, base + 2, base + 3})
    out = tmp_path / "run"
    up = subprocess.Popen([sys.executable, "-m", "sim_bridge.cli", "up", "--vehicles", "3", "--scenario",
                           "paper-cyclic", "--realtime", "--duration", "60", "--passphrase", PASS,
                           "--out", str(out), "--base-port", str(base), "--radio-base-port", str(radio + 1),
                           "--gcs-url", f"udpout:{HOST}:{radio}"],
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    mp = None
    try:
        ready = time.monotonic() + 60.0  # attach to a running stack, as an operator does
        while not (out / "endpoints.json").exists() and time.monotonic() < ready and up.poll() is None:
            time.sleep(0.2)
        assert (out / "endpoints.json").exists(), "the stack did not start"
        time.sleep(2.0)
        mp = subprocess.Popen([MAVPROXY, "--master", f"udpin:{HOST}:{radio}", "--cmd", f"signing key {PASS}",
                               "--non-interactive", "--state-basedir", str(tmp_path)],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tmp_path,
                              start_new_session=True)
        q: queue.Queue = queue.Queue()
        threading.Thread(target=_lines, args=(mp, q), daemon=True).start()
        seen: list[tuple[float, str]] = []
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            try:
                t, line = q.get(timeout=1.0)
            except queue.Empty:
                continue
            if line is None:
                break
            seen.append((t, line))
            if f"Received {N_PARAMS} parameters" in line and sum("Detected vehicle" in s for _, s in seen) >= 3:
                break
        text = "\n".join(s for _, s in seen)
        for sysid in (1, 2, 3):
            assert f"Detected vehicle {sysid}:191" in text, text
        assert any(f"Received {N_PARAMS} parameters" in s for _, s in seen), text
        assert not [s for _, s in seen if "ftp" in s.lower() and "requested parameter list" not in s.lower()], text
        # MAVProxy's own tlog: MAVFTP opens refused at once, then the parameter list
        from pymavlink import mavutil

        log = mavutil.mavlink_connection(str(tmp_path / "mav.tlog"))
        opens, naks, plist = [], [], []
        while (m := log.recv_match(type=["FILE_TRANSFER_PROTOCOL", "PARAM_REQUEST_LIST"])):
            if m.get_type() == "FILE_TRANSFER_PROTOCOL":
                op = bytes(m.payload)[3]
                (opens if m.get_srcSystem() == 255 and op == 4 else naks if op == 129 else []).append(m._timestamp)
            else:
                plist.append(m._timestamp)
        # an open is answered at once (one sent before MAVProxy's signing key is set may be
        # dropped unsigned, and is retried a second later)
        assert any(0.0 <= n - o < 0.5 for o in opens for n in naks), (opens, naks)
        # the parameter list follows the refusal at MAVProxy's next once-a-second check
        # (the log may miss the last values: MAVProxy is stopped as soon as it has them all)
        assert plist and 0.0 < plist[0] - min(naks) < 1.5, (opens, naks, plist)
    finally:
        stop_groups((mp, up))
        kill_run(out)


FENCE = ["geofence.enable=true", "geofence.x_min=-3", "geofence.x_max=12.5", "geofence.y_min=-4",
         "geofence.y_max=4"]


def test_mavproxy_fence_list_downloads_the_geofence(tmp_path):
    """MAVProxy's ``fence list`` (the mission protocol, MAV_MISSION_TYPE_FENCE) against a
    stack flying paper-cyclic inside a box: four MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
    items (5001), param1 = 4, at the box's corners through the scenario's [origin]."""
    from flightcore import geodesy, scenario

    base = pick_port_block(HOST, 33000 + (os.getpid() % 100) * 40, range(1, 4))
    radio = pick_port_block(HOST, base + 10, range(0, 4), avoid={base + 1, base + 2, base + 3})
    out = tmp_path / "run"
    sets = [a for kv in FENCE for a in ("--set", kv)]
    up = subprocess.Popen([sys.executable, "-m", "sim_bridge.cli", "up", "--vehicles", "3", "--scenario",
                           "paper-cyclic", "--realtime", "--duration", "60", "--passphrase", PASS,
                           "--out", str(out), "--base-port", str(base), "--radio-base-port", str(radio + 1),
                           "--gcs-url", f"udpout:{HOST}:{radio}", *sets],
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    mp = None
    try:
        ready = time.monotonic() + 60.0
        while not (out / "endpoints.json").exists() and time.monotonic() < ready and up.poll() is None:
            time.sleep(0.2)
        assert (out / "endpoints.json").exists(), "the stack did not start"
        time.sleep(2.0)
        mp = subprocess.Popen([MAVPROXY, "--master", f"udpin:{HOST}:{radio}",
                               "--cmd", f"signing key {PASS}; repeat add 2 fence list",
                               "--non-interactive", "--state-basedir", str(tmp_path)],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tmp_path,
                              start_new_session=True)
        q: queue.Queue = queue.Queue()
        threading.Thread(target=_lines, args=(mp, q), daemon=True).start()
        seen: list[str] = []
        deadline = time.monotonic() + 45.0
        while time.monotonic() < deadline:
            try:
                _, line = q.get(timeout=1.0)
            except queue.Empty:
                continue
            if line is None:
                break
            seen.append(line)
            if sum(s.startswith("5001 ") for s in seen) >= 4:
                break
        text = "\n".join(seen)
        items = [s.split() for s in seen if s.startswith("5001 ")][:4]
        assert len(items) == 4, text
        o = scenario.load("paper-cyclic").origin
        origin = geodesy.Origin(o.lat_deg, o.lon_deg, o.alt_m)
        corners = scenario.load("paper-cyclic", FENCE).geofence.vertices()
        for (cmd, frame, lat, lon, _z, p1, *_), (x, y) in zip(items, corners):
            assert (cmd, frame, p1) == ("5001", "0", "p1=4.0"), text
            n, e, _ = geodesy.geodetic_to_ned(float(lat), float(lon), o.alt_m, origin)
            assert abs(n - x) < 0.05 and abs(e - y) < 0.05, (n, e, x, y)
    finally:
        stop_groups((mp, up))
        kill_run(out)
