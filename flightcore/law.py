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

Bounded integral action
-----------------------
``law.integral_level`` = L > 0 adds to each loop one bounded term, inside the saturation
that already holds that loop's position term: ``iota_x``, ``iota_y`` inside sigma_1 of
(26) / (25) (next to ``q = e / g - u1``, the consensus error plus eq (58)'s CM term for the
leader), ``iota_z`` inside the altitude saturation of (7). Each is clamped to [-L, L] and
is the sum of

* a disturbance observer's compensation (:func:`observe`, rate ``law.observer_rate``):
  the acceleration the paper's model (1)-(3) does not explain, measured from the velocity
  change over each step and filtered, ``d^``; ``6 d^ + 4 d^'`` horizontally (what the
  linear zone of (25)/(26) needs to cancel an acceleration d), ``d^`` vertically. It
  integrates the velocity innovation, so a constant wind leaves no steady error in the CM
  tracking, the consensus or the altitude; and it rejects gusts up to its rate.
* a saturated integrator of the position term, ``xi' = k_I q`` (:func:`integrate`,
  ``law.integral_gain`` = k_I, 0 by default), with anti-windup, for what the observer
  cannot see (e.g. a torque bias).

Every input keeps its bound: the terms only move arguments of saturations whose levels
bound the output (|tau| <= M1 + M2 + M3 + M4, thrust in [thrust_min, thrust_max]). L must
be below M1 of both subsystems and the altitude error level, so the position error keeps
``M1 - L`` of sigma_1 whatever the term holds. L = 0 is the paper's law, bit for bit.

Collision avoidance
-------------------
:func:`vehicle_law_avoid` takes a weight ``aw`` in [0, 1] and a push (``ax``, ``ay``, as a
position error) that :func:`flightcore.step.avoidance` computes from the neighbour table
(``[safety]``): inside sigma_1 the position term q becomes ``(1 - aw) q + a``. sigma_1
bounds it whatever it holds, so the bounds above hold with it (the part of the pull
``(1 - aw) q`` against the push is bounded by ``(1 - aw) pull_max / aw`` while it acts); while it pushes, the
horizontal position-error integrators do not integrate against it, and while it pushes and for a while
after (its recent weight m, ``IS_AW``) they integrate ``1 - m`` of their increment and leak at
``m INT_LEAK``. ``aw = ax = ay = 0`` at every step leaves the law untouched, bit for bit
(docs/reproduction.md, Collision avoidance).
"""

from __future__ import annotations

import math

import numpy as np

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
INT_LEVEL = 19  # bound L on each integral term, normalised (0: the paper's law, no integral)
INT_GAIN = 20  # integral gain k_I, 1/s
OBS_RATE = 21  # rate w of the disturbance observer of the integral action, rad/s (0: none)
OBS_DRAG = 22  # the observer's model of the vehicle's own linear drag, 1/s (acceleration -k v)
N_PACKED = 23

INT_DT_MAX = 1.0  # s; a longer gap between two steps integrates nothing (a stall, a restart)
INT_DT_MIN = 1e-4  # s; a shorter one neither (the companion's clock counts milliseconds)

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


@jit(inline=True)
def _inputs(state, err, alt_ref_m, yaw_ref_err, u1x, u1y, p, out, ix, iy, iz, aw, ax, ay, pull_max, tilt):
    """The law proper: eqs (38), (39), (41), (42), (59), (60) with the integral terms
    ``ix``, ``iy`` (inside the position saturation sigma_1 of (26) / (25)) and ``iz``
    (inside the altitude saturation of (7)), normalised, and the collision-avoidance term:
    weight ``aw`` in [0, 1] and push ``ax``, ``ay`` (as a position error: a positive ``ax``
    moves the vehicle to -x), which replace the position term q by ``(1 - aw) q + a``
    inside sigma_1; 0, 0, 0, 0, 0, 0 is the paper's law. ``pull_max`` > 0 (the push's own
    bound, normalised) bounds the pull against the push while it acts: q's component
    against the push's direction is clipped to ``pull_max / aw``, so that part of the pull
    ``(1 - aw) q`` is no longer than ``(1 - aw) pull_max / aw`` (continuous at ``aw`` = 0,
    where q is whole); the rest of q (back to the slot, across the push) is kept. A
    vehicle metres from its slot, whose pull towards the one it avoids is many times the
    push's bound, then no longer outweighs the push until ``aw`` is nearly 1
    (:mod:`flightcore.step` passes twice the push's bound; docs/reproduction.md, Collision
    avoidance). 0: no bound. ``tilt``: cos(roll) cos(pitch) of the state (the caller has
    them)."""
    inv_g = 1.0 / p[G]
    qx = err[0] * inv_g - u1x
    qy = err[1] * inv_g - u1y
    if aw > 0.0 or ax != 0.0 or ay != 0.0:  # (else untouched: bit for bit without avoidance)
        keep = 1.0 - aw
        a2 = ax * ax + ay * ay
        if pull_max > 0.0 and aw > 0.0 and a2 > 0.0:
            # the part of the pull against the push (towards the vehicles it avoids): aw times
            # it no longer than pull_max; the rest (back to the slot, across) whole
            along = (qx * ax + qy * ay) / math.sqrt(a2)  # q's component along the push
            if aw * -along > pull_max:
                cut = (-along - pull_max / aw) / math.sqrt(a2)  # remove this much of -a's direction
                qx += cut * ax
                qy += cut * ay
        qx = keep * qx + ax
        qy = keep * qy + ay
    # longitudinal, eqs (26)/(41)/(59): x enters with a minus sign since x'' = -pitch
    out[2] = separated_saturations(
        state[Q], state[PITCH], -state[VX] * inv_g, -(qx + ix),
        p[LON0], p[LON0 + 1], p[LON0 + 2], p[LON0 + 3],
    )
    # lateral, eqs (25)/(42)/(60)
    out[1] = separated_saturations(
        state[P], state[ROLL], state[VY] * inv_g, qy + iy,
        p[LAT0], p[LAT0 + 1], p[LAT0 + 2], p[LAT0 + 3],
    )
    # altitude, eqs (7)/(38): absolute altitude slot plus consensus
    ez = (state[Z] - alt_ref_m + err[2]) * inv_g
    if tilt < 0.2:
        tilt = 0.2
    thrust = (1.0 - p[A1] * state[VZ] * inv_g - sat(p[A2] * ez + iz, p[ALT_SAT])) / tilt
    out[0] = clamp(thrust, p[THRUST_MIN], p[THRUST_MAX])
    # heading, eqs (8)/(39)
    tau_yaw = -p[A3] * state[R] - p[A4] * (err[3] + yaw_ref_err)
    out[3] = sat(tau_yaw, p[YAW_TAU_MAX])


@jit
def vehicle_law(state, err, alt_ref_m, yaw_ref_err, lead_n, cm_err_x, cm_err_y, p, out):
    """Control inputs of one vehicle: eqs (38), (39), (41), (42), and (59), (60) for the leader.

    The paper's law, without integral action (:func:`vehicle_law_integral` adds it).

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
    u1x = leader_input(lead_n, cm_err_x, p)
    u1y = leader_input(lead_n, cm_err_y, p)
    _inputs(state, err, alt_ref_m, yaw_ref_err, u1x, u1y, p, out, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
            math.cos(state[ROLL]) * math.cos(state[PITCH]))


# ---- the integral action's state, ``xi[k + ...]`` (flightcore.step keeps it in the mode array)
IS_XX, IS_XY, IS_XZ = 0, 1, 2  # position-error integrators xi_x, xi_y, xi_z (normalised)
IS_DX, IS_DY, IS_DZ = 3, 4, 5  # disturbance estimates d^, normalised accelerations (g), paper frame
IS_RX, IS_RY, IS_RZ = 6, 7, 8  # their rates d^' over the last step, g/s
IS_VX, IS_VY, IS_VZ = 9, 10, 11  # the previous step's measured velocity, normalised
IS_U0 = 12  # 6 slots: the previous step's model accelerations per unit thrust (_unit_accel)
IS_THRUST = 18  # the thrust this law commanded at the previous step (weights; NaN: no step yet)
IS_AW = 19  # the push's recent weight m (w: the avoidance's or geofence's, the larger; kept while k_I > 0)
IS_LEN = 20
DIST_MAX = 1.0  # |disturbance estimate| <= one g: beyond, the model is wrong, not the wind
# while the collision avoidance acts and for a while after (its recent weight m, which follows its
# weight w up at once and decays at AVOID_MEMORY_S when it drops), the horizontal position-error
# integrators integrate (1 - m) of their increment and leak at m INT_LEAK (docs/reproduction.md,
# Collision avoidance, The integral action)
AVOID_MEMORY_S = 30.0  # s; about twice the integrators' slowest mode (1 / 0.058 s on paper-cyclic at k_I = 0.1)
AVOID_MEMORY_MIN = 0.01  # below, m is 0 (about 140 s after w = 1)
INT_LEAK = 2.0  # 1/s; at m = 1 the integrators empty in about 0.5 s, faster than the law's response (lag 2 s)


@jit
def _windup(arg, level, push):
    """Anti-windup: a saturation with argument ``arg`` at its ``level`` that the integrator's
    next increment (sign of ``push``) would drive further in."""
    return (arg >= level and push > 0.0) or (arg <= -level and push < 0.0)


@jit
def _unit_accel(sr, cr, sp, cp, p, q):
    """The paper's translational model (1)-(3) per unit thrust, normalised: the
    accelerations are ``f`` times (-sin(pitch), cos(pitch) sin(roll), cos(roll) cos(pitch))
    (minus 1 vertically) for thrust ``f``; returned with their time derivatives at body
    rates p, q and the thrust held: (x, y, z, x', y', z'). (sr, cr, sp, cp): the sines
    and cosines of roll and pitch."""
    return (-sp, cp * sr, cr * cp, -cp * q, cp * cr * p - sp * sr * q, -(sr * cp * p + cr * sp * q))


@jit
def _filter_axis(xi, kd, kr, kv, v, a0, a1, da0, da1, dt, gain, drag):
    """One axis of :func:`observe`: the disturbance measured over the step, filtered."""
    dv_model = 0.5 * dt * (a0 + a1 - drag * (xi[kv] + v)) + dt * dt * (da0 - da1) / 12.0
    d_meas = (v - xi[kv] - dv_model) / dt
    d_old = xi[kd]
    d_new = clamp(d_old + gain * (d_meas - d_old), -DIST_MAX, DIST_MAX)
    xi[kd] = d_new
    xi[kr] += gain * ((d_new - d_old) / dt - xi[kr])
    xi[kv] = v


@jit(inline=True)
def observe(state, p, xi, k, dt, z_on, sr, cr, sp, cp):
    """Advance the disturbance estimates in ``xi[k:k+IS_LEN]`` by the ``dt`` s since the
    previous step (rate ``w`` = ``p[OBS_RATE]``; 0: none, the estimates are held at 0).

    Over the step the thrust was the one this law commanded (``IS_THRUST``, held by the
    flight controller) and the attitude moved from the previous step's to the measured
    one. The velocity change the paper's translational model (1)-(3) predicts from them
    is the integral of its accelerations (two-point Hermite rule: exact for a constant
    torque); the rest of the measured change, divided by dt, is the disturbance measured
    over the step (drag in the wind, gusts, a model error). ``d^`` follows it through a
    first-order filter, ``d^ += (1 - exp(-w dt)) (d_meas - d^)``, and ``d^'`` (the rate
    the integral terms feed forward) follows ``d^``'s change / dt through the same filter.
    The estimate's error obeys the filter alone, whatever the loops do (no saturation acts
    on it: nothing to wind up), so the closed loop's other modes are the paper's. The
    first step after a reset (no thrust yet, or ``dt`` = 0) only stores the state. ``z_on``
    False (landing): the vertical estimate is reset and held at 0 (touching down is no
    wind). :func:`vehicle_law_integral` stores the model terms of the new step after the
    law (:func:`remember`). (sr, cr, sp, cp): the sines and cosines of the state's roll
    and pitch."""
    w = p[OBS_RATE]
    inv_g = 1.0 / p[G]
    # the velocity as MAVLink carries it (float32, LOCAL_POSITION_NED): differencing it over
    # one step amplifies its rounding 1 / dt-fold, so the batch engine reads it at the same
    # precision as the companion and the two paths see the same disturbance
    vx = float(np.float32(state[VX])) * inv_g
    vy = float(np.float32(state[VY])) * inv_g
    vz = float(np.float32(state[VZ])) * inv_g
    f = xi[k + IS_THRUST]
    if not w > 0.0:  # no observer: no estimate, but the state kept for when one is set
        for j in range(3):
            xi[k + IS_DX + j] = 0.0
            xi[k + IS_RX + j] = 0.0
    elif dt > 0.0 and f == f:
        ux, uy, uz, dux, duy, duz = _unit_accel(sr, cr, sp, cp, state[P], state[Q])
        u0 = k + IS_U0
        gain = -math.expm1(-w * dt)
        _filter_axis(xi, k + IS_DX, k + IS_RX, k + IS_VX, vx, f * xi[u0], f * ux,
                     f * xi[u0 + 3], f * dux, dt, gain, p[OBS_DRAG])
        _filter_axis(xi, k + IS_DY, k + IS_RY, k + IS_VY, vy, f * xi[u0 + 1], f * uy,
                     f * xi[u0 + 4], f * duy, dt, gain, p[OBS_DRAG])
        if z_on:
            _filter_axis(xi, k + IS_DZ, k + IS_RZ, k + IS_VZ, vz, f * xi[u0 + 2] - 1.0, f * uz - 1.0,
                         f * xi[u0 + 5], f * duz, dt, gain, p[OBS_DRAG])
    xi[k + IS_VX] = vx
    xi[k + IS_VY] = vy
    xi[k + IS_VZ] = vz
    for j in range(3):
        xi[k + IS_DX + j] = clamp(xi[k + IS_DX + j], -DIST_MAX, DIST_MAX)
    if not z_on:
        xi[k + IS_DZ] = 0.0
        xi[k + IS_RZ] = 0.0


@jit
def remember(state, thrust, p, xi, k, sr, cr, sp, cp):
    """After the law: the thrust it commanded (held until the next step) and the model's
    accelerations per unit thrust at the measured attitude (sines and cosines of roll and
    pitch sr, cr, sp, cp), for :func:`observe`."""
    xi[k + IS_THRUST] = thrust
    ux, uy, uz, dux, duy, duz = _unit_accel(sr, cr, sp, cp, state[P], state[Q])
    u0 = k + IS_U0
    xi[u0] = ux
    xi[u0 + 1] = uy
    xi[u0 + 2] = uz
    xi[u0 + 3] = dux
    xi[u0 + 4] = duy
    xi[u0 + 5] = duz


@jit
def integral_terms(p, xi, k, out3, keep_xy=1.0):
    """The bounded integral term of each loop into ``out3`` (x, y, z), normalised, each
    clamped to ``[-L, L]`` (``L`` = ``p[INT_LEVEL]``): the position-error integrator plus
    the observer's compensation, ``6 d^ + 4 d^'`` for x and y (what the linear zone of
    (25)/(26) needs to cancel an acceleration d: 1 + 2 + 3 on the angle terms, 1 + 1 + 1 + 1
    on the rate terms) and ``d^`` for the altitude (the thrust acts on the acceleration
    directly). ``keep_xy`` (1 - the collision avoidance's weight) scales the horizontal
    integrators' part, as the position term they integrate is scaled; the observer's part,
    a force balance, stays whole."""
    lvl = p[INT_LEVEL]
    cx = 6.0 * xi[k + IS_DX] + 4.0 * xi[k + IS_RX]
    cy = 6.0 * xi[k + IS_DY] + 4.0 * xi[k + IS_RY]
    cz = xi[k + IS_DZ]
    if keep_xy != 1.0:
        out3[0] = clamp(keep_xy * xi[k + IS_XX] + cx, -lvl, lvl)
        out3[1] = clamp(keep_xy * xi[k + IS_XY] + cy, -lvl, lvl)
    else:
        out3[0] = clamp(xi[k + IS_XX] + cx, -lvl, lvl)
        out3[1] = clamp(xi[k + IS_XY] + cy, -lvl, lvl)
    out3[2] = clamp(xi[k + IS_XZ] + cz, -lvl, lvl)


@jit(inline=True)
def integrate(state, err, alt_ref_m, u1x, u1y, p, xi, k, dt, z_on, terms, ax, ay, recent, tilt):
    """Advance the position-error integrators ``xi[k:k+3]`` (x, y, z; normalised) by ``dt``
    s, with the loops' current integral terms ``terms`` (3,) (:func:`integral_terms`).

    Each integrates the position term of its loop, the quantity the paper's law puts in
    its outermost saturation: ``q_x = e_x / g - u1x`` and ``q_y`` (the consensus error
    plus, for the leader, eq (58)'s CM term), and ``a2 e_z`` for the altitude:
    ``xi' = k_I q`` (``k_I`` = ``p[INT_GAIN]``), clamped to [-L, L]. Anti-windup: no
    increment while the saturation it sits in (sigma_1 of (26) / (25), the altitude error
    saturation of (7)), or the thrust bound, is saturated in the direction the increment
    would push. ``z_on`` False (landing): the altitude integrator is reset and held at 0.
    ``ax``, ``ay``: the collision avoidance's push (as a position error; 0, 0: none). While it
    acts, the part of the horizontal increment against the push (that would move the vehicle
    back towards the one it avoids: ``(dxi_x, dxi_y) . (ax, ay) < 0``) is dropped: the
    integrators do not wind up integrating the consensus error the push holds open, and may
    still unwind or move across it. ``recent``: the avoidance's recent weight m in [0, 1]
    (``IS_AW``, :func:`vehicle_law_avoid`; 0: none). While it is above 0 the horizontal
    integrators take ``1 - m`` of their increment and leak at ``m INT_LEAK``: what they hold
    through a manoeuvre around a neighbour (and the transient that brought them there) is a
    consensus error held open, not a bias, and released whole it drives the slow integral
    mode (docs/reproduction.md, Collision avoidance). They stay in [-L, L]. ``tilt``:
    cos(roll) cos(pitch) of the state."""
    lvl = p[INT_LEVEL]
    inv_g = 1.0 / p[G]
    kdt = p[INT_GAIN] * dt if dt > 0.0 else 0.0
    # longitudinal: sigma_1's argument is -(b), b = q_x + term_x - (rate + 3 angle - 3 vel)
    qx = err[0] * inv_g - u1x
    bx = qx + terms[0] - (state[Q] + 3.0 * state[PITCH] - 3.0 * state[VX] * inv_g)
    inc_x = 0.0
    if kdt > 0.0 and not _windup(bx, p[LON0], qx):
        inc_x = kdt * qx
    # lateral: sigma_1's argument rate + 3 angle + 3 vel + q_y + term_y
    qy = err[1] * inv_g - u1y
    arg_y = state[P] + 3.0 * state[ROLL] + 3.0 * state[VY] * inv_g + qy + terms[1]
    inc_y = 0.0
    if kdt > 0.0 and not _windup(arg_y, p[LAT0], qy):
        inc_y = kdt * qy
    against = inc_x * ax + inc_y * ay
    push2 = ax * ax + ay * ay
    if against < 0.0 and push2 > 0.0:  # the collision avoidance pushes: not against it
        f = against / push2
        inc_x -= f * ax
        inc_y -= f * ay
    if recent > 0.0 and kdt > 0.0:  # (else untouched: bit for bit without avoidance)
        leak = math.exp(-INT_LEAK * recent * dt)
        keep = 1.0 - recent
        xi[k + IS_XX] = clamp(leak * xi[k + IS_XX] + keep * inc_x, -lvl, lvl)
        xi[k + IS_XY] = clamp(leak * xi[k + IS_XY] + keep * inc_y, -lvl, lvl)
    else:
        xi[k + IS_XX] = clamp(xi[k + IS_XX] + inc_x, -lvl, lvl)
        xi[k + IS_XY] = clamp(xi[k + IS_XY] + inc_y, -lvl, lvl)
    # altitude: thrust = (1 - a1 vz - sat(a2 e_z + term_z)) / tilt, clamped to its bounds
    if not z_on:
        xi[k + IS_XZ] = 0.0
        return
    qz = p[A2] * (state[Z] - alt_ref_m + err[2]) * inv_g
    bz = qz + terms[2]
    if kdt > 0.0 and not _windup(bz, p[ALT_SAT], qz):
        if tilt < 0.2:
            tilt = 0.2
        thrust = (1.0 - p[A1] * state[VZ] * inv_g - sat(bz, p[ALT_SAT])) / tilt
        # a larger xi_z lowers the thrust: none while it is at a bound the increment pushes
        if not ((thrust >= p[THRUST_MAX] and qz < 0.0) or (thrust <= p[THRUST_MIN] and qz > 0.0)):
            xi[k + IS_XZ] += kdt * qz
    xi[k + IS_XZ] = clamp(xi[k + IS_XZ], -lvl, lvl)


@jit
def vehicle_law_integral(state, err, alt_ref_m, yaw_ref_err, lead_n, cm_err_x, cm_err_y, p, out,
                         xi, k, dt, z_on, terms):
    """:func:`vehicle_law` with bounded integral action (``p[INT_LEVEL]`` > 0).

    The state ``xi[k:k+IS_LEN]`` is carried from step to step; ``dt`` is the time since
    the step that last advanced it (outside [INT_DT_MIN, INT_DT_MAX], e.g. 0 or NaN: the
    step only stores the state). :func:`observe` advances the disturbance
    observer, :func:`integral_terms` forms each loop's term (the position-error integrator
    plus the observer's compensation, clamped to [-L, L]), :func:`integrate` advances the
    integrators, and the law runs with the terms inside sigma_1 of (26)/(25) and inside
    the altitude saturation of (7), which bound them whatever they hold: every input keeps
    the paper's bound. ``terms`` (3,) receives them. With L = 0 the state is zeroed and
    the result is :func:`vehicle_law`'s, bit for bit. :func:`vehicle_law_avoid` with no
    avoidance."""
    vehicle_law_avoid(state, err, alt_ref_m, yaw_ref_err, lead_n, cm_err_x, cm_err_y, p, out,
                      xi, k, dt, z_on, terms, 0.0, 0.0, 0.0)


@jit(inline=True)
def vehicle_law_avoid(state, err, alt_ref_m, yaw_ref_err, lead_n, cm_err_x, cm_err_y, p, out,
                      xi, k, dt, z_on, terms, aw, ax, ay, pull_max=0.0):
    """:func:`vehicle_law_integral` with the collision-avoidance term (weight ``aw`` in
    [0, 1], push ``ax``, ``ay``: :func:`flightcore.step.avoidance`, as a position error).

    Inside sigma_1 of (26) / (25) the position term q becomes ``(1 - aw) q + a``: at
    ``aw`` = 1 (a neighbour at the minimum separation) the avoidance alone holds it, and
    sigma_1 bounds it whatever it is, so every input keeps the paper's bound. The integral
    terms stay (the observer's compensation of a wind is a force balance, not an
    objective); while the push acts the horizontal position-error integrators drop the part
    of their increment against it (:func:`integrate`), and the observer, which compares the measured acceleration with
    the one the commanded thrust and measured attitude explain, sees the avoidance's
    manoeuvre as commanded: nothing winds up against the push. ``pull_max``: the bound on
    the pull while the push acts (:func:`_inputs`; 0: none). ``aw = ax = ay = 0``:
    :func:`vehicle_law_integral` bit for bit."""
    u1x = leader_input(lead_n, cm_err_x, p)
    u1y = leader_input(lead_n, cm_err_y, p)
    if not p[INT_LEVEL] > 0.0:
        for j in range(IS_LEN):
            xi[k + j] = 0.0
        xi[k + IS_THRUST] = math.nan
        terms[0] = 0.0
        terms[1] = 0.0
        terms[2] = 0.0
        _inputs(state, err, alt_ref_m, yaw_ref_err, u1x, u1y, p, out, 0.0, 0.0, 0.0, aw, ax, ay, pull_max,
                math.cos(state[ROLL]) * math.cos(state[PITCH]))
        return
    if not INT_DT_MIN <= dt <= INT_DT_MAX:
        dt = 0.0  # no step yet, a stall, or a clock glitch: only store the state
    # the attitude's sines and cosines, once for the observer, the law and what it remembers
    sr, cr = math.sin(state[ROLL]), math.cos(state[ROLL])
    sp, cp = math.sin(state[PITCH]), math.cos(state[PITCH])
    tilt = cr * cp
    observe(state, p, xi, k, dt, z_on, sr, cr, sp, cp)
    # the push's recent weight: up with w at once, released at AVOID_MEMORY_S; only the
    # position-error integrators read it, so it is kept only while they are on (k_I > 0)
    recent = xi[k + IS_AW]
    if p[INT_GAIN] > 0.0:
        if recent > 0.0 and dt > 0.0:
            recent *= math.exp(-dt / AVOID_MEMORY_S)
            if recent < AVOID_MEMORY_MIN:  # (then the integrators are the rule's again, bit for bit)
                recent = 0.0
        if aw > recent:
            recent = aw
        xi[k + IS_AW] = recent
    integral_terms(p, xi, k, terms)
    integrate(state, err, alt_ref_m, u1x, u1y, p, xi, k, dt, z_on, terms, ax, ay, recent, tilt)
    integral_terms(p, xi, k, terms, 1.0 - aw)
    _inputs(state, err, alt_ref_m, yaw_ref_err, u1x, u1y, p, out, terms[0], terms[1], terms[2], aw, ax, ay, pull_max,
            tilt)
    remember(state, out[0], p, xi, k, sr, cr, sp, cp)


@jit
def reference_at(t, times, values):
    """Piecewise-constant schedule: the last ``values[k]`` with ``times[k] <= t`` (values[0] before)."""
    k = 0
    for m in range(times.shape[0]):
        if times[m] <= t:
            k = m
    return values[k]
