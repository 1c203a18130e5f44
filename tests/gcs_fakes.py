"""A fake `sim-bridge up` for the ground-station tests: N vehicles over loopback UDP.

Run as a script with the flags `sim-bridge up` takes (``--vehicles --scenario --lockstep|
--realtime --duration --out --gcs-url --set``); it writes ``OUT/endpoints.json`` with its
own pid, sends every vehicle's radio broadcasts (docs/protocol.md) to the ground station
with ``--gcs-url udpout:HOST:PORT`` and answers on the same socket:

* heading: vehicle i's yaw obeys psi'' = -2 psi' - (psi - psi_ref) (the companion's
  a3 = 2, a4 = 1); the leader's psi_ref comes from SET_POSITION_TARGET_LOCAL_NED yaw and
  the MANUAL_CONTROL yaw stick (0.5 rad/s at full stick), every follower's is the leader's
  yaw (law (39) with one neighbour);
* COMMAND_LONG -> COMMAND_ACK ACCEPTED (arm / disarm / take-off / land change the mode);
* PARAM_SET -> PARAM_VALUE echo; TOPO_KIND = 2 (complete) is refused with a STATUSTEXT;
* PARAM_REQUEST_READ -> PARAM_VALUE.

With ``--key FILE`` it signs every frame (MAVLink 2 signing, mavio.signing) and drops the
ground station's frames that are not signed with that key (counted; printed at the end).

Simulated time runs ``--speed`` times faster than the wall clock (default: 20 in
lockstep, 1 in real time), so a 100 s experiment takes 5 s.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import sys
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mav  # noqa: E402

DT = 0.01
BCAST_PERIOD_S = 0.1
STICK_RATE = 0.5


class FakeFleet:
    def __init__(self, n: int, gcs: tuple[str, int], key: bytes | None = None):
        self.n = n
        self.gcs = gcs
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.enc = {i: mav.MAVLink(None, srcSystem=i, srcComponent=191) for i in range(1, n + 1)}
        self.radio = mav.MAVLink(None, srcSystem=51, srcComponent=68)
        self.dec = mav.MAVLink(None)
        self.dec.robust_parsing = True
        self.signers = []
        if key is not None:
            from mavio.signing import Signer

            for k, enc in enumerate(list(self.enc.values()) + [self.dec], start=1):
                s = Signer(key, link_id=k)
                s.attach(enc)
                self.signers.append(s)
        self.dropped = 0
        self.yaw = [0.0] * n
        self.rate = [0.0] * n
        self.ref = 0.0
        self.stick = 0.0
        self.stick_t = -1e9
        self.mode = [2] * n
        self.armed = [True] * n
        self.params = {i: {"FORM_SHAPE": 0.0, "FORM_RADIUS": 1.0, "FORM_SPACING": 1.0, "TOPO_KIND": 1.0,
                           "TOPO_NORM": 0.0, "CONS_GAIN": 1.0, "YAW_STICK_RATE": STICK_RATE, "LEADER_SYSID": 1.0}
                       for i in range(1, n + 1)}
        self.t = 0.0

    def send(self, sysid: int, msg) -> None:
        enc = self.radio if sysid == 51 else self.enc[sysid]
        if self.signers:
            enc.signing.timestamp = max(enc.signing.timestamp, self.signers[0].now())
        frame = msg.pack(enc)
        enc.seq = (enc.seq + 1) % 256
        try:
            self.sock.sendto(frame, self.gcs)
        except OSError:
            pass

    def step(self) -> None:
        t = self.t
        if t - self.stick_t > 1.0:
            self.stick = 0.0
        self.ref += self.stick * STICK_RATE * DT
        for i in range(self.n):
            target = self.ref if i == 0 else self.yaw[0]
            acc = -2.0 * self.rate[i] - (self.yaw[i] - target)
            self.rate[i] += acc * DT
            self.yaw[i] += self.rate[i] * DT
        self.t += DT

    def broadcast(self, full: bool) -> None:
        ms = int(round(self.t * 1000))
        for i in range(1, self.n + 1):
            a = 2 * math.pi * (i - 1) / self.n
            x, y = math.cos(a), -math.sin(a)
            self.send(i, mav.MAVLink_local_position_ned_message(ms, x, y, -1.0, 0, 0, 0))
            self.send(i, mav.MAVLink_attitude_message(ms, 0.0, 0.0, self.yaw[i - 1], 0, 0, self.rate[i - 1]))
            if full:
                armed = mav.MAV_MODE_FLAG_SAFETY_ARMED if self.armed[i - 1] else 0
                base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | armed
                self.send(i, mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_GENERIC, base,
                                                           self.mode[i - 1], mav.MAV_STATE_ACTIVE, 3))
                yaw_t = self.ref if i == 1 else self.yaw[0]
                self.send(i, mav.MAVLink_position_target_local_ned_message(
                    ms, mav.MAV_FRAME_LOCAL_NED, 2552, x, y, -1.0, 0, 0, 0, 0, 0, 0, yaw_t, 0))
        if full:
            self.send(51, mav.MAVLink_radio_status_message(254, 254, 100, 0, 0, 0, 0))

    def handle(self) -> None:
        while True:
            try:
                data = self.sock.recv(65535)
            except (BlockingIOError, OSError):
                return
            for m in self.dec.parse_buffer(data) or []:
                if m.get_type() == "BAD_DATA":
                    self.dropped += 1
                else:
                    self._on(m)

    def _on(self, m) -> None:
        kind = m.get_type()
        if kind == "SET_POSITION_TARGET_LOCAL_NED" and m.target_system == 1:
            if not m.type_mask & mav.POSITION_TARGET_TYPEMASK_YAW_IGNORE:
                self.ref = m.yaw
        elif kind == "MANUAL_CONTROL" and m.target == 1:
            self.stick, self.stick_t = m.r / 1000.0, self.t
        elif kind == "COMMAND_LONG" and 1 <= m.target_system <= self.n:
            i = m.target_system
            if m.command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
                self.armed[i - 1] = m.param1 == 1.0
                self.mode[i - 1] = 1 if self.armed[i - 1] else 0
            elif m.command == mav.MAV_CMD_NAV_TAKEOFF:
                self.mode[i - 1] = 2
            elif m.command == mav.MAV_CMD_NAV_LAND:
                self.mode[i - 1] = 3
            self.send(i, mav.MAVLink_command_ack_message(m.command, mav.MAV_RESULT_ACCEPTED, 0, 0, 255, 190))
        elif kind in ("PARAM_SET", "PARAM_REQUEST_READ") and 1 <= m.target_system <= self.n:
            i = m.target_system
            name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
            name = name.rstrip("\x00")
            p = self.params[i]
            if name not in p:
                return
            if kind == "PARAM_SET":
                if name == "TOPO_KIND" and m.param_value == 2.0:
                    self.send(i, mav.MAVLink_statustext_message(
                        mav.MAV_SEVERITY_WARNING, b"TOPO_KIND refused: complete is unstable here", 0, 0))
                else:
                    p[name] = m.param_value
            idx = list(p).index(name)
            self.send(i, mav.MAVLink_param_value_message(name.encode(), p[name], mav.MAV_PARAM_TYPE_REAL32,
                                                         len(p), idx))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--vehicles", type=int, default=2)
    ap.add_argument("--scenario")
    ap.add_argument("--lockstep", dest="lockstep", action="store_true", default=True)
    ap.add_argument("--realtime", dest="lockstep", action="store_false")
    ap.add_argument("--duration", type=float, default=100.0)
    ap.add_argument("--out", required=True)
    ap.add_argument("--gcs-url", required=True)
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--speed", type=float)
    ap.add_argument("--key")
    ap.add_argument("--no-signing", action="store_true")
    ap.add_argument("--gcs-lockstep", action="store_true")  # accepted; the fake sends no TIMESYNC
    a = ap.parse_args(argv)
    _, host, port = a.gcs_url.split(":")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "endpoints.json").write_text(json.dumps([{"role": "fake", "sysid": None, "pid": os.getpid()}]))
    speed = a.speed or (20.0 if a.lockstep else 1.0)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    key = None
    if a.key:
        from mavio.signing import load_key

        key = load_key(a.key)
    fleet = FakeFleet(a.vehicles, (host, int(port)), key)
    print(f"fake sim-bridge up: {a.vehicles} vehicles, x{speed:g}, GCS {a.gcs_url}", flush=True)
    start = time.monotonic()
    next_bcast = 0.0
    steps_per_bcast = int(round(BCAST_PERIOD_S / DT))
    k = 0
    while fleet.t < a.duration - 1e-9 and not stop:
        fleet.handle()
        if k % steps_per_bcast == 0:
            fleet.broadcast(full=k % (10 * steps_per_bcast) == 0)
            next_bcast = start + (fleet.t + BCAST_PERIOD_S) / speed
            delay = next_bcast - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        fleet.step()
        k += 1
    fleet.broadcast(full=True)
    print(f"fake sim-bridge up: done at t={fleet.t:.2f} s; signed {key is not None}; "
          f"GCS frames dropped {fleet.dropped}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
