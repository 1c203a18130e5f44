"""Fused batch kernel: digital controllers (ZOH), their radio, and RK4 physics, for many
runs x vehicles.

One call advances ``n_ticks`` controller periods. Each period:

1. measured states = true states + sensor noise;
2. with the ideal link, every vehicle's neighbour table receives the measured state of
   every vehicle it tracks, stamped now (the paper's assumption);
3. every vehicle computes its inputs with :func:`flightcore.step.vehicle_step` (the one
   per-vehicle law step, also the companion's) from its own neighbour table; faults
   replace them (the bridge's failsafe, motors off);
4. with the radio link, each vehicle's companion broadcasts what is due (the companion's
   schedule: LOCAL_POSITION_NED + ATTITUDE at ``BCAST_RATE`` in its slot, HEARTBEAT,
   POSITION_TARGET, health, GLOBAL_POSITION_INT and SYS_STATUS at 1 Hz), each frame goes on air with the channel-access
   probability of its sender, and reaches each tracking receiver in range unless lost
   (independent and Gilbert-Elliott per link); a delivered broadcast is stamped with the
   receiver's clock as the companion stamps it;
5. every vehicle integrates ``steps_per_tick`` RK4 steps with its inputs held, writing
   output samples as it goes.

Parallel over vehicles within each phase; every random draw of the radio comes from a
counter-based generator keyed by (run seed, link, frame), so a run's result depends on its
seed only, not on threads, chunking or which other runs share the call.
"""

from __future__ import annotations


import numpy as np

from flightcore import law, step
from flightcore._compile import JIT_ENABLED, jit, prange

from . import dynamics

# ---- fault kinds (scenario [[faults]] kind -> code)
FAULT_COMPANION_LOST = 1  # the bridge's failsafe flies the vehicle; it broadcasts nothing
FAULT_RADIO_SILENT = 2  # it flies its law, nobody hears it
FAULT_MOTOR_OFF = 4  # zero thrust and torques; its companion runs on
FAULT_KINDS = {"companion-lost": FAULT_COMPANION_LOST, "radio-silent": FAULT_RADIO_SILENT,
               "motor-off": FAULT_MOTOR_OFF}

# ---- per-run radio parameters rp (R, RP_LEN)
RP_LOSS, RP_PGB, RP_PBG, RP_LGOOD, RP_LBAD, RP_RANGE = range(6)
RP_LEN = 6

# ---- broadcast schedule: message kinds and their state bc (R, N, BC_LEN), next due ms
BC_POS, BC_HB, BC_TARGET, BC_HEALTH, BC_GLOBAL, BC_BATT = range(6)  # GLOBAL_POSITION_INT, SYS_STATUS
BC_LEN = 6
BC_UNSET = -1  # not yet scheduled (before the companion's first step)
HEALTH_FRAMES = 3  # NAMED_VALUE_INT SIG_DROP, BAD_FRM, VAL_DROP

# ---- transmissions of a tick, tx (R, N): bits for the frames receivers read, and the
# count of the others (POSITION_TARGET, health) from bit TX_OTHER_SHIFT on; those only
# step the receivers' loss chains, as they do on the emulated medium
TX_LPN, TX_ATT, TX_HB = 1, 2, 4
TX_OTHER_SHIFT = 4
FRAMES_PER_TICK = 32  # frame ids per sender and tick for the generator keys (4 per message kind)

# ---- radio counters (R, N, CNT_LEN)
CNT_OFFERED, CNT_ON_AIR, CNT_IN_RANGE, CNT_DELIVERED = range(4)
CNT_LEN = 4

# counter-based generator streams
_S_ACCESS, _S_GE, _S_GE_LOSS, _S_LOSS = 1, 2, 3, 4
_GOLDEN = 0x9E3779B97F4A7C15
_M1 = 0xBF58476D1CE4E5B9
_M2 = 0x94D049BB133111EB
_MASK = (1 << 64) - 1
_TO_UNIT = 1.0 / 9007199254740992.0  # 2^-53


def _uniform_py(seed, stream, a, b):
    """Uniform [0, 1) from (seed, stream, a, b): splitmix64 finalisers, Python ints."""
    def mix(z):
        z = ((z ^ (z >> 30)) * _M1) & _MASK
        z = ((z ^ (z >> 27)) * _M2) & _MASK
        return z ^ (z >> 31)

    z = mix((int(seed) + _GOLDEN * (int(stream) + 1)) & _MASK)
    z = mix(z ^ (int(a) & _MASK))
    z = mix(z ^ (int(b) & _MASK))
    return (z >> 11) * _TO_UNIT


def _uniform_nb(seed, stream, a, b):  # pragma: no cover - compiled
    z = np.uint64(seed) + np.uint64(_GOLDEN) * np.uint64(stream + 1)
    for v in (np.uint64(0), np.uint64(a), np.uint64(b)):
        z = z ^ v
        z = (z ^ (z >> np.uint64(30))) * np.uint64(_M1)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(_M2)
        z = z ^ (z >> np.uint64(31))
    return float(z >> np.uint64(11)) * _TO_UNIT


uniform = jit(_uniform_nb) if JIT_ENABLED else _uniform_py


@jit(inline=True)
def fault_flags(i, t, fptr, ft0, ft1, fkind):
    """Bits of the faults active on vehicle ``i`` at ``t`` (CSR of faults by vehicle)."""
    f = 0
    for k in range(fptr[i], fptr[i + 1]):
        if ft0[k] <= t < ft1[k]:
            f |= fkind[k]
    return f


@jit
def _due(bc, k, t_ms, period_ms, offset_ms, slots_on):
    """The companion's broadcast schedule (``Companion._due``): True if message kind ``k``
    goes out at ``t_ms``; updates ``bc[k]`` (next due time, ms)."""
    nxt = bc[k]
    if nxt == BC_UNSET and slots_on and offset_ms > 0:
        bc[k] = t_ms + offset_ms
        return False
    if nxt != BC_UNSET and t_ms < nxt:
        return False
    if nxt != BC_UNSET and nxt + period_ms > t_ms:
        bc[k] = nxt + period_ms
    else:
        bc[k] = t_ms + period_ms
    return True


@jit
def _write_pose(table, r, e, meas, j, t, lpn, att):
    """Entry ``e`` of run ``r`` receives vehicle ``j``'s measured state, stamped ``t``."""
    if lpn:
        table[r, e, step.NB_X] = meas[r, j, 0]
        table[r, e, step.NB_Y] = meas[r, j, 1]
        table[r, e, step.NB_Z] = meas[r, j, 2]
        table[r, e, step.NB_VX] = meas[r, j, 6]
        table[r, e, step.NB_VY] = meas[r, j, 7]
        table[r, e, step.NB_VZ] = meas[r, j, 8]
        table[r, e, step.NB_TPOS] = t
    if att:
        table[r, e, step.NB_YAW] = meas[r, j, 5]
        table[r, e, step.NB_YAWRATE] = meas[r, j, 11]
        table[r, e, step.NB_TATT] = t


@jit
def _frame_lost(rp, seed, ge, e, frame):
    """Per-link fate of one frame on entry ``e``'s link: Gilbert-Elliott chain stepped first
    (``ge`` its state, 1 = bad), then the independent draw. True if lost."""
    lost = False
    if rp[RP_PGB] > 0.0:
        u = uniform(seed, _S_GE, e, frame)
        if ge[e] == 0:
            if u < rp[RP_PGB]:
                ge[e] = 1
        elif u < rp[RP_PBG]:
            ge[e] = 0
        lvl = rp[RP_LBAD] if ge[e] == 1 else rp[RP_LGOOD]
        if lvl > 0.0 and uniform(seed, _S_GE_LOSS, e, frame) < lvl:
            lost = True
    if rp[RP_LOSS] > 0.0 and uniform(seed, _S_LOSS, e, frame) < rp[RP_LOSS]:
        lost = True
    return lost


@jit
def _sense(lo, hi, n_veh, tk, gtick, t_ms, states, meas, pos0, noise, radio_on, slots_on, periods_ms, offsets_ms,
           bc, pacc, seeds, counters, tx, fptr, ft0, ft1, fkind, t):
    """Phase 1 of a tick for vehicles ``lo:hi`` of the flattened index ``r * n_veh + i``
    (:func:`_act`): each one's measured state, its true position (the radio's range), and
    what its companion puts on the air this tick."""
    for idx in range(lo, hi):
        r = idx // n_veh
        i = idx % n_veh
        for k in range(12):
            meas[r, i, k] = states[r, i, k]
            if noise.shape[0] > 0:
                meas[r, i, k] += noise[tk, r, i, k]
        for k in range(3):
            pos0[r, i, k] = states[r, i, k]
        if radio_on == 0:
            continue
        bits = 0
        flags = fault_flags(i, t, fptr, ft0, ft1, fkind)
        if not (flags & FAULT_COMPANION_LOST):
            b = bc[r, i]
            frame0 = gtick * FRAMES_PER_TICK
            seed = seeds[r]
            n_other = 0
            for k in range(BC_LEN):
                if _due(b, k, t_ms, periods_ms[r, k], offsets_ms[r, i, k], slots_on):
                    if k == BC_POS:
                        n_fr = 2
                    elif k == BC_HEALTH:
                        n_fr = HEALTH_FRAMES
                    else:
                        n_fr = 1
                    counters[r, i, CNT_OFFERED] += n_fr
                    if flags & FAULT_RADIO_SILENT:
                        continue
                    for f in range(n_fr):
                        if uniform(seed, _S_ACCESS, i, frame0 + 4 * k + f) < pacc[r, i]:
                            counters[r, i, CNT_ON_AIR] += 1
                            if k == BC_POS:
                                bits |= TX_LPN if f == 0 else TX_ATT
                            elif k == BC_HB:
                                bits |= TX_HB
                            else:
                                n_other += 1
            bits |= n_other << TX_OTHER_SHIFT
        tx[r, i] = bits


@jit(inline=True)
def _receive(r, i, gtick, t, meas, pos0, wptr, wids, table, rp, ge, seeds, counters, tx):
    """Radio deliveries of this tick to vehicle ``i`` of run ``r``, stamped ``t``."""
    seed = seeds[r]
    rpr = rp[r]
    frame0 = gtick * FRAMES_PER_TICK
    ger = ge[r]
    rng = rpr[RP_RANGE]
    for e in range(wptr[i], wptr[i + 1]):
        j = wids[e]
        bits = tx[r, j]
        if bits == 0:
            continue
        if rng > 0.0:
            dx = pos0[r, i, 0] - pos0[r, j, 0]
            dy = pos0[r, i, 1] - pos0[r, j, 1]
            dz = pos0[r, i, 2] - pos0[r, j, 2]
            if dx * dx + dy * dy + dz * dz > rng * rng:
                continue
        lpn = False
        att = False
        n_frames = 3 + (bits >> TX_OTHER_SHIFT)
        for f in range(n_frames):
            if f < 3 and bits & (1 << f) == 0:
                continue
            counters[r, i, CNT_IN_RANGE] += 1
            if _frame_lost(rpr, seed, ger, e, frame0 + f):
                continue
            counters[r, i, CNT_DELIVERED] += 1
            if f == 0:
                lpn = True
            elif f == 1:
                att = True
            elif f == 2:
                table[r, e, step.NB_PART] = 1.0
        if lpn or att:
            _write_pose(table, r, e, meas, j, t, lpn, att)


@jit
def _act(lo, hi, n_veh, tk, gtick, t, refs, states, inputs, meas, pos0, wind, steps_per_tick, dt, model, vp,
         slots, indptr, indices, wptr, wids, table, mode, radio_on, rp, ge, seeds, counters, tx,
         fptr, ft0, ft1, fkind, p, fp, out_every, sample0, out_states, out_inputs, buf, scratch, small, wd):
    """Phase 2 of a tick for vehicles ``lo:hi`` of the flattened (run, vehicle) index
    ``r * n_veh + i`` (every vehicle's phase 1 is done): for each, the ideal link's
    deliveries, the law from its table (or a fault's inputs), the radio's deliveries of
    this tick, then, for the SI model, the physics of one control period (the paper
    model's is :func:`sim_bridge.dynamics.paper_rk4_blocks`, lanes of vehicles at a time,
    once their phase 2 is done). ``buf`` (3 cap,) int64, ``scratch`` (5, 12), ``small``
    (6, 4), ``wd`` (3,): the calling thread's scratch. (A range per call, not a vehicle:
    a call passes some 300 words of array arguments, which cost more than a vehicle's
    deliveries.)"""
    for idx in range(lo, hi):
        r = idx // n_veh
        i = idx % n_veh
        u = inputs[r, i]
        flags = fault_flags(i, t, fptr, ft0, ft1, fkind)
        if radio_on == 0:
            for e in range(wptr[i], wptr[i + 1]):
                j = wids[e]
                if fault_flags(j, t, fptr, ft0, ft1, fkind) & (FAULT_COMPANION_LOST | FAULT_RADIO_SILENT):
                    continue
                _write_pose(table, r, e, meas, j, t, True, True)
        if flags & FAULT_COMPANION_LOST:
            dynamics.failsafe_input(states[r, i], u)
        else:
            step.vehicle_step(i, t, meas[r, i], refs, refs[2] + slots[i, 2], 0, slots,
                              indptr, indices, wids, table[r], wptr[i], wptr[i + 1],
                              mode[r, i], fp, p, u, buf, small[0], small[1], small[2])
            if radio_on != 0:
                _receive(r, i, gtick, t, meas, pos0, wptr, wids, table, rp, ge, seeds, counters, tx)
        if flags & FAULT_MOTOR_OFF:
            u[0] = 0.0
            u[1] = 0.0
            u[2] = 0.0
            u[3] = 0.0
        if model == dynamics.MODEL_PAPER:
            continue
        # physics: steps_per_tick RK4 steps with u held, sampling on the way
        k1 = scratch[0]
        k2 = scratch[1]
        k3 = scratch[2]
        k4 = scratch[3]
        tmp = scratch[4]
        w = small[3]
        if wind.shape[0] > 0:
            wd[0] = wind[tk, r, i, 0]
            wd[1] = wind[tk, r, i, 1]
            wd[2] = wind[tk, r, i, 2]
        s = states[r, i]
        n_samples = out_states.shape[0]
        g0 = gtick * steps_per_tick
        nxt = ((g0 + out_every - 1) // out_every) * out_every  # next sampled step
        for st in range(steps_per_tick):
            gstep = g0 + st
            if gstep == nxt:
                nxt += out_every
                smp = gstep // out_every - sample0
                if 0 <= smp < n_samples:
                    for k in range(12):
                        out_states[smp, r, i, k] = s[k]
                    for k in range(4):
                        out_inputs[smp, r, i, k] = u[k]
            dynamics.rk4_step(model, s, u, vp, wd, dt, k1, k2, k3, k4, tmp, w)


@jit
def _tick_clock(gtick, steps_per_tick, dt, ref_t, ref_x, ref_y, ref_z, ref_yaw, refs):
    """Time of tick ``gtick`` (s, and ms as the companion stamps it); the reference then into refs."""
    t = gtick * steps_per_tick * dt
    refs[0] = law.reference_at(t, ref_t, ref_x)
    refs[1] = law.reference_at(t, ref_t, ref_y)
    refs[2] = law.reference_at(t, ref_t, ref_z)
    refs[3] = law.reference_at(t, ref_t, ref_yaw)
    return t, int(round(t * 1000.0))


RUNS_PARALLEL_MIN = 4  # this many runs or more: threads take whole runs (no per-tick barrier)
CHUNK = 64  # vehicles whose phase 2 runs together: their law steps, then their physics in lanes


@jit(parallel=True)
def advance(states, inputs, meas, noise, wind, tick0, n_ticks, steps_per_tick, dt, model, vp,
            slots, indptr, indices, wptr, wids, table, mode, rowbuf, radio_on, slots_on,
            periods_ms, offsets_ms, bc, rp, pacc, ge, seeds, counters,
            fptr, ft0, ft1, fkind, ref_t, ref_x, ref_y, ref_z, ref_yaw,
            p, fp, out_every, sample0, out_states, out_inputs):
    """Advance ``states`` (R, N, 12) in place by ``n_ticks`` controller periods.

    inputs : (R, N, 4) held inputs; meas : (R, N, 12) scratch; noise : (n_ticks, R, N, 12)
    or shape (0, ...); wind : (n_ticks, R, N, 3) or (0, ...); tick0 : global index of the
    first tick. slots (N, 4), (indptr, indices) : the mission's slots and graph CSR.
    Neighbour tables (:mod:`flightcore.step`): ``wptr`` (N+1,) / ``wids`` (E,) the vehicles
    each vehicle tracks (ascending per vehicle), ``table`` (R, E, NB_LEN), ``mode`` (R, N,
    MD_LEN); ``rowbuf`` (3 cap,) int64: the length of a contracted row's scratch (each
    thread has its own copy, as it has its own small scratch arrays: they stay in its
    cache). radio_on : 0 ideal link, 1 radio; slots_on : broadcast slots; periods_ms,
    offsets_ms : (R, BC_LEN) / (R, N, BC_LEN) the schedule; bc : (R, N, BC_LEN) next due ms;
    rp : (R, RP_LEN) loss settings; pacc : (R, N) each sender's channel-access probability;
    ge : (R, E) int8 link states; seeds : (R,) int64; counters : (R, N, CNT_LEN). Faults:
    CSR by vehicle ``fptr`` with windows [ft0, ft1) and kinds. ref_* : reference schedule; p
    : packed law; fp : :func:`flightcore.step.fleet_params`; out_every : physics steps
    between samples; sample0 : global index of out_states[0]; out_states (S, R, N, 12) /
    out_inputs (S, R, N, 4) receive samples.

    Many runs (``RUNS_PARALLEL_MIN`` or more) are spread over the threads whole, each run
    advancing all its ticks on one thread; otherwise the vehicles of every tick are, with
    two barriers per tick (after every vehicle's phase 1, and at the end of the tick).
    """
    n_runs, n_veh = states.shape[0], states.shape[1]
    total = n_runs * n_veh
    tx = np.zeros((n_runs, n_veh), dtype=np.int64)
    pos0 = np.zeros((n_runs, n_veh, 3))
    n_chunks = (total + CHUNK - 1) // CHUNK
    if n_runs >= RUNS_PARALLEL_MIN:
        for r in prange(n_runs):
            refs = np.zeros(4)
            buf = np.zeros_like(rowbuf)
            scratch = np.zeros((5, 12))
            small = np.zeros((6, 4))
            wd = np.zeros(3)
            for tk in range(n_ticks):
                gtick = tick0 + tk
                t, t_ms = _tick_clock(gtick, steps_per_tick, dt, ref_t, ref_x, ref_y, ref_z, ref_yaw, refs)
                _sense(r * n_veh, (r + 1) * n_veh, n_veh, tk, gtick, t_ms, states, meas, pos0, noise, radio_on,
                       slots_on, periods_ms, offsets_ms, bc, pacc, seeds, counters, tx, fptr, ft0, ft1, fkind, t)
                for c0 in range(0, n_veh, CHUNK):
                    c1 = min(c0 + CHUNK, n_veh)
                    _act(r * n_veh + c0, r * n_veh + c1, n_veh, tk, gtick, t, refs, states, inputs, meas, pos0, wind,
                         steps_per_tick, dt, model, vp, slots, indptr, indices, wptr, wids, table, mode,
                         radio_on, rp, ge, seeds, counters, tx, fptr, ft0, ft1, fkind, p, fp,
                         out_every, sample0, out_states, out_inputs, buf, scratch, small, wd)
                    if model == dynamics.MODEL_PAPER:
                        dynamics.paper_rk4_blocks(states, inputs, r * n_veh + c0, r * n_veh + c1, steps_per_tick,
                                                  dt, gtick * steps_per_tick, out_every, sample0, out_states,
                                                  out_inputs)
        return
    refs = np.zeros(4)
    for tk in range(n_ticks):
        gtick = tick0 + tk
        t, t_ms = _tick_clock(gtick, steps_per_tick, dt, ref_t, ref_x, ref_y, ref_z, ref_yaw, refs)
        for c in prange(n_chunks):
            _sense(c * CHUNK, min(c * CHUNK + CHUNK, total), n_veh, tk, gtick, t_ms, states, meas, pos0, noise,
                   radio_on, slots_on, periods_ms, offsets_ms, bc, pacc, seeds, counters, tx, fptr, ft0, ft1,
                   fkind, t)
        for c in prange(n_chunks):
            lo = c * CHUNK
            hi = min(lo + CHUNK, total)
            buf = np.zeros_like(rowbuf)
            scratch = np.zeros((5, 12))
            small = np.zeros((6, 4))
            wd = np.zeros(3)
            _act(lo, hi, n_veh, tk, gtick, t, refs, states, inputs, meas, pos0, wind,
                 steps_per_tick, dt, model, vp, slots, indptr, indices, wptr, wids, table, mode,
                 radio_on, rp, ge, seeds, counters, tx, fptr, ft0, ft1, fkind, p, fp, out_every, sample0,
                 out_states, out_inputs, buf, scratch, small, wd)
            if model == dynamics.MODEL_PAPER:
                dynamics.paper_rk4_blocks(states, inputs, lo, hi, steps_per_tick, dt, gtick * steps_per_tick,
                                          out_every, sample0, out_states, out_inputs)
