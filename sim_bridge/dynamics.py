"""Vehicle dynamics: the paper's normalised model (1)-(6) and a physical SI quadrotor.

Pure functions ``step(state, control, dt) -> state`` (fixed-step RK4, control held
constant over the step: zero-order hold), compiled with numba where available. State
layout is :mod:`flightcore.law`'s: paper frame (x north, y east, z up), 12 floats.

Normalised model (``MODEL_PAPER``): eqs (1)-(6) exactly, thrust in weights, unit inertia,
g = 1; the angular states 9-11 are Euler-angle rates.

SI model (``MODEL_SI``): rigid body of mass m and diagonal inertia J under gravity g, with
the full Z-Y-X rotation, body rates p, q, r (states 9-11) with Euler kinematics and
gyroscopic coupling, four rotors in an X layout whose forces are clipped to
[0, f_max] after mixing, and linear drag against the air (wind). With m = 1, g = 1, J = I,
no drag and wide rotor limits it reduces to the normalised model up to second-order
terms in the angles (tests check the agreement).

The ground plane z = 0 holds a vehicle at rest until its thrust exceeds its weight.
"""

from __future__ import annotations

import math

import numpy as np

from flightcore import law
from flightcore._compile import jit

MODEL_PAPER = 0
MODEL_SI = 1

# ---- packed SI vehicle parameters
MASS, JX, JY, JZ, GRAV, DRAG, ARM, YAWC, FMAX = range(9)
N_VEHICLE = 9


@jit
def deriv_paper(s, u, ds):
    """Time derivative of eqs (1)-(6). u = (F_T weights, tau_roll, tau_pitch, tau_yaw)."""
    f = u[0]
    sr, cr = math.sin(s[3]), math.cos(s[3])
    sp, cp = math.sin(s[4]), math.cos(s[4])
    ds[0] = s[6]
    ds[1] = s[7]
    ds[2] = s[8]
    ds[3] = s[9]
    ds[4] = s[10]
    ds[5] = s[11]
    ds[6] = -f * sp
    ds[7] = f * cp * sr
    ds[8] = f * cp * cr - 1.0
    ds[9] = u[1]
    ds[10] = u[2]
    ds[11] = u[3]


@jit
def mix_x(u, vp, out):
    """Normalised command -> applied (thrust N, torques N m) through a clipped X mixer.

    u is (F_T weights, tau_roll, tau_pitch, tau_yaw rad/s^2); the desired force and torques
    are m g F_T and J tau. Rotor forces f_k = thrust/4 +- roll/(4 l') +- pitch/(4 l') +- yaw/(4 c),
    with l' = arm / sqrt(2), are clipped to [0, f_max] and mapped back.
    """
    thrust = vp[MASS] * vp[GRAV] * u[0]
    tx, ty, tz = vp[JX] * u[1], vp[JY] * u[2], vp[JZ] * u[3]
    lp = vp[ARM] / math.sqrt(2.0)
    c = vp[YAWC]
    # rotors: 0 front-right, 1 rear-left, 2 front-left, 3 rear-right (ArduPilot X order)
    sx = (-1.0, 1.0, 1.0, -1.0)
    sy = (1.0, -1.0, 1.0, -1.0)
    sz = (1.0, 1.0, -1.0, -1.0)
    t_out = 0.0
    x_out = 0.0
    y_out = 0.0
    z_out = 0.0
    for k in range(4):
        fk = thrust / 4.0 + sx[k] * tx / (4.0 * lp) + sy[k] * ty / (4.0 * lp) + sz[k] * tz / (4.0 * c)
        if fk < 0.0:
            fk = 0.0
        elif fk > vp[FMAX]:
            fk = vp[FMAX]
        t_out += fk
        x_out += sx[k] * lp * fk
        y_out += sy[k] * lp * fk
        z_out += sz[k] * c * fk
    out[0] = t_out
    out[1] = x_out
    out[2] = y_out
    out[3] = z_out


@jit
def deriv_si(s, w, vp, wind, ds):
    """Time derivative of the SI model. w = applied (thrust N, torques N m), wind (3,) m/s paper frame."""
    m = vp[MASS]
    sr, cr = math.sin(s[3]), math.cos(s[3])
    sp, cp = math.sin(s[4]), math.cos(s[4])
    sy, cy = math.sin(s[5]), math.cos(s[5])
    # body z (down) axis of R_ned_from_frd = Rz(yaw) Ry(pitch) Rx(roll), third column
    bx = cy * sp * cr + sy * sr
    by = sy * sp * cr - cy * sr
    bz = cp * cr
    a = w[0] / m
    cd = vp[DRAG] / m
    ds[0] = s[6]
    ds[1] = s[7]
    ds[2] = s[8]
    # thrust acts along -body z (NED); z up is -z_ned
    ds[6] = -a * bx - cd * (s[6] - wind[0])
    ds[7] = -a * by - cd * (s[7] - wind[1])
    ds[8] = a * bz - vp[GRAV] - cd * (s[8] - wind[2])
    p, q, r = s[9], s[10], s[11]
    tp = sp / cp
    ds[3] = p + (q * sr + r * cr) * tp
    ds[4] = q * cr - r * sr
    ds[5] = (q * sr + r * cr) / cp
    jx, jy, jz = vp[JX], vp[JY], vp[JZ]
    ds[9] = (w[1] - (jz - jy) * q * r) / jx
    ds[10] = (w[2] - (jx - jz) * p * r) / jy
    ds[11] = (w[3] - (jy - jx) * p * q) / jz


@jit
def ground_contact(s, lift, weight):
    """Hold a vehicle on the ground plane z = 0 while its vertical lift does not exceed its weight.

    A vehicle at rest sits level: velocities, roll, pitch and angular rates are zeroed.
    """
    if s[2] <= 0.0:
        s[2] = 0.0
        if lift <= weight:
            for k in (3, 4, 6, 7, 8, 9, 10, 11):
                s[k] = 0.0
        elif s[8] < 0.0:
            s[8] = 0.0


@jit
def rk4_step(model, s, u, vp, wind, dt, k1, k2, k3, k4, tmp, w):
    """Advance state ``s`` (12,) in place by one RK4 step of ``dt`` seconds, input held.

    k1..k4, tmp are (12,) scratch arrays and w a (4,) scratch for the mixer output.
    """
    if model == MODEL_PAPER:
        deriv_paper(s, u, k1)
        for k in range(12):
            tmp[k] = s[k] + 0.5 * dt * k1[k]
        deriv_paper(tmp, u, k2)
        for k in range(12):
            tmp[k] = s[k] + 0.5 * dt * k2[k]
        deriv_paper(tmp, u, k3)
        for k in range(12):
            tmp[k] = s[k] + dt * k3[k]
        deriv_paper(tmp, u, k4)
        lift = u[0] * math.cos(s[3]) * math.cos(s[4])
        weight = 1.0
    else:
        mix_x(u, vp, w)
        deriv_si(s, w, vp, wind, k1)
        for k in range(12):
            tmp[k] = s[k] + 0.5 * dt * k1[k]
        deriv_si(tmp, w, vp, wind, k2)
        for k in range(12):
            tmp[k] = s[k] + 0.5 * dt * k2[k]
        deriv_si(tmp, w, vp, wind, k3)
        for k in range(12):
            tmp[k] = s[k] + dt * k3[k]
        deriv_si(tmp, w, vp, wind, k4)
        lift = w[0] * math.cos(s[3]) * math.cos(s[4])
        weight = vp[MASS] * vp[GRAV]
    for k in range(12):
        s[k] += dt / 6.0 * (k1[k] + 2.0 * k2[k] + 2.0 * k3[k] + k4[k])
    ground_contact(s, lift, weight)


# the Taylor coefficients of sine and cosine (Horner form: a multiply-add per term, no division)
_S3, _S5, _S7, _S9, _S11 = -1.0 / 6.0, 1.0 / 120.0, -1.0 / 5040.0, 1.0 / 362880.0, -1.0 / 39916800.0
_C2, _C4, _C6, _C8, _C10 = -0.5, 1.0 / 24.0, -1.0 / 720.0, 1.0 / 40320.0, -1.0 / 3628800.0


@jit(fma=True)
def _sincos_series(d):
    """(sin d, cos d) by their Taylor series to the sixth term: truncation below 1.3e-16 for
    |d| <= 0.25 (within 2 ulp of libm there). (Coefficients, not divisions: a division costs several multiplications,
    and the lanes' step takes twelve of these series.)"""
    d2 = d * d
    s = d + d * d2 * (_S3 + d2 * (_S5 + d2 * (_S7 + d2 * (_S9 + d2 * _S11))))
    c = 1.0 + d2 * (_C2 + d2 * (_C4 + d2 * (_C6 + d2 * (_C8 + d2 * _C10))))
    return s, c


@jit(fma=True)
def _sincos_small(d):
    """(sin d, cos d) by Taylor series: three terms for |d| <= 0.01 (truncation below 2e-18,
    the usual case: d is a rate times a 1 ms step), six for |d| <= 0.25 (below 1.3e-16),
    else libm."""
    d2 = d * d
    if d2 <= 1e-4:
        s = d + d * d2 * (_S3 + d2 * _S5)
        c = 1.0 + d2 * (_C2 + d2 * (_C4 + d2 * _C6))
    elif d2 <= 0.0625:
        s, c = _sincos_series(d)
    else:
        s = math.sin(d)
        c = math.cos(d)
    return s, c


@jit
def paper_trig(s, trig):
    """trig <- (sin roll, cos roll, sin pitch, cos pitch) of state s, exactly."""
    trig[0] = math.sin(s[3])
    trig[1] = math.cos(s[3])
    trig[2] = math.sin(s[4])
    trig[3] = math.cos(s[4])


@jit(fma=True, inline=True)
def _sincos_stage(d, series_only):
    """(sin d, cos d) of a stage angle increment: the six-term series (``series_only``),
    else :func:`_sincos_small`."""
    if series_only:
        return _sincos_series(d)
    return _sincos_small(d)


@jit(fma=True, inline=True)
def _paper_rk4_lane(h, f, tr, tp, ty, x, y, z, roll, pitch, yaw, vx, vy, vz, wr, wp, wy, sr, cr, sp, cp,
                    series_only):
    """One classical RK4 step of eqs (1)-(6) in closed form, on scalars: the one source of
    :func:`rk4_step_paper` (one vehicle) and :func:`paper_rk4_blocks` (lanes of vehicles).

    Input (f, tr, tp, ty) held; state x .. wy; (sr, cr, sp, cp) the sines and cosines of
    roll and pitch. Returns the new state (12 values, state order) and the new
    (sr, cr, sp, cp). With the input held, the attitude is a double integrator: RK4 is
    exact on it, and the stage angles are phi + d_k with small d_k (d2 = h w / 2,
    d3 = h w / 2 + h^2 tau / 4, d4 = h w + h^2 tau / 2). Their sines and cosines come
    from the angle-addition formulas with a short series for the small d_k, so a step
    needs no libm call. The translational stages depend only on the stage attitude, so
    v' = v + h/6 (a1 + 2 a2 + 2 a3 + a4) and p' = p + h v + h^2/6 (a1 + a2 + a3).
    ``series_only`` (a constant where the lanes are vectorised): the six-term series for
    every d_k, valid while |d_k| <= 0.25 (:func:`series_fits`); else :func:`_sincos_small`
    picks the series or libm."""
    d2r = 0.5 * h * wr
    d2p = 0.5 * h * wp
    d3r = 0.5 * h * wr + 0.25 * h * h * tr
    d3p = 0.5 * h * wp + 0.25 * h * h * tp
    d4r = h * wr + 0.5 * h * h * tr
    d4p = h * wp + 0.5 * h * h * tp
    s2r, c2r = _sincos_stage(d2r, series_only)
    s2p, c2p = _sincos_stage(d2p, series_only)
    s3r, c3r = _sincos_stage(d3r, series_only)
    s3p, c3p = _sincos_stage(d3p, series_only)
    s4r, c4r = _sincos_stage(d4r, series_only)
    s4p, c4p = _sincos_stage(d4p, series_only)
    # stage 1, and stages 2..4 via angle addition
    a1x = -f * sp
    a1y = f * cp * sr
    a1z = f * cp * cr - 1.0
    sr2, cr2 = sr * c2r + cr * s2r, cr * c2r - sr * s2r
    sp2, cp2 = sp * c2p + cp * s2p, cp * c2p - sp * s2p
    sr3, cr3 = sr * c3r + cr * s3r, cr * c3r - sr * s3r
    sp3, cp3 = sp * c3p + cp * s3p, cp * c3p - sp * s3p
    sr4, cr4 = sr * c4r + cr * s4r, cr * c4r - sr * s4r
    sp4, cp4 = sp * c4p + cp * s4p, cp * c4p - sp * s4p
    a2x, a2y, a2z = -f * sp2, f * cp2 * sr2, f * cp2 * cr2 - 1.0
    a3x, a3y, a3z = -f * sp3, f * cp3 * sr3, f * cp3 * cr3 - 1.0
    a4x, a4y, a4z = -f * sp4, f * cp4 * sr4, f * cp4 * cr4 - 1.0
    hh6 = h * h / 6.0
    hh2 = 0.5 * h * h
    return (x + (h * vx + hh6 * (a1x + a2x + a3x)),
            y + (h * vy + hh6 * (a1y + a2y + a3y)),
            z + (h * vz + hh6 * (a1z + a2z + a3z)),
            roll + (h * wr + hh2 * tr),
            pitch + (h * wp + hh2 * tp),
            yaw + (h * wy + hh2 * ty),
            vx + h / 6.0 * (a1x + 2.0 * a2x + 2.0 * a3x + a4x),
            vy + h / 6.0 * (a1y + 2.0 * a2y + 2.0 * a3y + a4y),
            vz + h / 6.0 * (a1z + 2.0 * a2z + 2.0 * a3z + a4z),
            wr + h * tr, wp + h * tp, wy + h * ty,
            sr4, cr4, sp4, cp4)


@jit
def series_fits(h, wr, wp, tr, tp):
    """Every stage angle increment d_k of a step of ``h`` s at rates wr, wp and angular
    accelerations tr, tp (roll, pitch) is within the six-term series' range (|d| <= 0.25;
    NaN: no)."""
    hh2 = 0.5 * h * h
    return abs(h * wr) + hh2 * abs(tr) <= 0.25 and abs(h * wp) + hh2 * abs(tp) <= 0.25


@jit(fma=True)
def rk4_step_paper(s, u, dt, trig):
    """One classical RK4 step of eqs (1)-(6), in closed form (:func:`_paper_rk4_lane`);
    ``trig`` carries the sines and cosines of roll and pitch from step to step (refresh
    with :func:`paper_trig`). The same numbers as :func:`rk4_step` up to rounding (tests
    check 1e-12). Returns False when the ground plane altered the attitude (refresh ``trig``).
    """
    lift = u[0] * trig[1] * trig[3]
    r = _paper_rk4_lane(dt, u[0], u[1], u[2], u[3], s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7], s[8],
                        s[9], s[10], s[11], trig[0], trig[1], trig[2], trig[3], False)
    s[0], s[1], s[2], s[3], s[4], s[5] = r[0], r[1], r[2], r[3], r[4], r[5]
    s[6], s[7], s[8], s[9], s[10], s[11] = r[6], r[7], r[8], r[9], r[10], r[11]
    trig[0], trig[1], trig[2], trig[3] = r[12], r[13], r[14], r[15]
    if s[2] <= 0.0:
        ground_contact(s, lift, 1.0)
        return False
    return True


LANES = 4  # vehicles a step of paper_rk4_blocks advances together (one AVX2 vector of float64)
_Z_U = 12  # rows of the lanes' block: 12 states, 4 inputs, 4 trig, the lift
_Z_TRIG = 16
_Z_LIFT = 20
_Z_LEN = 21


@jit(fma=True, nrt=True)
def paper_rk4_blocks(states, inputs, lo, hi, n_steps, dt, g0, out_every, sample0, out_states, out_inputs):
    """Advance vehicles ``lo:hi`` of ``states`` (R, N, 12), flattened (index r N + i), by
    ``n_steps`` RK4 steps of the paper model with their ``inputs`` (R, N, 4) held: what
    :func:`rk4_step_paper` does to each, :data:`LANES` vehicles at a time.

    The lanes' states live in one local block, columns per vehicle, whose layout the
    compiler knows, so a step of the lanes compiles to vector instructions (2.4x a vehicle
    at a time, measured). A vehicle whose stage angles leave the series' range
    (:func:`series_fits`), e.g. a fast tumble, takes that step with :func:`rk4_step_paper`
    instead (its lane's vector result is discarded: no vehicle's numbers depend on the
    vehicles beside it in its block); a lane on the ground plane gets :func:`ground_contact`
    and exact sines and cosines. Samples as the kernel records them: before global step ``g0 + st`` when it is
    a multiple of ``out_every``, into ``out_states[step // out_every - sample0]`` (S, R, N,
    12) and ``out_inputs`` (S, R, N, 4) if within them."""
    n_veh = states.shape[1]
    zb = np.empty((_Z_LEN, LANES))
    s1 = np.empty(12)
    t1 = np.empty(4)
    u1 = np.empty(4)
    zs = np.empty((16, LANES))  # the lanes stepped alone: state and trig
    fit = np.zeros(LANES, dtype=np.int64)
    n_samples = out_states.shape[0]
    for b0 in range(lo, hi, LANES):
        nl = hi - b0 if hi - b0 < LANES else LANES
        for ln in range(LANES):  # a short block repeats its first vehicle in the spare lanes
            idx = b0 + ln if ln < nl else b0
            r = idx // n_veh
            i = idx - r * n_veh
            for k in range(12):
                zb[k, ln] = states[r, i, k]
            for k in range(4):
                zb[_Z_U + k, ln] = inputs[r, i, k]
            zb[_Z_TRIG, ln] = math.sin(zb[3, ln])
            zb[_Z_TRIG + 1, ln] = math.cos(zb[3, ln])
            zb[_Z_TRIG + 2, ln] = math.sin(zb[4, ln])
            zb[_Z_TRIG + 3, ln] = math.cos(zb[4, ln])
        nxt = ((g0 + out_every - 1) // out_every) * out_every  # next sampled step
        for st in range(n_steps):
            if g0 + st == nxt:
                nxt += out_every
                smp = (g0 + st) // out_every - sample0
                if 0 <= smp < n_samples:
                    for ln in range(nl):
                        idx = b0 + ln
                        r = idx // n_veh
                        i = idx - r * n_veh
                        for k in range(12):
                            out_states[smp, r, i, k] = zb[k, ln]
                        for k in range(4):
                            out_inputs[smp, r, i, k] = zb[_Z_U + k, ln]
            # a lane whose stage angles leave the series' range steps alone (first, into zs),
            # so that no vehicle's numbers depend on the vehicles beside it in its block
            for ln in range(nl):
                fit[ln] = 1 if series_fits(dt, zb[9, ln], zb[10, ln], zb[_Z_U + 1, ln], zb[_Z_U + 2, ln]) else 0
                if fit[ln] == 0:
                    for k in range(12):
                        s1[k] = zb[k, ln]
                    for k in range(4):
                        t1[k] = zb[_Z_TRIG + k, ln]
                        u1[k] = zb[_Z_U + k, ln]
                    if not rk4_step_paper(s1, u1, dt, t1):
                        paper_trig(s1, t1)
                    for k in range(12):
                        zs[k, ln] = s1[k]
                    for k in range(4):
                        zs[12 + k, ln] = t1[k]
            for ln in range(LANES):  # the lanes' step (vector instructions); spare lanes too
                zb[_Z_LIFT, ln] = zb[_Z_U, ln] * zb[_Z_TRIG + 1, ln] * zb[_Z_TRIG + 3, ln]
                r = _paper_rk4_lane(dt, zb[_Z_U, ln], zb[_Z_U + 1, ln], zb[_Z_U + 2, ln], zb[_Z_U + 3, ln],
                                    zb[0, ln], zb[1, ln], zb[2, ln], zb[3, ln], zb[4, ln], zb[5, ln],
                                    zb[6, ln], zb[7, ln], zb[8, ln], zb[9, ln], zb[10, ln], zb[11, ln],
                                    zb[_Z_TRIG, ln], zb[_Z_TRIG + 1, ln], zb[_Z_TRIG + 2, ln],
                                    zb[_Z_TRIG + 3, ln], True)
                for k in range(12):
                    zb[k, ln] = r[k]
                for k in range(4):
                    zb[_Z_TRIG + k, ln] = r[12 + k]
            for ln in range(nl):
                if fit[ln] == 0:
                    for k in range(12):
                        zb[k, ln] = zs[k, ln]
                    for k in range(4):
                        zb[_Z_TRIG + k, ln] = zs[12 + k, ln]
                elif zb[2, ln] <= 0.0:  # on the ground plane, as rk4_step_paper
                    for k in range(12):
                        s1[k] = zb[k, ln]
                    ground_contact(s1, zb[_Z_LIFT, ln], 1.0)
                    paper_trig(s1, t1)
                    for k in range(12):
                        zb[k, ln] = s1[k]
                    for k in range(4):
                        zb[_Z_TRIG + k, ln] = t1[k]
        for ln in range(nl):
            idx = b0 + ln
            r = idx // n_veh
            i = idx - r * n_veh
            for k in range(12):
                states[r, i, k] = zb[k, ln]


FAILSAFE_THRUST_WEIGHTS = 0.9
FAILSAFE_KP = 4.0  # 1/s^2 on roll and pitch, rad -> rad/s^2 (critically damped with KD = 4)
FAILSAFE_KD = 4.0  # 1/s on the angular rates
FAILSAFE_TAU_MAX = 2.0  # rad/s^2


@jit
def failsafe_input(state, out):
    """The bridge's failsafe when a companion is lost, for one vehicle: ``out`` (4,) =
    (0.9 weights, tau_roll, tau_pitch, tau_yaw rad/s^2) with tau = -KP angle - KD rate for
    roll/pitch, -KD rate for yaw: it levels, stops turning and sinks slowly (the ground
    plane then holds it). Returns ``out``."""
    lim = FAILSAFE_TAU_MAX
    out[0] = FAILSAFE_THRUST_WEIGHTS
    out[1] = law.clamp(-FAILSAFE_KP * state[3] - FAILSAFE_KD * state[9], -lim, lim)
    out[2] = law.clamp(-FAILSAFE_KP * state[4] - FAILSAFE_KD * state[10], -lim, lim)
    out[3] = law.clamp(-FAILSAFE_KD * state[11], -lim, lim)
    return out


def step(state: np.ndarray, control: np.ndarray, dt: float, model: int = MODEL_PAPER,
         vehicle: np.ndarray | None = None, wind: np.ndarray | None = None) -> np.ndarray:
    """Pure ``step(state, control, dt) -> new state`` for one vehicle (convenience wrapper)."""
    s = np.array(state, dtype=float).copy()
    vp = np.zeros(N_VEHICLE) if vehicle is None else np.asarray(vehicle, dtype=float)
    wd = np.zeros(3) if wind is None else np.asarray(wind, dtype=float)
    scratch = [np.zeros(12) for _ in range(5)]
    rk4_step(model, s, np.asarray(control, dtype=float), vp, wd, float(dt), *scratch, np.zeros(4))
    return s


@jit(nrt=True)
def integrate_fleet(states, inputs, n_steps, dt, model, vp, wind):
    """Advance every vehicle of ``states`` (N, 12) in place by ``n_steps`` RK4 steps of ``dt``
    with its inputs (N, 4) held (zero-order hold); wind (N, 3) m/s for the SI model."""
    k1 = np.zeros(12)
    k2 = np.zeros(12)
    k3 = np.zeros(12)
    k4 = np.zeros(12)
    tmp = np.zeros(12)
    w = np.zeros(4)
    for i in range(states.shape[0]):
        for _ in range(n_steps):
            rk4_step(model, states[i], inputs[i], vp, wind[i], dt, k1, k2, k3, k4, tmp, w)
