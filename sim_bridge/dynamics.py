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


def step(state: np.ndarray, control: np.ndarray, dt: float, model: int = MODEL_PAPER,
         vehicle: np.ndarray | None = None, wind: np.ndarray | None = None) -> np.ndarray:
    """Pure ``step(state, control, dt) -> new state`` for one vehicle (convenience wrapper)."""
    s = np.array(state, dtype=float).copy()
    vp = np.zeros(N_VEHICLE) if vehicle is None else np.asarray(vehicle, dtype=float)
    wd = np.zeros(3) if wind is None else np.asarray(wind, dtype=float)
    scratch = [np.zeros(12) for _ in range(5)]
    rk4_step(model, s, np.asarray(control, dtype=float), vp, wd, float(dt), *scratch, np.zeros(4))
    return s


@jit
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
