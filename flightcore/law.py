"""The bounded-input formation law of the paper, written once.

Everything here is a pure function over floats and numpy arrays, in a numpy subset that
numba compiles (see :mod:`flightcore._compile`). The batch engine, the companion process
and the tests call these functions; there is no second copy of the law.

Frames and units
----------------
Paper frame (eqs (1)-(6)): x north, y east, z up (altitude), metres; Euler angles roll,
pitch, yaw in radians with the usual NED/FRD sign conventions, so that eq (1)
``x'' = -F sin(pitch)`` and eq (2) ``y'' = F cos(pitch) sin(roll)`` hold literally.
Converting to MAVLink NED is therefore only ``z_ned = -z`` (see ``flightcore.frames``).

The law works in the paper's normalised units (g = 1). A physical model with gravity g
is normalised by dividing every length and velocity by g (``y'' = g roll`` becomes
``(y/g)'' = roll``); the packed parameter ``G`` carries that g (1.0 for the paper model).

Outputs are normalised: thrust in units of weight, torques as angular accelerations
(rad/s^2), as in eqs (3)-(6). The SI dynamics scale them by m g and the inertia.

State layout (12,) per vehicle, paper frame::

    0 x, 1 y, 2 z, 3 roll, 4 pitch, 5 yaw, 6 vx, 7 vy, 8 vz, 9 roll_rate, 10 pitch_rate, 11 yaw_rate

Slot / pose layout (4,): x, y, z, yaw.
"""

from __future__ import annotations

import math


from ._compile import jit

# ---- indices into the packed parameter vector (see flightcore.params.LawParams.packed)
LON0 = 0  # 4 longitudinal saturation levels M1..M4 (M1 on the position term, M4 on the rate)
LAT0 = 4  # 4 lateral saturation levels
K_CM = 8  # leader CM gain k of eq (58)
CM_SAT = 9  # level of the saturation in eq (58), normalised length units
A1, A2, A3, A4 = 10, 11, 12, 13  # altitude (7) and heading (8) gains
THRUST_MIN, THRUST_MAX = 14, 15  # bounds on F_T, units of weight
ALT_SAT = 16  # saturation on the altitude error term a2*(z - z_d), normalised
YAW_TAU_MAX = 17  # bound on |tau_psi|, rad/s^2
G = 18  # gravity of the model being flown, m/s^2 (1.0 for the paper's normalised model)
N_PACKED = 19

TWO_PI = 2.0 * math.pi

# state indices
X, Y, Z, ROLL, PITCH, YAW, VX, VY, VZ, P, Q, R = range(12)


@jit
def sat(s, m):
    """Linear saturation of Definition 1: s inside [-m, m], clipped outside."""
    if s > m:
        return m
    if s < -m:
        return -m
    return s


@jit
def clamp(x, lo, hi):
    """x limited to [lo, hi]. (Explicit comparisons: numba's min/max builtins on floats cost
    ten times more in the step's inner loops.)"""
    if x > hi:
        return hi
    if x < lo:
        return lo
    return x


@jit
def wrap_pi(a):
    """Wrap an angle in radians to [-pi, pi). (By floor, not the float modulo: that is a
    libm call, ten times the cost in the step's inner loops, and far more on NaN.)"""
    return a - TWO_PI * math.floor((a + math.pi) / TWO_PI)


@jit
def separated_saturations(rate, angle, vel, pos, m1, m2, m3, m4):
    """Separated-saturation law for four integrators in cascade, eq (25).

    ``tau = -s4(rate) - s3(rate + angle) - s2(rate + 2 angle + vel)
    - s1(rate + 3 angle + 3 vel + pos)``, with levels m1 (position term) .. m4 (rate).
    For ``pos'' = angle`` the linear zone is ``(s+1)^4``. The longitudinal law (26) is
    this function called with ``vel = -x'`` and ``pos = -x`` because ``x'' = -pitch``.
    """
    return -(
        sat(rate, m4)
        + sat(rate + angle, m3)
        + sat(rate + 2.0 * angle + vel, m2)
        + sat(rate + 3.0 * angle + 3.0 * vel + pos, m1)
    )


@jit
def accumulate_pair_error(own, own_slot, nbr, nbr_slot, weight, err):
    """Add one neighbour's consensus term to ``err`` (4,), eqs (36)-(42) with slots.

    ``err += weight * ((p_i - p_i*) - (p_j - p_j*))`` for x, y, z, and the wrapped
    heading difference for yaw. ``own``/``nbr`` are poses (x, y, z, yaw) in the paper
    frame; slots are absolute formation slots. Own-minus-neighbour is the sign that makes
    the loop converge (the paper's (38)/(39) print it reversed; see docs/reproduction.md).
    """
    for a in range(3):
        err[a] += weight * ((own[a] - own_slot[a]) - (nbr[a] - nbr_slot[a]))
    err[3] += weight * wrap_pi((own[3] - nbr[3]) - (own_slot[3] - nbr_slot[3]))


@jit
def leader_input(lead_n, cm_err_m, p):
    """Eq (58): u1 = N k sigma(x_CM^d - x_CM), normalised units; cm_err_m in metres."""
    return lead_n * p[K_CM] * sat(cm_err_m / p[G], p[CM_SAT])


@jit
def vehicle_law(state, err, alt_ref_m, yaw_ref_err, lead_n, cm_err_x, cm_err_y, p, out):
    """Control inputs of one vehicle: eqs (38), (39), (41), (42), and (59), (60) for the leader.

    Parameters
    ----------
    state : (12,) measured state, paper frame (see module docstring).
    err : (4,) consensus errors in metres/radians: sum_j w_ij((p_i - p_i*) - (p_j - p_j*)).
    alt_ref_m : absolute altitude reference of this vehicle (altitude + slot z), metres.
    yaw_ref_err : wrapped (yaw - yaw_ref) if this vehicle tracks an absolute heading
        reference (the leader), else 0.
    lead_n : the factor N of eq (58) for the leader (u1 = N k sigma(.); see
        ``flightcore.graphs.leader_scale`` for unbalanced graphs), 0 for a follower.
    cm_err_x, cm_err_y : x_CM^d - x_CM as this vehicle estimates it, metres.
    p : packed parameters (``LawParams.packed()``).
    out : (4,) receives thrust (weights), tau_roll, tau_pitch, tau_yaw (rad/s^2).
    """
    inv_g = 1.0 / p[G]
    u1x = leader_input(lead_n, cm_err_x, p)
    u1y = leader_input(lead_n, cm_err_y, p)
    # longitudinal, eqs (26)/(41)/(59): x enters with a minus sign since x'' = -pitch
    out[2] = separated_saturations(
        state[Q], state[PITCH], -state[VX] * inv_g, -(err[0] * inv_g - u1x),
        p[LON0], p[LON0 + 1], p[LON0 + 2], p[LON0 + 3],
    )
    # lateral, eqs (25)/(42)/(60)
    out[1] = separated_saturations(
        state[P], state[ROLL], state[VY] * inv_g, err[1] * inv_g - u1y,
        p[LAT0], p[LAT0 + 1], p[LAT0 + 2], p[LAT0 + 3],
    )
    # altitude, eqs (7)/(38): absolute altitude slot plus consensus
    ez = (state[Z] - alt_ref_m + err[2]) * inv_g
    tilt = math.cos(state[ROLL]) * math.cos(state[PITCH])
    if tilt < 0.2:
        tilt = 0.2
    thrust = (1.0 - p[A1] * state[VZ] * inv_g - sat(p[A2] * ez, p[ALT_SAT])) / tilt
    out[0] = clamp(thrust, p[THRUST_MIN], p[THRUST_MAX])
    # heading, eqs (8)/(39)
    tau_yaw = -p[A3] * state[R] - p[A4] * (err[3] + yaw_ref_err)
    out[3] = sat(tau_yaw, p[YAW_TAU_MAX])


@jit
def reference_at(t, times, values):
    """Piecewise-constant schedule: the last ``values[k]`` with ``times[k] <= t`` (values[0] before)."""
    k = 0
    for m in range(times.shape[0]):
        if times[m] <= t:
            k = m
    return values[k]
