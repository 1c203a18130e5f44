"""Builders of the MAVLink messages the companion sends (common.xml, docs/protocol.md).

Plain functions from values to pymavlink message objects; the link that sends one stamps
it with the companion's (sysid, 191).
"""

from __future__ import annotations

import math

from flightcore import frames, geodesy
from flightcore.law import PITCH, ROLL, YAW, P, Q, R, X, Y, Z, VX, VY, VZ, wrap_pi
from mavio.link import mavlink2 as mav

STATUSTEXT_CHARS = 50  # MAVLink STATUSTEXT.text is char[50]
STATUSTEXT_MAX_CHUNKS = 4  # longer texts are cut: the radio is shared

# POSITION_TARGET_LOCAL_NED.type_mask of a position + yaw target
TARGET_MASK_POSITION_YAW = (
    mav.POSITION_TARGET_TYPEMASK_VX_IGNORE | mav.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_VZ_IGNORE | mav.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_AY_IGNORE | mav.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)


def heartbeat(vehicle_side: bool, custom_mode: int, armed: bool, system_status: int):
    """HEARTBEAT: on the radio / GCS links the companion speaks for the vehicle (QUADROTOR);
    towards its flight controller it is an ONBOARD_CONTROLLER (docs/protocol.md)."""
    base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_GUIDED_ENABLED
    if armed:
        base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
    if vehicle_side:
        return mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_GENERIC, base,
                                             int(custom_mode), system_status, 3)
    return mav.MAVLink_heartbeat_message(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, base,
                                         int(custom_mode), system_status, 3)


def statustext(severity: int, text: str, chunk_id: int) -> list:
    """STATUSTEXT messages carrying ``text``: one if it fits 50 characters, else chunks
    sharing ``chunk_id`` (1..65535) with chunk_seq 0, 1, ...; the last chunk is shorter
    than 50 characters (an empty one is added if needed) so receivers see the end."""
    data = text.encode("ascii", errors="replace")
    limit = STATUSTEXT_CHARS * STATUSTEXT_MAX_CHUNKS - 1
    if len(data) > limit:
        data = data[:limit - 3] + b"..."
    if len(data) < STATUSTEXT_CHARS:
        return [mav.MAVLink_statustext_message(severity, data, 0, 0)]
    chunks = [data[k:k + STATUSTEXT_CHARS] for k in range(0, len(data), STATUSTEXT_CHARS)]
    if len(chunks[-1]) == STATUSTEXT_CHARS:
        chunks.append(b"")
    return [mav.MAVLink_statustext_message(severity, c, chunk_id, k) for k, c in enumerate(chunks)]


def local_position(t_ms: int, state) -> object:
    """LOCAL_POSITION_NED of a paper-frame state (12,)."""
    x, y, z = frames.position_paper_to_ned(state[X], state[Y], state[Z])
    vx, vy, vz = frames.velocity_paper_to_ned(state[VX], state[VY], state[VZ])
    return mav.MAVLink_local_position_ned_message(int(t_ms), x, y, z, vx, vy, vz)


def attitude(t_ms: int, state) -> object:
    """ATTITUDE of a paper-frame state (angles and rates are shared with NED); every angle
    as common.xml and a ground station have it (frames.attitude_to_mavlink: roll 5.16 is -1.12)."""
    roll, pitch, yaw = frames.attitude_to_mavlink(state[ROLL], state[PITCH], state[YAW])
    return mav.MAVLink_attitude_message(int(t_ms), roll, pitch, yaw, state[P], state[Q], state[R])


def position_target(t_ms: int, x: float, y: float, alt_m: float, yaw: float) -> object:
    """POSITION_TARGET_LOCAL_NED of a target at (x, y) m NED, altitude ``alt_m`` up, heading yaw."""
    xn, yn, zn = frames.position_paper_to_ned(x, y, alt_m)
    return mav.MAVLink_position_target_local_ned_message(
        int(t_ms), mav.MAV_FRAME_LOCAL_NED, TARGET_MASK_POSITION_YAW, xn, yn, zn,
        0.0, 0.0, 0.0, 0.0, 0.0, 0.0, float(wrap_pi(yaw)), 0.0)


def actuator(t_ms: int, u, armed: bool, lockstep: bool) -> object:
    """HIL_ACTUATOR_CONTROLS stamped with the state's time: controls[0..3] = thrust (weights),
    tau_roll, tau_pitch, tau_yaw (rad/s^2)."""
    controls = [float(u[0]), float(u[1]), float(u[2]), float(u[3])] + [0.0] * 12
    mode = mav.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
    flags = mav.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP if lockstep else 0
    return mav.MAVLink_hil_actuator_controls_message(int(t_ms) * 1000, controls, mode, flags)


def text_field(value) -> str:
    """A char[] field as text, whichever form pymavlink gives it (str since 2.4.4x's typed
    messages, bytes with NULs before; both can arrive)."""
    if isinstance(value, str):
        return value.rstrip("\x00")
    return bytes(value).split(b"\x00", 1)[0].decode("ascii", "replace")


def named_value_int(t_ms: int, name: str, value: int) -> object:
    """NAMED_VALUE_INT ``name`` (<= 10 characters) = ``value`` (clamped to int32)."""
    v = max(-2**31, min(2**31 - 1, int(value)))
    return mav.MAVLink_named_value_int_message(int(t_ms) & 0xFFFFFFFF, name.encode("ascii")[:10], v)


def param_value(name: str, value: float, count: int, index: int) -> object:
    return mav.MAVLink_param_value_message(name.encode("ascii"), float(value), mav.MAV_PARAM_TYPE_REAL32,
                                           count, index)


def command_ack(command: int, result: int, target_system: int, target_component: int) -> object:
    return mav.MAVLink_command_ack_message(command, result, 0, 0, target_system, target_component)


UINT16_MAX = 65535


def global_position_int(t_ms: int, state, origin) -> object:
    """GLOBAL_POSITION_INT of a paper-frame state through the fleet origin
    (:class:`flightcore.geodesy.Origin`): lat/lon degE7, alt mm above the ellipsoid (MSL is
    not modelled), relative_alt mm above the origin, velocity cm/s NED, heading cdeg."""
    n, e, d = frames.position_paper_to_ned(state[X], state[Y], state[Z])
    lat, lon, alt = geodesy.ned_to_geodetic(n, e, d, origin)
    vn, ve, vd = frames.velocity_paper_to_ned(state[VX], state[VY], state[VZ])
    hdg = int(round(math.degrees(state[YAW]) * 100.0)) % 36000
    return mav.MAVLink_global_position_int_message(
        int(t_ms), int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000.0)),
        int(round(-d * 1000.0)), _cm(vn), _cm(ve), _cm(vd), hdg)


def _cm(v: float) -> int:
    return max(-32768, min(32767, int(round(v * 100.0))))


def gps_global_origin(origin) -> object:
    return mav.MAVLink_gps_global_origin_message(int(round(origin.lat_deg * 1e7)), int(round(origin.lon_deg * 1e7)),
                                                 int(round(origin.alt_m * 1000.0)), 0)


def home_position(home_paper, origin) -> object:
    """HOME_POSITION: where the vehicle started (paper frame, m), geodetic and local NED."""
    n, e, d = frames.position_paper_to_ned(home_paper[0], home_paper[1], home_paper[2])
    lat, lon, alt = geodesy.ned_to_geodetic(n, e, d, origin)
    return mav.MAVLink_home_position_message(int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000.0)),
                                             float(n), float(e), float(d), [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0)

