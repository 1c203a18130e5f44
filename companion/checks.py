"""Plausibility of values from the wire: finite, and within what a mini rotorcraft can do.

A value that passes MAVLink's CRC (and signing) can still be NaN, infinite, or finite but
absurd (a neighbour 1e30 m away). The companion refuses those before they reach the law.
"""

from __future__ import annotations

import math

MAX_POSITION_M = 10_000.0  # a state or neighbour farther than this from the origin is refused
MAX_SPEED_MPS = 100.0
MAX_ANGLE_RAD = 2 * math.pi + 0.01
MAX_RATE_RADPS = 100.0


def plausible_position(x, y, z, vx, vy, vz) -> bool:
    """Finite, within MAX_POSITION_M (m, each axis) and MAX_SPEED_MPS (m/s, each axis).
    (NaN and infinities fail the bounds: every comparison with NaN is False.)"""
    p, v = MAX_POSITION_M, MAX_SPEED_MPS
    return abs(x) <= p and abs(y) <= p and abs(z) <= p and abs(vx) <= v and abs(vy) <= v and abs(vz) <= v


def plausible_attitude(*angles_then_rates) -> bool:
    """Finite; the first half (angles, rad) within 2 pi, the second (rates, rad/s) within
    MAX_RATE_RADPS (NaN and infinities fail the bounds)."""
    k = len(angles_then_rates) // 2
    for a in angles_then_rates[:k]:
        if not abs(a) <= MAX_ANGLE_RAD:
            return False
    for r in angles_then_rates[k:]:
        if not abs(r) <= MAX_RATE_RADPS:
            return False
    return True
