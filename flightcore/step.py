"""One control step of one vehicle, from what it has heard: the per-vehicle law assembly.

The law (:mod:`flightcore.law`) maps a consensus error and a CM error to bounded inputs.
Around it, every vehicle decides, from its neighbour table, *which* vehicles enter the
sum and what the leader believes the centre of mass is. That assembly is this module,
written once in the numba subset; the batch kernel (``sim_bridge/kernel.py``) and the
companion process (``companion/vehicle.py``) both call :func:`vehicle_step`.

What one step does, at companion time ``t`` (s):

1. **Liveness.** A neighbour is *fresh* while both its last position and attitude are at
   most ``timeout`` old, *live* when fresh and participating (its HEARTBEAT says it flies
   the formation). Poses are dead-reckoned to ``t``: ``p + v age``, ``yaw + rate age``.
2. **Lost neighbours are contracted out of the graph.** A vehicle is *lost* when it is not
   live and was heard before, or was never heard although this vehicle has flown longer
   than ``timeout``. Who listened to a lost vehicle listens to the vehicles it listened to
   (repeatedly, never to itself), so the survivors keep a connected graph.
3. **Acting leader.** With failover on, a lost configured leader (heard fresh once, not
   live now) is replaced by the lowest live index among the vehicles this one tracks.
4. **Hold.** After the first ``timeout`` of flight, a vehicle that hears no one, or a
   follower whose leader is lost without failover, holds: ``gain (p - p_hold)`` (x, y,
   heading) joins its consensus error, anchored where the hold began.
5. **Consensus sum** over the live vehicles of the contracted row, each weighted by
   ``gain`` (or ``gain / n_live`` with normalised consensus), eqs (36)-(42) with slots.
6. **Leader CM estimate** (eq (58) needs x_CM): the mean over itself and every live
   vehicle of ``p_j - s_j`` (the formation centre vehicle j stands for) plus the mean
   slot, so a missing vehicle does not bias it; N of eq (58) scaled by the fraction
   included (``lead_scale`` for the configured leader, N for a stand-in).
7. **Collision avoidance** (``[safety]``, :func:`avoidance`): over every fresh entry of the
   table (not only the consensus row), a push away from each vehicle closer than the reach
   (3-D, the distance predicted over the closing speed), and a weight w in [0, 1].
7b. **Geofence** (``[geofence]``, :func:`fence_push`): within the fence's margin of the
   polygon (the distance predicted over the speed towards it), a push inward with its own
   weight; the two pushes add and the larger weight counts. The altitude reference is
   clamped under the ceiling less the margin (and over a floor above 0 plus the margin,
   except while landing).
8. :func:`flightcore.law.vehicle_law_avoid`: the law, with its bounded integral terms
   (``law.integral_level`` > 0) advanced by the time since the previous step, and the
   avoidance term inside sigma_1 (the position term q becomes ``(1 - w) q + push``, the
   part of the pull ``(1 - w) q`` against the push no longer than ``(1 - w) 2 level / (w g)``
   while the collision avoidance acts).

Array layouts
-------------
Neighbour table: ``ids`` (K,) int64 vehicle indices (0-based, ascending within a
vehicle's slice ``lo:hi``) and ``table`` (K, NB_LEN) float64 rows (paper frame)::

    NB_X, NB_Y, NB_Z, NB_YAW, NB_VX, NB_VY, NB_VZ, NB_YAWRATE, NB_TPOS, NB_TATT, NB_PART, NB_EVER

``NB_TPOS``/``NB_TATT`` are the companion-clock receive times of the last position and
attitude (NaN: never), ``NB_PART`` 1.0 while participating, ``NB_EVER`` 1.0 once the
entry was found fresh (set by the step; the first time a vehicle is heard is no "restored").

Mode (MD_LEN,) float64, carried from step to step: ``MD_ACTING`` acting leader index,
``MD_HOLD`` hold reason (``HOLD_NONE``, ``HOLD_ALONE``, ``HOLD_LEADER``), ``MD_HOLD_X``,
``MD_HOLD_Y``, ``MD_HOLD_YAW`` the anchor, ``MD_FIRST_T`` time of the first step (NaN
before), two outputs: ``MD_NLIVE`` vehicles in the consensus sum, ``MD_NCM`` vehicles
in the CM estimate (0 when this vehicle is not tracking the CM), and the integral action
(``flightcore.law``, Bounded integral action): ``law.IS_LEN`` slots from ``MD_INT`` (layout
``law.IS_*``: the position-error integrators ``MD_INT_X``, ``MD_INT_Y``, ``MD_INT_Z``, the
disturbance estimates and what the observer keeps of the previous step) and ``MD_INT_T``,
the time of the step that last advanced them (NaN: none yet); an output ``MD_AVOID``, the
avoidance weight w of the last step (0: nobody within reach), and ``MD_FENCE``, the fence
term's weight of the last step (0: deeper inside than the margin, or no fence).

When the integral action is reset (:func:`reset_integral`: zeroed, and the next step only
stores the state): at start (:func:`new_mode`), on take-off and on a clock reset (the
companion). While landing (``FLAG_LANDING``) its altitude part is reset and held at 0
(touching down is no wind). A hold, a new acting leader, a reference change and a
formation or parameter change keep it: it holds the force the wind puts on this vehicle,
which none of them changes (the observer does not wind up; the integrators' anti-windup
keeps the transient that follows from winding them up); a smaller ``law.integral_level``
clamps it at the next step, 0 zeroes it. A step more than ``law.INT_DT_MAX`` after the
previous one (a stall, a lost companion back) only stores the state.

Fleet parameters ``fp`` (FP_LEN,): see :func:`fleet_params`.
"""

from __future__ import annotations

import math

import numpy as np

from . import geofence, law
from ._compile import jit

NB_X, NB_Y, NB_Z, NB_YAW, NB_VX, NB_VY, NB_VZ, NB_YAWRATE, NB_TPOS, NB_TATT, NB_PART, NB_EVER = range(12)
NB_LEN = 12

MD_ACTING, MD_HOLD, MD_HOLD_X, MD_HOLD_Y, MD_HOLD_YAW, MD_FIRST_T, MD_NLIVE, MD_NCM = range(8)
MD_INT = 8  # the integral action's state, law.IS_LEN slots (flightcore.law, IS_*)
MD_INT_X, MD_INT_Y, MD_INT_Z = MD_INT + law.IS_XX, MD_INT + law.IS_XY, MD_INT + law.IS_XZ
MD_INT_T = MD_INT + law.IS_LEN
MD_AVOID = MD_INT_T + 1  # output: the avoidance weight of the last step (0: nobody within reach)
MD_FENCE = MD_AVOID + 1  # output: the geofence term's weight of the last step (0: deeper than the margin)
MD_LEN = MD_FENCE + 1

HOLD_NONE, HOLD_ALONE, HOLD_LEADER = 0, 1, 2

FP_GAIN, FP_NORM, FP_TIMEOUT, FP_FAILOVER, FP_LEAD_SCALE, FP_N, FP_LEADER, FP_SLOT_MX, FP_SLOT_MY = range(9)
FP_SAFE_SEP, FP_SAFE_RANGE, FP_SAFE_LEVEL, FP_SAFE_TURN, FP_SAFE_LAG, FP_SAFE_DECEL = range(9, 15)  # [safety]
FP_SAFE_AUTH = 15  # safety.authority times g: the push's least bound (m) once a breach is predicted
# [geofence]: vertex count (0: off), margin, level, lag, decel (m/s^2), ceiling, floor, authority
# times g (m), the vertices
FP_FENCE_N, FP_FENCE_MARGIN, FP_FENCE_LEVEL, FP_FENCE_LAG, FP_FENCE_DECEL, FP_FENCE_ZMAX, FP_FENCE_ZMIN = range(16, 23)
FP_FENCE_AUTH = 23
FP_FENCE_V = 24  # x0, y0, x1, y1, ... (FENCE_MAX_VERTICES pairs)
FENCE_MAX_VERTICES = 32  # flightcore.geofence.MAX_VERTICES
FP_LEN = FP_FENCE_V + 2 * FENCE_MAX_VERTICES

# while the collision avoidance acts, the part of the formation's pull against its push is at
# most PULL_BOUND times the push's bound (level) over its weight w (flightcore.law._inputs, pull_max;
# docs/reproduction.md, Collision avoidance): 1 held the decagon but kept a hexagon with slots 1 m
# apart from forming in 120 s, 3 left the decagon 0.063 m of margin; 2 is between
PULL_BOUND = 2.0

FLAG_LANDING = 1  # the altitude consensus is off (it would hold a landing vehicle up)


def fleet_params(mission, timeout_s: float, leader_failover: bool) -> np.ndarray:
    """Packed fleet parameters of a resolved Mission for :func:`vehicle_step`.

    timeout_s : neighbour timeout (``companion.neighbour_timeout_s``), s;
    leader_failover : ``companion.leader_failover``."""
    fp = np.zeros(FP_LEN)
    fp[FP_GAIN] = mission.law.consensus_gain
    fp[FP_NORM] = 1.0 if mission.law.normalise_consensus else 0.0
    fp[FP_TIMEOUT] = float(timeout_s)
    fp[FP_FAILOVER] = 1.0 if leader_failover else 0.0
    fp[FP_LEAD_SCALE] = mission.lead_scale
    fp[FP_N] = mission.n
    fp[FP_LEADER] = mission.leader
    fp[FP_SLOT_MX] = float(mission.slots[:, 0].mean())
    fp[FP_SLOT_MY] = float(mission.slots[:, 1].mean())
    sf = mission.scenario.safety
    if sf.on:
        fp[FP_SAFE_SEP] = sf.min_separation
        fp[FP_SAFE_RANGE] = mission.avoid_range_m
        fp[FP_SAFE_LEVEL] = sf.level
        fp[FP_SAFE_TURN] = sf.turn
        fp[FP_SAFE_LAG] = sf.lag
        fp[FP_SAFE_DECEL] = sf.decel * mission.law.gravity_mps2  # m/s^2 (the paper model: g = 1)
        fp[FP_SAFE_AUTH] = sf.authority * mission.law.gravity_mps2  # normalised -> m
    gf = mission.scenario.geofence
    if gf.on:
        poly = gf.vertices()
        if geofence.area(poly) < 0:
            poly = poly[::-1]  # counter-clockwise: the left normal of an edge points inside
        fp[FP_FENCE_N] = len(poly)
        fp[FP_FENCE_MARGIN] = gf.margin
        fp[FP_FENCE_LEVEL] = gf.level
        fp[FP_FENCE_LAG] = gf.lag
        fp[FP_FENCE_DECEL] = gf.decel * mission.law.gravity_mps2
        fp[FP_FENCE_ZMAX] = gf.alt_max
        fp[FP_FENCE_ZMIN] = gf.alt_min
        fp[FP_FENCE_AUTH] = gf.authority * mission.law.gravity_mps2  # normalised -> m
        for k, (x, y) in enumerate(poly):
            fp[FP_FENCE_V + 2 * k] = x
            fp[FP_FENCE_V + 2 * k + 1] = y
    return fp


def new_table(k: int) -> np.ndarray:
    """A neighbour table of ``k`` rows, nothing heard (times NaN), everyone participating."""
    t = np.zeros((k, NB_LEN))
    t[:, NB_TPOS] = np.nan
    t[:, NB_TATT] = np.nan
    t[:, NB_PART] = 1.0
    return t


def new_mode(leader: int) -> np.ndarray:
    m = np.zeros(MD_LEN)
    m[MD_ACTING] = leader
    m[MD_FIRST_T] = np.nan
    reset_integral(m)
    return m


def reset_integral(mode: np.ndarray) -> None:
    """Zero the integral action's state in ``mode``: the next step starts it afresh."""
    mode[MD_INT:MD_INT_T + 1] = 0.0
    mode[MD_INT + law.IS_THRUST] = np.nan
    mode[MD_INT_T] = np.nan


@jit
def find_entry(ids, lo, hi, j):
    """Row of vehicle ``j`` in ``ids[lo:hi]`` (ascending, distinct), or -1. Dense tables
    (every vehicle, or every vehicle but one) are found at once, others by bisection."""
    g = lo + j
    if g < hi and ids[g] == j:
        return g
    g -= 1
    if lo <= g < hi and ids[g] == j:
        return g
    a, b = lo, hi
    while a < b:
        m = (a + b) // 2
        v = ids[m]
        if v == j:
            return m
        if v < j:
            a = m + 1
        else:
            b = m
    return -1


@jit
def entry_fresh(table, e, t, timeout):
    """Entry ``e``: position and attitude both heard, the older at most ``timeout`` s
    before ``t``. (Entries are addressed as (table, row) rather than by a row view: a view
    costs a reference count in compiled code, and a step reads dozens.)"""
    tp = table[e, NB_TPOS]
    ta = table[e, NB_TATT]
    if math.isnan(tp) or math.isnan(ta):
        return False
    return t - tp <= timeout and t - ta <= timeout  # a future stamp (age < 0) is fresh


@jit
def entry_live(table, e, t, timeout):
    return table[e, NB_PART] > 0.5 and entry_fresh(table, e, t, timeout)


@jit
def entry_heard(table, e):
    return not (math.isnan(table[e, NB_TPOS]) and math.isnan(table[e, NB_TATT]))


@jit
def fresh_transitions(table, was_fresh, rows, t, timeout, events):
    """Freshness transitions of the entries ``rows`` (0-based; rows outside the table and
    entries never heard are skipped) since the last call: ``was_fresh`` is updated, an
    entry that turns fresh is stamped ``NB_EVER``, and the rows whose entry had been fresh
    before (a lost or restored neighbour; being heard the first time is no event) go into
    ``events``, in the order of ``rows``. Returns how many. One compiled pass: the
    companion calls it every step over every vehicle it watches."""
    n_ev = 0
    for k in range(rows.shape[0]):
        e = rows[k]
        if e < 0 or e >= table.shape[0] or not entry_heard(table, e):
            continue
        now = entry_fresh(table, e, t, timeout)
        if now != was_fresh[e]:
            was_fresh[e] = now
            if table[e, NB_EVER] > 0.5:
                events[n_ev] = e
                n_ev += 1
            if now:
                table[e, NB_EVER] = 1.0
    return n_ev


@jit
def dead_reckon(table, e, t, pose):
    """Pose (x, y, z up, yaw) of entry ``e`` dead-reckoned to ``t`` into ``pose`` (4,)."""
    dtp = t - table[e, NB_TPOS]
    dta = t - table[e, NB_TATT]
    if dtp < 0.0:
        dtp = 0.0
    if dta < 0.0:
        dta = 0.0
    pose[0] = table[e, NB_X] + table[e, NB_VX] * dtp
    pose[1] = table[e, NB_Y] + table[e, NB_VY] * dtp
    pose[2] = table[e, NB_Z] + table[e, NB_VZ] * dtp
    pose[3] = law.wrap_pi(table[e, NB_YAW] + table[e, NB_YAWRATE] * dta)


@jit
def dead_reckon_xyz(table, e, t, pose):
    """The position (x, y, z up) of entry ``e`` dead-reckoned to ``t`` into ``pose[0:3]``:
    :func:`dead_reckon` without the heading, for what reads positions only."""
    dtp = t - table[e, NB_TPOS]
    if dtp < 0.0:
        dtp = 0.0
    pose[0] = table[e, NB_X] + table[e, NB_VX] * dtp
    pose[1] = table[e, NB_Y] + table[e, NB_VY] * dtp
    pose[2] = table[e, NB_Z] + table[e, NB_VZ] * dtp


@jit
def _lost(ids, table, lo, hi, j, t, timeout, flown_s):
    """Vehicle ``j`` is lost: tracked, not live, and heard before or overdue. A vehicle
    this one does not track is unknown, not lost (the contraction stops there)."""
    return _lost_entry(table, find_entry(ids, lo, hi, j), t, timeout, flown_s)


@jit
def _lost_entry(table, e, t, timeout, flown_s):
    """:func:`_lost` of the vehicle at table row ``e`` (-1: not tracked, not lost)."""
    if e < 0:
        return False
    if entry_live(table, e, t, timeout):
        return False
    return entry_heard(table, e) or flown_s > timeout


@jit
def _contains(buf, a, b, v):
    for k in range(a, b):
        if buf[k] == v:
            return True
    return False


@jit(inline=True)
def contracted_row(i, t, indptr, indices, ids, table, lo, hi, timeout, flown_s, buf):
    """The vehicles ``i``'s consensus sums over at ``t``, into ``buf[0:n]``; returns n.

    Its row of the graph with every lost vehicle replaced by that vehicle's own row
    (repeatedly, never ``i`` itself): node contraction over the survivors. ``buf`` (3 cap,)
    int64 scratch holds the row, the lost vehicles seen and a work stack; at most ``cap``
    lost vehicles are contracted and a row that would outgrow ``cap`` keeps its first
    ``cap`` members, so a step's work is bounded whatever the fleet size. Ascending order;
    ``buf[cap:cap + n]`` holds the members' table rows (-1: not tracked)."""
    cap = buf.shape[0] // 3
    n = 0
    any_lost = False
    for k in range(indptr[i], indptr[i + 1]):
        j = indices[k]
        e = find_entry(ids, lo, hi, j)
        if n < cap:
            buf[n] = j
            buf[cap + n] = e
            n += 1
        if not any_lost and _lost_entry(table, e, t, timeout, flown_s):
            any_lost = True
    if not any_lost:
        return n  # the graph's row whole; its members' table rows are in place
    seen0 = cap
    n_seen = 0
    todo0 = 2 * cap
    n_todo = 0
    for k in range(n):  # (buf[cap + k]: the first pass's table rows, not yet overwritten)
        if _lost_entry(table, buf[cap + k], t, timeout, flown_s) and n_todo < cap:
            buf[todo0 + n_todo] = buf[k]
            n_todo += 1
    while n_todo > 0:
        n_todo -= 1
        j = buf[todo0 + n_todo]
        if _contains(buf, seen0, seen0 + n_seen, j):
            continue
        if n_seen == cap:
            break  # bounded work: at most cap lost vehicles are contracted
        buf[seen0 + n_seen] = j
        n_seen += 1
        for k in range(indptr[j], indptr[j + 1]):
            v = indices[k]
            if v == i or _contains(buf, 0, n, v) or _contains(buf, seen0, seen0 + n_seen, v):
                continue
            if n < cap:
                buf[n] = v
                n += 1
            if _lost(ids, table, lo, hi, v, t, timeout, flown_s) and n_todo < cap:
                buf[todo0 + n_todo] = v
                n_todo += 1
    # drop the lost vehicles from the row
    m = 0
    for k in range(n):
        v = buf[k]
        if not _contains(buf, seen0, seen0 + n_seen, v):
            buf[m] = v
            m += 1
    n = m
    # ascending (insertion sort: rows are short); a graph row is sorted already
    for a in range(1, n):
        v = buf[a]
        b = a - 1
        while b >= 0 and buf[b] > v:
            buf[b + 1] = buf[b]
            b -= 1
        buf[b + 1] = v
    # the table rows of the members, for the caller
    for k in range(n):
        buf[cap + k] = find_entry(ids, lo, hi, buf[k])
    return n


@jit
def with_authority(norm, authority, s):
    """The bound of a push of norm ``norm`` (m) at weight argument ``s`` (> 1: a breach is
    predicted) for :func:`avoidance` and :func:`fence_push`: below ``authority`` (m, the
    normalised authority times g) it rises from ``norm`` to it linearly as s goes from 1 to
    2, whatever the model's g; else ``norm``."""
    if s > 1.0 and authority > norm:
        return norm + (authority - norm) * (s - 1.0 if s < 2.0 else 1.0)
    return norm


@jit(inline=True)
def avoidance(i, t, own, vel, ids, table, lo, hi, fp, pose, res):
    """Step 7 of the module docstring: the collision-avoidance term of vehicle ``i`` at
    ``own`` (x, y, z, m) moving at ``vel`` (3,, m/s) into ``res`` (3,): the weight w in
    [0, 1] and the horizontal push (x, y), m, its norm at most the larger of ``level`` and
    ``authority`` g (``fp[FP_SAFE_*]``; the caller normalises it by g, as the consensus
    error).

    Over every *fresh* entry of its table (dead-reckoned; a vehicle that does not fly the
    formation, or flies another configuration, is an obstacle all the same), at 3-D
    distance d and closing at c: d_eff = d - c (lag + c / (2 decel)), the distance left
    once they have stopped closing; an entry with d_eff below the reach R
    (``FP_SAFE_RANGE``) pushes with s = (R - d_eff) / (R - d_min), d_min =
    ``FP_SAFE_SEP``; the push is ``level`` times the sum of s (n + turn n_left), n the
    horizontal unit vector away from the neighbour (by index when they are stacked), n_left
    n turned a quarter left, its norm clipped to ``level``, and w = min(1, max s). Once a
    breach is predicted (max s > 1: d_eff below d_min) a norm below ``authority`` g
    (``FP_SAFE_AUTH``) rises to it linearly as max s goes from 1 to 2: the push's least
    authority is normalised, as the law's saturation levels and the formation's pull are
    (on the SI model a push of ``level`` m is g times weaker against them; on the paper
    model, g = 1, ``level`` is the larger and this acts only where pushes from several
    sides cancel below ``authority``). O(table): the entries it reads are the ones the CM
    estimate reads. ``res`` all 0 when nobody is within reach or it is off
    (``FP_SAFE_SEP`` 0). ``pose`` (4,) is scratch and may be ``res``."""
    res[0] = 0.0
    res[1] = 0.0
    res[2] = 0.0
    d_min = fp[FP_SAFE_SEP]
    if not d_min > 0.0:
        return
    reach = fp[FP_SAFE_RANGE]
    reach2 = reach * reach
    span = reach - d_min
    if span < 1e-6:
        span = 1e-6
    timeout = fp[FP_TIMEOUT]
    n_fleet = int(fp[FP_N])
    turn = fp[FP_SAFE_TURN]
    lag = fp[FP_SAFE_LAG]
    inv_2a = 0.5 / fp[FP_SAFE_DECEL]
    w = 0.0
    px = 0.0
    py = 0.0
    for e in range(lo, hi):
        j = ids[e]
        if j == i or j >= n_fleet or not entry_fresh(table, e, t, timeout):
            continue
        dead_reckon_xyz(table, e, t, pose)
        dx = own[0] - pose[0]
        dy = own[1] - pose[1]
        dz = own[2] - pose[2]
        d2 = dx * dx + dy * dy + dz * dz
        # (the relative velocity along the line between them: >= 0, they do not close)
        along = ((vel[0] - table[e, NB_VX]) * dx + (vel[1] - table[e, NB_VY]) * dy
                 + (vel[2] - table[e, NB_VZ]) * dz)
        if along >= 0.0 and d2 >= reach2:  # out of reach and not closing (most entries)
            continue
        d = math.sqrt(d2)
        # the distance left once they have stopped closing: what they close during the lag of
        # the law's response, and while braking at the pair's deceleration
        closing = 0.0
        if d > 1e-9:
            closing = -along / d
        d_eff = d - closing * (lag + closing * inv_2a) if closing > 0.0 else d
        if not d_eff < reach:  # NaN too
            continue
        s = (reach - d_eff) / span
        dh = math.sqrt(dx * dx + dy * dy)
        if dh > 1e-9:
            nx = dx / dh
            ny = dy / dh
        else:  # one above the other: the lower index goes -x, the higher +x
            nx = 1.0 if i > j else -1.0
            ny = 0.0
        px += s * (nx - turn * ny)
        py += s * (ny + turn * nx)
        if s > w:
            w = s
    if w == 0.0:  # (pose, which res may be, held the neighbours)
        res[0] = 0.0
        res[1] = 0.0
        res[2] = 0.0
        return
    lvl = fp[FP_SAFE_LEVEL]
    px *= lvl
    py *= lvl
    norm = math.sqrt(px * px + py * py)
    if norm > lvl:
        px *= lvl / norm
        py *= lvl / norm
        norm = lvl
    raised = with_authority(norm, fp[FP_SAFE_AUTH], w)
    if raised != norm and norm > 1e-12:
        px *= raised / norm
        py *= raised / norm
    res[0] = w if w < 1.0 else 1.0
    res[1] = px
    res[2] = py


@jit
def fence_distance(fp, x, y, res):
    """Signed distance (m, positive inside) of (x, y) to the fence polygon of ``fp``, into
    ``res[0]``, and the unit vector pointing inward (x, y) into ``res[1:3]``. The polygon
    (``FP_FENCE_N`` > 2 vertices) is simple; inward is away from the nearest boundary point
    inside, towards it outside."""
    n = int(fp[FP_FENCE_N])
    best = math.inf
    bx = 0.0
    by = 0.0
    odd = False
    for k in range(n):
        x1 = fp[FP_FENCE_V + 2 * k]
        y1 = fp[FP_FENCE_V + 2 * k + 1]
        k2 = k + 1 if k + 1 < n else 0
        x2 = fp[FP_FENCE_V + 2 * k2]
        y2 = fp[FP_FENCE_V + 2 * k2 + 1]
        if (y1 > y) != (y2 > y):
            if x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
                odd = not odd
        ex = x2 - x1
        ey = y2 - y1
        ll = ex * ex + ey * ey
        u = 0.0
        if ll > 0.0:
            u = ((x - x1) * ex + (y - y1) * ey) / ll
            u = 0.0 if u < 0.0 else (1.0 if u > 1.0 else u)
        qx = x1 + u * ex
        qy = y1 + u * ey
        d = math.sqrt((x - qx) * (x - qx) + (y - qy) * (y - qy))
        if d < best:
            best = d
            bx = qx
            by = qy
            # on the boundary itself: inward is the edge's normal towards the inside
            if ll > 0.0:  # counter-clockwise (fleet_params): the left normal
                res[1] = -ey / math.sqrt(ll)
                res[2] = ex / math.sqrt(ll)
    if best > 1e-9:
        if odd:
            res[1] = (x - bx) / best
            res[2] = (y - by) / best
        else:
            res[1] = (bx - x) / best
            res[2] = (by - y) / best
    res[0] = best if odd else -best


@jit
def fence_push(own, vel, fp, res):
    """The geofence's term (``[geofence]``), like :func:`avoidance`: into ``res`` (3,) the
    weight w in [0, 1] and the horizontal push (x, y), m, towards the inside, norm at most
    the larger of ``FP_FENCE_LEVEL`` and ``FP_FENCE_AUTH``. With d the smaller of the
    distance inside the polygon less what the vehicle closes on the nearest boundary in
    ``lag`` s and while braking at ``decel``, and the distance inside of the point where it
    stops on its course (its velocity times ``lag`` + speed / (2 ``decel``); the inward
    normal is then that point's), the term acts for d below the margin m: s = (m - d) / m, push = level
    min(s, 1) n_in, w = min(1, s); once a breach is predicted (s > 1) a level below the
    authority (``geofence.authority`` g) rises to it as s goes from 1 to 2. All 0 when
    the fence is off (``FP_FENCE_N`` 0) or the vehicle is deeper inside than the margin."""
    res[0] = 0.0
    res[1] = 0.0
    res[2] = 0.0
    if fp[FP_FENCE_N] < 2.5:
        return
    fence_distance(fp, own[0], own[1], res)
    d = res[0]
    nx = res[1]
    ny = res[2]
    lag = fp[FP_FENCE_LAG]
    inv_2a = 0.5 / fp[FP_FENCE_DECEL]
    closing = -(vel[0] * nx + vel[1] * ny)  # speed towards the nearest boundary
    if closing > 0.0:
        d -= closing * (lag + closing * inv_2a)
    # and where it would stop, on its course (the boundary it heads for need not be the
    # nearest: a vehicle running along a long box towards its far end)
    speed = math.sqrt(vel[0] * vel[0] + vel[1] * vel[1])
    if speed > 1e-9:
        reach = lag + speed * inv_2a
        fence_distance(fp, own[0] + vel[0] * reach, own[1] + vel[1] * reach, res)
        if res[0] < d:
            d = res[0]
            nx = res[1]
            ny = res[2]
    m = fp[FP_FENCE_MARGIN]
    res[0] = 0.0
    res[1] = 0.0
    res[2] = 0.0
    if not d < m:  # NaN too
        return
    s = (m - d) / m
    lvl = with_authority(fp[FP_FENCE_LEVEL], fp[FP_FENCE_AUTH], s)  # d below 0: a breach predicted
    if s > 1.0:
        s = 1.0
    res[0] = s
    res[1] = lvl * s * nx
    res[2] = lvl * s * ny


@jit
def _leader_lost(i, leader, ids, table, lo, hi, t, timeout):
    """The configured leader was heard fresh once and is not live now (never: not lost)."""
    if leader == i:
        return False
    e = find_entry(ids, lo, hi, leader)
    if e < 0:
        return False
    return table[e, NB_EVER] > 0.5 and not entry_live(table, e, t, timeout)


@jit(inline=True)
def update_mode(i, t, state, ids, table, lo, hi, mode, fp):
    """Steps 3-4 of the module docstring: the acting leader and the hold, into ``mode``.

    Also stamps ``MD_FIRST_T`` on the first step and ``NB_EVER`` on fresh entries. The
    companion calls it before it computes its reference (which depends on who leads),
    then :func:`control_step`; :func:`vehicle_step` is the two in one."""
    timeout = fp[FP_TIMEOUT]
    leader = int(fp[FP_LEADER])
    if math.isnan(mode[MD_FIRST_T]):
        mode[MD_FIRST_T] = t
    flown_s = t - mode[MD_FIRST_T]
    alone = True  # nobody else live in the table (one pass with the stamping)
    for e in range(lo, hi):
        if table[e, NB_EVER] > 0.5 and not alone:
            continue
        if entry_fresh(table, e, t, timeout):
            table[e, NB_EVER] = 1.0
            if alone and ids[e] != i and table[e, NB_PART] > 0.5:
                alone = False
    leader_lost = _leader_lost(i, leader, ids, table, lo, hi, t, timeout)
    acting = leader
    if fp[FP_FAILOVER] > 0.5 and leader_lost:
        acting = i
        for e in range(lo, hi):
            j = ids[e]
            if j != leader and j != i and j < acting and entry_live(table, e, t, timeout):
                acting = j
    mode[MD_ACTING] = acting
    reason = HOLD_NONE
    if flown_s > timeout:
        if alone and int(fp[FP_N]) > 1:
            reason = HOLD_ALONE
        elif acting != i and leader_lost and acting == leader:
            reason = HOLD_LEADER
    if reason != int(mode[MD_HOLD]):
        if reason != HOLD_NONE:
            mode[MD_HOLD_X] = state[law.X]
            mode[MD_HOLD_Y] = state[law.Y]
            mode[MD_HOLD_YAW] = state[law.YAW]
        mode[MD_HOLD] = reason


@jit(inline=True)
def control_step(i, t, state, ref, alt_ref_m, flags, slots, indptr, indices,
                 ids, table, lo, hi, mode, fp, p, out, buf, err, own, pose):
    """Steps 2, 5-8 of the module docstring, with the mode of :func:`update_mode`.

    state : (12,) measured state, paper frame; ref : (4,) CM reference x, y (m),
    formation altitude (m), leader heading reference (rad), as this vehicle knows them;
    alt_ref_m : its own absolute altitude reference (altitude + slot z, or a landing
    ramp), m; flags : FLAG_LANDING or 0; slots : (N, 4); (indptr, indices) : CSR of the
    information graph (row i = who i hears); ids, table, lo, hi : its neighbour table
    (module docstring); mode : (MD_LEN,); fp : :func:`fleet_params`; p : packed law
    parameters; out : (4,) receives thrust, tau_roll, tau_pitch, tau_yaw. Scratch: buf
    (3 cap,) int64, err, own, pose (4,) float64. Returns the length n of the contracted
    row left in ``buf[0:n]``.
    """
    timeout = fp[FP_TIMEOUT]
    leader = int(fp[FP_LEADER])
    n_fleet = int(fp[FP_N])
    acting = int(mode[MD_ACTING])
    flown_s = t - mode[MD_FIRST_T]
    n_row = contracted_row(i, t, indptr, indices, ids, table, lo, hi, timeout, flown_s, buf)
    cap = buf.shape[0] // 3
    live0 = 2 * cap  # the live members, after the contraction's scratch is done with
    own[0] = state[law.X]
    own[1] = state[law.Y]
    own[2] = state[law.Z]
    own[3] = state[law.YAW]
    err[:] = 0.0
    n_live = 0
    for k in range(n_row):
        e = buf[cap + k]
        if e >= 0 and entry_live(table, e, t, timeout):
            buf[live0 + n_live] = k
            n_live += 1
    mode[MD_NLIVE] = n_live
    if n_live > 0:
        w = fp[FP_GAIN] / n_live if fp[FP_NORM] > 0.5 else fp[FP_GAIN]
        for m in range(n_live):
            k = buf[live0 + m]
            dead_reckon(table, buf[cap + k], t, pose)
            law.accumulate_pair_error(own, slots[i], pose, slots[buf[k]], w, err)
    held = int(mode[MD_HOLD]) != HOLD_NONE
    if held:
        g = fp[FP_GAIN]
        err[0] += g * (own[0] - mode[MD_HOLD_X])
        err[1] += g * (own[1] - mode[MD_HOLD_Y])
        err[3] += g * law.wrap_pi(own[3] - mode[MD_HOLD_YAW])
    if flags & FLAG_LANDING:
        err[2] = 0.0
    lead_n = 0.0
    cmx = 0.0
    cmy = 0.0
    yaw_err = 0.0
    mode[MD_NCM] = 0
    if acting == i and not held:
        sx = state[law.X] - slots[i, 0]
        sy = state[law.Y] - slots[i, 1]
        n_cm = 1
        for e in range(lo, hi):
            j = ids[e]
            if j != i and j < n_fleet and entry_live(table, e, t, timeout):
                dead_reckon_xyz(table, e, t, pose)
                sx += pose[0] - slots[j, 0]
                sy += pose[1] - slots[j, 1]
                n_cm += 1
        mode[MD_NCM] = n_cm
        scale = fp[FP_LEAD_SCALE] if i == leader else fp[FP_N]
        lead_n = scale * n_cm / fp[FP_N]
        cmx = ref[0] - (sx / n_cm + fp[FP_SLOT_MX])
        cmy = ref[1] - (sy / n_cm + fp[FP_SLOT_MY])
        yaw_err = law.wrap_pi(state[law.YAW] - ref[3] - slots[i, 3])
    # the collision avoidance (own holds the state's pose); pose (4,) is free after it
    avoidance(i, t, own, state[law.VX:law.VZ + 1], ids, table, lo, hi, fp, pose, pose)
    aw, ax, ay = pose[0], pose[1], pose[2]
    mode[MD_AVOID] = aw
    if fp[FP_FENCE_N] > 2.5:  # the geofence (pose is free again): its push joins the avoidance's
        fence_push(own, state[law.VX:law.VZ + 1], fp, pose)
        mode[MD_FENCE] = pose[0]
        if pose[0] > aw:
            aw = pose[0]
        ax += pose[1]
        ay += pose[2]
        zmax = fp[FP_FENCE_ZMAX] - fp[FP_FENCE_MARGIN]
        if alt_ref_m > zmax:
            alt_ref_m = zmax
        zmin = fp[FP_FENCE_ZMIN] + fp[FP_FENCE_MARGIN]
        if fp[FP_FENCE_ZMIN] > 0.0 and alt_ref_m < zmin and not (flags & FLAG_LANDING):
            alt_ref_m = zmin
    dt_int = t - mode[MD_INT_T]  # NaN before the first step: the law only stores its state
    mode[MD_INT_T] = t
    # own (4,) is free now: it receives the integral terms
    # the push is a length (m), normalised like the consensus error; as a position error. While
    # the collision avoidance acts, twice its bound (level / g) bounds the formation's pull against it
    inv_g = 1.0 / p[law.G]
    pull_max = PULL_BOUND * fp[FP_SAFE_LEVEL] * inv_g if mode[MD_AVOID] > 0.0 else 0.0
    law.vehicle_law_avoid(state, err, alt_ref_m, yaw_err, lead_n, cmx, cmy, p, out,
                          mode, MD_INT, dt_int, not (flags & FLAG_LANDING), own, aw, -ax * inv_g, -ay * inv_g,
                          pull_max)
    return n_row


@jit(inline=True)
def vehicle_step(i, t, state, ref, alt_ref_m, flags, slots, indptr, indices,
                 ids, table, lo, hi, mode, fp, p, out, buf, err, own, pose):
    """:func:`update_mode` then :func:`control_step` (same arguments); returns the
    contracted row's length."""
    update_mode(i, t, state, ids, table, lo, hi, mode, fp)
    return control_step(i, t, state, ref, alt_ref_m, flags, slots, indptr, indices,
                        ids, table, lo, hi, mode, fp, p, out, buf, err, own, pose)
