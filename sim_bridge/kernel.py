"""Fused batch kernel: digital controller (ZOH) + RK4 physics for many runs x vehicles.

One call advances ``n_ticks`` controller periods. Each period: (1) every vehicle of every
run computes its inputs from a snapshot of the measured states with
:func:`flightcore.law.vehicle_inputs` (the one control law), in parallel; (2) every
vehicle integrates ``steps_per_tick`` RK4 physics steps with its inputs held, in
parallel, writing output samples as it goes.
"""

from __future__ import annotations

import numpy as np

from flightcore import law
from flightcore._compile import jit, prange

from . import dynamics


@jit(parallel=True)
def advance(states, inputs, meas, noise, wind, tick0, n_ticks, steps_per_tick, dt, model, vp,
            slots, indptr, indices, weights, leader, lead_scale, active, ref_t, ref_x, ref_y, ref_z, ref_yaw,
            p, out_every, sample0, out_states, out_inputs):
    """Advance ``states`` (R, N, 12) in place by ``n_ticks`` controller periods.

    inputs : (R, N, 4) held inputs (updated each tick); meas : (R, N, 12) scratch for the
    measured states; noise : (n_ticks, R, N, 12) measurement noise or shape (0, ...) for
    none; wind : (n_ticks, R, N, 3) wind, or shape (0, ...); tick0 : global index of the
    first tick; lead_scale : N of eq (58) for the whole fleet (graphs.leader_scale), scaled
    by the live fraction when vehicles drop out; active : (R, N) 1 where the vehicle flies under control (0: motors off);
    ref_* : piecewise-constant reference schedule (CM x, y; altitude; leader yaw);
    out_every : physics steps between output samples; sample0 : global index of
    out_states[0]; out_states (S, R, N, 12) / out_inputs (S, R, N, 4) receive samples.
    """
    n_runs, n_veh = states.shape[0], states.shape[1]
    total = n_runs * n_veh
    have_noise = noise.shape[0] > 0
    have_wind = wind.shape[0] > 0
    n_samples = out_states.shape[0]
    # per-vehicle scratch, allocated once per call: no allocation inside the tick loop
    scratch = np.zeros((total, 5, 12))
    small = np.zeros((total, 4, 4))
    wd_all = np.zeros((total, 3))
    for tk in range(n_ticks):
        gtick = tick0 + tk
        t = gtick * steps_per_tick * dt
        cx = law.reference_at(t, ref_t, ref_x)
        cy = law.reference_at(t, ref_t, ref_y)
        alt = law.reference_at(t, ref_t, ref_z)
        yref = law.reference_at(t, ref_t, ref_yaw)
        # measured states (sensor noise) and the leader's CM estimate per run
        for idx in prange(total):
            r = idx // n_veh
            i = idx % n_veh
            for k in range(12):
                meas[r, i, k] = states[r, i, k]
                if have_noise:
                    meas[r, i, k] += noise[tk, r, i, k]
        for idx in prange(total):
            r = idx // n_veh
            i = idx % n_veh
            if active[r, i] == 0:
                inputs[r, i, 0] = 0.0
                inputs[r, i, 1] = 0.0
                inputs[r, i, 2] = 0.0
                inputs[r, i, 3] = 0.0
                continue
            cmx = 0.0
            cmy = 0.0
            n_act = 0
            if i == leader:
                # the leader averages the broadcast positions of every live vehicle
                for j in range(n_veh):
                    if active[r, j] != 0:
                        cmx += meas[r, j, 0]
                        cmy += meas[r, j, 1]
                        n_act += 1
                cmx /= max(n_act, 1)
                cmy /= max(n_act, 1)
            law.vehicle_inputs(i, meas[r], slots, indptr, indices, weights, leader,
                               lead_scale * n_act / n_veh,
                               cx, cy, cmx, cmy, alt, yref, p, inputs[r, i],
                               small[idx, 0], small[idx, 1], small[idx, 2])
        for idx in prange(total):
            r = idx // n_veh
            i = idx % n_veh
            k1 = scratch[idx, 0]
            k2 = scratch[idx, 1]
            k3 = scratch[idx, 2]
            k4 = scratch[idx, 3]
            tmp = scratch[idx, 4]
            w = small[idx, 3]
            wd = wd_all[idx]
            if have_wind:
                wd[0] = wind[tk, r, i, 0]
                wd[1] = wind[tk, r, i, 1]
                wd[2] = wind[tk, r, i, 2]
            s = states[r, i]
            u = inputs[r, i]
            trig = small[idx, 2]  # (sin, cos) of roll and pitch for the paper fast path
            if model == dynamics.MODEL_PAPER:
                dynamics.paper_trig(s, trig)
            for st in range(steps_per_tick):
                gstep = gtick * steps_per_tick + st
                if gstep % out_every == 0:
                    smp = gstep // out_every - sample0
                    if 0 <= smp < n_samples:
                        for k in range(12):
                            out_states[smp, r, i, k] = s[k]
                        for k in range(4):
                            out_inputs[smp, r, i, k] = u[k]
                if model == dynamics.MODEL_PAPER:
                    if not dynamics.rk4_step_paper(s, u, dt, trig):
                        dynamics.paper_trig(s, trig)
                else:
                    dynamics.rk4_step(model, s, u, vp, wd, dt, k1, k2, k3, k4, tmp, w)
