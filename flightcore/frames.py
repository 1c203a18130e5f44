"""Named frame conversions between the paper frame and MAVLink's local NED frame.

Paper frame: x north, y east, z up (altitude), with roll/pitch/yaw in the NED/FRD sign
convention (this is the frame in which eqs (1)-(6) hold literally: positive pitch
accelerates towards -x, positive roll towards +y). MAVLink LOCAL_NED: x north, y east,
z down. So the conversion only flips z and its rate; angles and body rates are shared.
"""

from __future__ import annotations

import math


def position_paper_to_ned(x: float, y: float, z_up: float) -> tuple[float, float, float]:
    return x, y, -z_up


def position_ned_to_paper(x: float, y: float, z_down: float) -> tuple[float, float, float]:
    return x, y, -z_down


def velocity_paper_to_ned(vx: float, vy: float, vz_up: float) -> tuple[float, float, float]:
    return vx, vy, -vz_up


def velocity_ned_to_paper(vx: float, vy: float, vz_down: float) -> tuple[float, float, float]:
    return vx, vy, -vz_down


def angle_to_mavlink(angle: float) -> float:
    """An attitude angle (rad, any winding) as MAVLink sends it: in [-pi, pi] (common.xml,
    ATTITUDE.roll / pitch / yaw); exact (the same float) inside that range."""
    return math.remainder(float(angle), 2.0 * math.pi)


def attitude_to_mavlink(roll: float, pitch: float, yaw: float) -> tuple[float, float, float]:
    """ZYX Euler angles (rad, any winding) as MAVLink's ATTITUDE carries them: roll and yaw in
    [-pi, pi], pitch in [-pi/2, pi/2], the same rotation (a pitch past the vertical is
    pi - pitch with roll and yaw turned by pi: a vehicle over on its back); exact (the same
    floats) when they are inside those ranges already."""
    r, p, y = angle_to_mavlink(roll), angle_to_mavlink(pitch), angle_to_mavlink(yaw)
    if abs(p) > math.pi / 2:
        p = math.copysign(math.pi, p) - p
        r, y = angle_to_mavlink(r + math.pi), angle_to_mavlink(y + math.pi)
    return r, p, y


def yaw_to_mavlink(yaw: float) -> float:
    """A heading (rad, any winding) as MAVLink sends it: in [-pi, pi] (common.xml, ATTITUDE.yaw).
    The paper frame and NED share the heading, so this is only the wrap."""
    return angle_to_mavlink(yaw)

