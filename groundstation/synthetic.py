"""Synthetic fleets: the radio traffic of N hovering vehicles, for tests, benchmarks and demos.

:class:`SyntheticFleet` produces, for simulated time t, what each companion broadcasts
(docs/protocol.md): LOCAL_POSITION_NED + ATTITUDE at ``rate_hz``, HEARTBEAT and
POSITION_TARGET_LOCAL_NED at 1 Hz (and, given ``config``, the configuration id NAMED_VALUE_INT
CFG_VER + CFG_ID; given ``battery``, SYS_STATUS), plus the radio's RADIO_STATUS. Vehicles sit on a
polygon around the CM reference with a small deterministic wobble, so plots move.
Messages are packed and decoded again as from (sysid, 191), with real sequence numbers.
"""

from __future__ import annotations

import math
from pathlib import Path

from flightcore.companion_settings import CompanionConfig
from mavio.link import MAV_COMP_ID_TELEMETRY_RADIO, RADIO_SYSID, mavlink2 as mav
from mavio.tlog import TlogWriter

COMPID = 191


class SyntheticFleet:
    """``n`` vehicles, vehicle 1 the leader; ``radius_m`` of their polygon; ``alt_m`` up."""

    def __init__(self, n: int = 3, radius_m: float = 1.0, alt_m: float = 1.0,
                 rate_hz: float = CompanionConfig.broadcast_rate_hz,
                 cm=(0.0, 0.0), wobble_m: float = 0.05):
        self.n, self.radius_m, self.alt_m, self.rate_hz = n, radius_m, alt_m, rate_hz
        self.cm = cm
        self.wobble_m = wobble_m
        self.yaw = [0.0] * n
        self.system_status = [mav.MAV_STATE_ACTIVE] * n
        self.silent: set[int] = set()  # sysids that send nothing (stale vehicles)
        self.config: dict[int, tuple[int, int]] = {}  # sysid -> (version, hash) it reports at 1 Hz
        self.battery: dict[int, tuple[int, int]] = {}  # sysid -> (percent, mV) it reports in SYS_STATUS at 1 Hz
        self._enc = {i: mav.MAVLink(None, srcSystem=i, srcComponent=COMPID) for i in range(1, n + 1)}
        self._radio = mav.MAVLink(None, srcSystem=RADIO_SYSID, srcComponent=MAV_COMP_ID_TELEMETRY_RADIO)
        self._dec = mav.MAVLink(None)
        self._dec.robust_parsing = True

    def slot(self, sysid: int) -> tuple[float, float]:
        a = 2 * math.pi * (sysid - 1) / self.n
        return self.cm[0] + self.radius_m * math.cos(a), self.cm[1] - self.radius_m * math.sin(a)

    def frames(self, enc, msg) -> bytes:
        frame = msg.pack(enc)
        enc.seq = (enc.seq + 1) % 256
        return frame

    def messages_at(self, t_s: float, full: bool | None = None) -> list:
        """Everything broadcast at simulated time ``t_s`` (call it every 1/rate_hz s).
        ``full``: include the 1 Hz messages (default: when t is a whole second)."""
        return [self._decode(f) for f in self.frames_at(t_s, full)]

    def _decode(self, frame: bytes):
        got = self._dec.parse_buffer(frame) or []
        return got[0] if got else None

    def frames_at(self, t_s: float, full: bool | None = None) -> list[bytes]:
        """As :meth:`messages_at`, the raw MAVLink 2 frames."""
        ms = int(round(t_s * 1000))
        if full is None:
            full = ms % 1000 < 1000 / self.rate_hz / 2 or ms % 1000 > 1000 - 1000 / self.rate_hz / 2
        out = []
        for i in range(1, self.n + 1):
            if i in self.silent:
                continue
            enc = self._enc[i]
            sx, sy = self.slot(i)
            w = self.wobble_m * math.sin(0.5 * t_s + i)
            yaw = self.yaw[i - 1]
            out.append(self.frames(enc, mav.MAVLink_local_position_ned_message(
                ms, sx + w, sy - w, -self.alt_m, 0.0, 0.0, 0.0)))
            out.append(self.frames(enc, mav.MAVLink_attitude_message(
                ms, 0.02 * math.sin(t_s + i), 0.01, yaw, 0.0, 0.0, 0.0)))
            if full:
                status = self.system_status[i - 1]
                base = mav.MAV_MODE_FLAG_SAFETY_ARMED | mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                out.append(self.frames(enc, mav.MAVLink_heartbeat_message(
                    mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_GENERIC, base, 2, status, 3)))
                out.append(self.frames(enc, mav.MAVLink_position_target_local_ned_message(
                    ms, mav.MAV_FRAME_LOCAL_NED, 2552, sx, sy, -self.alt_m, 0, 0, 0, 0, 0, 0, yaw, 0)))
                if i in self.config:
                    version, h = self.config[i]
                    out.append(self.frames(enc, mav.MAVLink_named_value_int_message(ms, b"CFG_VER", version)))
                    out.append(self.frames(enc, mav.MAVLink_named_value_int_message(ms, b"CFG_ID", h)))
                if i in self.battery:
                    pct, mv = self.battery[i]
                    bit = mav.MAV_SYS_STATUS_SENSOR_BATTERY
                    health = bit if pct > 15 else 0  # the companion's default critical threshold
                    out.append(self.frames(enc, mav.MAVLink_sys_status_message(
                        bit, bit, health, 0, mv, 560, pct, 0, 0, 0, 0, 0, 0, 0, 0, 0)))
        if full:
            out.append(self.frames(self._radio, mav.MAVLink_radio_status_message(230, 240, 98, 30, 40, 0, 0)))
        return out

    def statustext(self, sysid: int, text: str, severity: int = mav.MAV_SEVERITY_WARNING):
        return self._decode(self.frames(self._enc[sysid], mav.MAVLink_statustext_message(
            severity, text.encode("ascii")[:50], 0, 0)))

    def reply(self, sysid: int, msg):
        """``msg`` (e.g. a PARAM_VALUE or COMMAND_ACK) as sent by vehicle ``sysid``."""
        return self._decode(self.frames(self._enc[sysid], msg))


def write_tlog(path: str | Path, fleet: SyntheticFleet, duration_s: float, t0_wall: float = 1_700_000_000.0,
               extra=None) -> int:
    """A tlog of ``duration_s`` simulated seconds of ``fleet``; ``extra(t) -> [bytes]`` adds
    frames at time t. Returns the number of records."""
    Path(path).unlink(missing_ok=True)  # TlogWriter appends
    w = TlogWriter(path, flush_s=3600.0)
    steps = int(round(duration_s * fleet.rate_hz))
    for k in range(steps + 1):
        t = k / fleet.rate_hz
        for f in fleet.frames_at(t):
            w.write(f, t0_wall + t)
        if extra is not None:
            for f in extra(t):
                w.write(f, t0_wall + t)
    w.close()
    return w.records
