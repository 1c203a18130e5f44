"""Builders of every message the console sends (docs/protocol.md, "Ground-station commands").

Plain functions from values to pymavlink message objects; the link stamps them with the
ground station's ids (sysid 255, compid 190). Positions are taken in the paper frame
(z up) and converted to LOCAL_NED here with :mod:`flightcore.frames`.
"""

from __future__ import annotations

import math

from flightcore import frames
from mavio.link import MAV_COMP_ID_ONBOARD_COMPUTER, mavlink2 as mav

COMPANION_COMPID = MAV_COMP_ID_ONBOARD_COMPUTER  # 191
FORCE_DISARM_MAGIC = 21196  # ARM_DISARM param2: disarm even in flight (the kill switch)
STICK_MAX = 1000  # MANUAL_CONTROL axes span [-1000, 1000]

_IGNORE_ALL_BUT_POSITION_YAW = (
    mav.POSITION_TARGET_TYPEMASK_VX_IGNORE | mav.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_VZ_IGNORE | mav.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_AY_IGNORE | mav.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mav.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)
MASK_X = mav.POSITION_TARGET_TYPEMASK_X_IGNORE
MASK_Y = mav.POSITION_TARGET_TYPEMASK_Y_IGNORE
MASK_Z = mav.POSITION_TARGET_TYPEMASK_Z_IGNORE
MASK_YAW = mav.POSITION_TARGET_TYPEMASK_YAW_IGNORE
#: type_mask of a heading-only target: position bits masked, only yaw used
MASK_HEADING_ONLY = _IGNORE_ALL_BUT_POSITION_YAW | MASK_X | MASK_Y | MASK_Z
#: type_mask of a CM waypoint: x, y (and z unless masked) used, yaw masked
MASK_WAYPOINT = _IGNORE_ALL_BUT_POSITION_YAW | MASK_YAW


def heartbeat():
    """The console's 1 Hz HEARTBEAT (MAV_TYPE_GCS)."""
    return mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                                         mav.MAV_STATE_ACTIVE, 3)


def _command(sysid: int, command: int, p1=0.0, p7=0.0):
    return mav.MAVLink_command_long_message(sysid, COMPANION_COMPID, command, 0,
                                            float(p1), 0.0, 0.0, 0.0, 0.0, 0.0, float(p7))


def arm(sysid: int, armed: bool = True):
    """COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM (400): param1 1 arm / 0 disarm."""
    return _command(sysid, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if armed else 0.0)


def kill(sysid: int, confirmation: int = 0):
    """The kill switch: COMMAND_LONG ARM_DISARM (400), param1 0, param2 21196 (forced: the
    companion disarms in flight too, motors off). ``sysid`` 0 addresses every vehicle."""
    return mav.MAVLink_command_long_message(sysid, COMPANION_COMPID, mav.MAV_CMD_COMPONENT_ARM_DISARM,
                                            confirmation & 0xFF, 0.0, float(FORCE_DISARM_MAGIC),
                                            0.0, 0.0, 0.0, 0.0, 0.0)


def takeoff(sysid: int, altitude_m: float = 0.0):
    """COMMAND_LONG MAV_CMD_NAV_TAKEOFF (22): param7 altitude m (0: the scenario's)."""
    return _command(sysid, mav.MAV_CMD_NAV_TAKEOFF, 0.0, altitude_m)


def land(sysid: int):
    """COMMAND_LONG MAV_CMD_NAV_LAND (21): land in place."""
    return _command(sysid, mav.MAV_CMD_NAV_LAND)


def param_set(sysid: int, name: str, value: float, target_component: int = COMPANION_COMPID):
    """PARAM_SET of a REAL32 parameter to vehicle ``sysid``'s companion (sysid 0, component 0:
    the fleet-wide form, docs/parameters.md)."""
    return mav.MAVLink_param_set_message(sysid, target_component, name.encode("ascii"), float(value),
                                         mav.MAV_PARAM_TYPE_REAL32)


def param_request_read(sysid: int, name: str):
    return mav.MAVLink_param_request_read_message(sysid, COMPANION_COMPID, name.encode("ascii"), -1)


def cm_waypoint(leader: int, x_m: float, y_m: float, altitude_m: float | None = None, t_ms: int = 0):
    """SET_POSITION_TARGET_LOCAL_NED to the leader: CM reference (x, y) in the paper frame,
    altitude ``altitude_m`` up (z = -altitude in NED; None masks z), heading masked."""
    mask = MASK_WAYPOINT | (MASK_Z if altitude_m is None else 0)
    xn, yn, zn = frames.position_paper_to_ned(x_m, y_m, 0.0 if altitude_m is None else altitude_m)
    return mav.MAVLink_set_position_target_local_ned_message(
        int(t_ms) & 0xFFFFFFFF, leader, COMPANION_COMPID, mav.MAV_FRAME_LOCAL_NED, mask,
        xn, yn, zn, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def heading(leader: int, yaw_rad: float, t_ms: int = 0):
    """SET_POSITION_TARGET_LOCAL_NED to the leader with only yaw used: an absolute heading
    reference (rad, wrapped to [-pi, pi)). ``t_ms`` stamps the sender's simulated time."""
    yaw = (yaw_rad + math.pi) % (2 * math.pi) - math.pi
    return mav.MAVLink_set_position_target_local_ned_message(
        int(t_ms) & 0xFFFFFFFF, leader, COMPANION_COMPID, mav.MAV_FRAME_LOCAL_NED, MASK_HEADING_ONLY,
        0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, yaw, 0.0)


def is_heading_command(m) -> bool:
    """True for a SET_POSITION_TARGET_LOCAL_NED whose yaw is used (a heading reference)."""
    return m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and not m.type_mask & MASK_YAW


def manual_control(leader: int, r: float):
    """MANUAL_CONTROL to the leader: yaw stick ``r`` in [-1, 1] (sent as r x 1000); the
    other axes centred (x = y = 0, throttle z = 500)."""
    r = max(-1.0, min(1.0, float(r)))
    return mav.MAVLink_manual_control_message(leader, 0, 0, 500, int(round(r * STICK_MAX)), 0)
