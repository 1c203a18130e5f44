"""Stand-ins for a companion process in the SITL tests: pymavlink over loopback UDP.

:class:`FakeCompanion` speaks the flight-controller side of docs/protocol.md for one
vehicle (HEARTBEAT, states in, HIL_ACTUATOR_CONTROLS out) under the test's control.
Run as a script it takes the companion's flags (``--sysid --autopilot --radio --scenario
--set``) and hovers every vehicle at 1 m, broadcasting its position on the radio; with
``--crash-sysid N --crash-after S`` companion N exits 3 after S seconds (launcher tests);
``--key FILE`` signs its frames (MAVLink 2 signing, as the launcher passes by default).
:class:`QuietLink` stands in for a companion's link where a test drives the companion
in-process: it records what is sent and has nothing to read.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

COMPANION_COMPID = 191


class QuietLink:
    """A link stand-in with counters, an optional signer and nothing to read."""

    def __init__(self, signer=None):
        from mavio.link import LinkCounters

        self.counters = LinkCounters()
        self.signer = signer
        self.sent = []

    def send(self, msg):
        self.sent.append(msg)

    def recv(self, timeout_s=0.0):
        return None

    def pending(self):
        return False

    def fileno(self):
        raise OSError("no descriptor")


class FakeCompanion:
    """One vehicle's companion: ``udpout`` to the bridge's FC port as (sysid, 191)."""

    def __init__(self, sysid: int, fc_port: int, radio_port: int | None = None, key: bytes | None = None):
        self.sysid = sysid
        self.fc = mavutil.mavlink_connection(f"udpout:127.0.0.1:{fc_port}", source_system=sysid,
                                             source_component=COMPANION_COMPID, dialect="common")
        self.radio = None
        if radio_port is not None:
            self.radio = mavutil.mavlink_connection(f"udpout:127.0.0.1:{radio_port}", source_system=sysid,
                                                    source_component=COMPANION_COMPID, dialect="common")
        if key is not None:
            from mavio.signing import Signer

            for k, conn in enumerate((self.fc, self.radio)):
                if conn is not None:
                    Signer(key, link_id=k).attach(conn.mav)
        self._att = {}
        self.states = []  # (time_boot_ms, ATTITUDE, LOCAL_POSITION_NED)
        self.other = []

    def heartbeat(self) -> None:
        self.fc.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                   mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavutil.mavlink.MAV_STATE_ACTIVE)
        if self.radio is not None:
            self.radio.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_QUADROTOR,
                                          mavutil.mavlink.MAV_AUTOPILOT_GENERIC, 0, 0,
                                          mavutil.mavlink.MAV_STATE_ACTIVE)

    def poll(self) -> list:
        """Complete states (ATTITUDE + LOCAL_POSITION_NED of one time_boot_ms) received now."""
        out = []
        while (m := self.fc.recv_match(blocking=False)) is not None:
            kind = m.get_type()
            if kind == "ATTITUDE":
                self._att[m.time_boot_ms] = m
            elif kind == "LOCAL_POSITION_NED":
                att = self._att.pop(m.time_boot_ms, None)
                if att is not None:
                    out.append((m.time_boot_ms, att, m))
            else:
                self.other.append(m)
        self.states.extend(out)
        return out

    def wait_state(self, timeout_s: float = 5.0):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            got = self.poll()
            if got:
                return got[0]
            time.sleep(0.0005)
        return None

    def answer(self, time_boot_ms: int, controls=(1.0, 0.0, 0.0, 0.0), armed: bool = True) -> None:
        c = list(controls) + [0.0] * (16 - len(controls))
        mode = mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
        self.fc.mav.hil_actuator_controls_send(int(time_boot_ms) * 1000, c, mode, 1)

    def close(self) -> None:
        self.fc.close()
        if self.radio is not None:
            self.radio.close()


def hover(att, pos, altitude_m: float = 1.0) -> tuple[float, float, float, float]:
    """Level the attitude and hold ``altitude_m`` (normalised-model gains, bounded)."""
    z, vz = -pos.z, -pos.vz
    thrust = 1.0 - 0.3 * vz - max(-0.2, min(0.2, 0.3 * (z - altitude_m)))
    return (thrust, -4 * att.roll - 4 * att.rollspeed, -4 * att.pitch - 4 * att.pitchspeed, -att.yawspeed)


def _port(url: str) -> int:
    return int(url.rsplit(":", 1)[1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sysid", type=int, required=True)
    ap.add_argument("--autopilot", required=True)
    ap.add_argument("--radio")
    ap.add_argument("--scenario")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--crash-sysid", type=int)
    ap.add_argument("--crash-after", type=float, default=1.0)
    ap.add_argument("--key")
    a = ap.parse_args(argv)
    key = None
    if a.key:
        from mavio.signing import load_key

        key = load_key(a.key)
    fake = FakeCompanion(a.sysid, _port(a.autopilot), _port(a.radio) if a.radio else None, key=key)
    start = last_hb = time.monotonic()
    fake.heartbeat()
    while True:
        now = time.monotonic()
        if a.crash_sysid == a.sysid and now - start > a.crash_after:
            print(f"fake companion {a.sysid}: crashing on purpose", flush=True)
            return 3
        if now - last_hb > 1.0:
            fake.heartbeat()
            last_hb = now
        got = fake.poll()
        for ms, att, pos in got:
            fake.answer(ms, hover(att, pos))
            if fake.radio is not None and ms % 100 == 0:
                fake.radio.mav.local_position_ned_send(ms, pos.x, pos.y, pos.z, pos.vx, pos.vy, pos.vz)
        if fake.radio is not None:
            while fake.radio.recv_match(blocking=False) is not None:
                pass
        if not got:
            time.sleep(0.0005)


if __name__ == "__main__":
    sys.exit(main())
