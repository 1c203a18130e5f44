"""Collision avoidance inside the bounded law (docs/reproduction.md, Collision avoidance):
the paper's checkpoints with it on, every pair kept apart, the bounds with the term
active, off = today's law bit for bit, a head-on crossing, the integrators frozen while
it pushes, and its configuration."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion import params
from companion.config import Setup
from flightcore import fleetconfig, law, metrics, scenario, step
from flightcore.errors import ConfigError, SeparationError
from flightcore.params import LawParams
from sim_bridge import batch

SQRT3 = math.sqrt(3.0)
SEP = 0.6  # safety.min_separation's default, m
finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)
small = st.floats(min_value=-10.0, max_value=10.0, allow_nan=False, allow_infinity=False)


def _min_sep(r):
    """Closest approach of two vehicles over every sample, 3-D centre to centre (m)."""
    return float(metrics.min_separation(r.states[:, 0, :, 0:3])[0].min())


def _assert_paper_checkpoints(r):
    """The paper's checkpoints (CM within 0.05 m of (3, 0) at 59.95 s and (10, 0) at the
    end, every side within 0.05 m of sqrt 3) and |roll|, |pitch| < pi/10 throughout."""
    for t_check, cm_ref in ((59.95, (3.0, 0.0)), (None, (10.0, 0.0))):
        s = r.states[int(np.argmin(np.abs(r.t - t_check))), 0] if t_check else r.states[-1, 0]
        assert np.hypot(*(s[:, 0:2].mean(axis=0) - cm_ref)) < 0.05
        d = metrics.pairwise_distances(s[:, 0:2])[np.triu_indices(3, 1)]
        np.testing.assert_allclose(d, SQRT3, atol=0.05)
    assert np.abs(r.states[..., 3:5]).max() < math.pi / 10


@pytest.fixture(scope="module")
def paper_runs():
    """paper-chain and paper-cyclic with the avoidance (the default) and without."""
    out = {}
    for name in ("paper-chain", "paper-cyclic"):
        for sep in (None, 0.0):
            ov = [] if sep is None else [f"safety.min_separation={sep}"]
            out[name, sep is None] = batch.simulate(scenario.load(name, ov).resolve())
    return out


# ------------------------------------------------------------------ acceptance

@pytest.mark.parametrize("name", ["paper-chain", "paper-cyclic"])
def test_paper_runs_keep_every_pair_apart_and_meet_the_checkpoints(paper_runs, name):
    r = paper_runs[name, True]
    lp = r.mission.law
    assert r.mission.scenario.safety.min_separation == SEP  # on by default
    assert _min_sep(r) >= SEP  # in every sample (measured: 1.082 m chain, 1.142 m cyclic)
    _assert_paper_checkpoints(r)
    assert np.abs(r.inputs[..., 2]).max() <= lp.longitudinal.torque_bound + 1e-12
    assert np.abs(r.inputs[..., 1]).max() <= lp.lateral.torque_bound + 1e-12
    assert lp.thrust_min - 1e-12 <= r.inputs[..., 0].min() and r.inputs[..., 0].max() <= lp.thrust_max + 1e-12


def test_the_decagon_from_a_random_start_keeps_the_separation():
    """benchmarks/avoidance/polygon10-random.toml (10 vehicles, complete graph, from a seeded
    random start to a decagon): every pair at least 0.6 m apart in every sample (measured
    0.681 m; 0.587 m before the pull against the push was bounded, 0.539 m without the
    avoidance), and the decagon formed at the end."""
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "avoidance" / "polygon10-random.toml"
    r = batch.simulate(scenario.load(str(path)).resolve())
    sep = float(metrics.min_separation(r.states[:, 0, :, 0:3])[0].min())
    assert sep >= SEP, sep
    end = r.states[-1, 0]
    d = metrics.pairwise_distances(end[:, 0:2])
    side = 2 * 2.0 * math.sin(math.pi / 10)  # circumradius 2 m
    ring = [d[k, (k + 1) % 10] for k in range(10)]
    np.testing.assert_allclose(ring, side, atol=0.01)
    assert np.abs(r.states[..., 3:5]).max() < 0.45  # the start's tilt (measured 0.386 rad)


@pytest.mark.parametrize("name", ["paper-chain", "paper-cyclic"])
def test_the_si_model_keeps_every_pair_apart_and_meets_the_checkpoints(name):
    """The SI model (g = 9.81): the push's normalised authority holds the separation where a
    push of `level` m alone (safety.authority=0) let paper-cyclic's vehicles 1 and 3 close
    to 0.525 m after the reference change (measured with it: 1.378 m chain, 0.757 m cyclic)."""
    r = batch.simulate(scenario.load(name, ["dynamics.model=si"]).resolve())
    assert _min_sep(r) >= SEP
    _assert_paper_checkpoints(r)
    if name == "paper-cyclic":
        weak = batch.simulate(scenario.load(name, ["dynamics.model=si", "safety.authority=0"]).resolve())
        assert _min_sep(weak) == pytest.approx(0.525, abs=0.005)


@pytest.mark.parametrize("name,today", [("paper-chain", 0.30527), ("paper-cyclic", 0.5438)])
def test_off_reproduces_todays_closest_approach(paper_runs, name, today):
    assert abs(_min_sep(paper_runs[name, False]) - today) < 5e-5


def test_batch_summary_reports_the_separation(tmp_path):
    """`sim-bridge batch --scenario paper-chain` (avoidance on by default): summary.json's
    min_separation_m is at least 0.6 m."""
    from sim_bridge import cli

    assert cli.main(["batch", "--scenario", "paper-chain", "--out", str(tmp_path / "on")]) == 0
    on = json.loads((tmp_path / "on" / "summary.json").read_text())
    assert on["min_separation_m"] >= SEP


def test_an_avoidance_that_never_acts_changes_nothing():
    """With the term on but never within reach (paper-cyclic comes no closer than 0.54 m;
    reach 0.11 m here), the trajectory is the one without avoidance, bit for bit: the law
    is untouched while nobody is within reach."""
    off = batch.simulate(scenario.load("paper-cyclic", ["safety.min_separation=0", "duration=20"]).resolve())
    idle = batch.simulate(scenario.load("paper-cyclic", ["safety.min_separation=0.1", "safety.margin=0.01",
                                                         "safety.lag=0", "safety.decel=10", "duration=20"]).resolve())
    # the term is on (reach min_separation + margin = 0.11 m, no lag) where the other run has none,
    # and never within reach: equal runs are then the term idle, not the term missing
    assert idle.mission.avoid_range_m == pytest.approx(0.1 + 0.01, abs=1e-12) and off.mission.avoid_range_m == 0.0
    assert _min_sep(off) > 0.5
    np.testing.assert_array_equal(off.states, idle.states)
    np.testing.assert_array_equal(off.inputs, idle.inputs)


# ------------------------------------------------------------------ the law: bounds, off, anti-windup

@settings(max_examples=300, deadline=None)
@given(state=st.lists(finite, min_size=12, max_size=12), err=st.lists(finite, min_size=4, max_size=4),
       xi=st.lists(small, min_size=law.IS_LEN, max_size=law.IS_LEN), cm=st.tuples(finite, finite),
       dt=st.floats(min_value=0.0, max_value=1.0), lead=st.booleans(), integral=st.booleans(),
       aw=st.floats(min_value=0.0, max_value=1.0), push=st.tuples(finite, finite),
       pull_max=st.floats(min_value=0.0, max_value=10.0))
def test_inputs_stay_bounded_with_the_avoidance_term_anywhere(state, err, xi, cm, dt, lead, integral, aw, push,
                                                              pull_max):
    """Whatever the avoidance term holds (any weight, any push, any bound on the pull, with or
    without the integral terms), every input keeps the paper's bound: |tau| <= M1 + M2 + M3 +
    M4, thrust in its bounds."""
    lp = LawParams(integral_gain=0.5) if integral else LawParams(integral_level=0.0)
    out = np.zeros(4)
    terms = np.zeros(3)
    law.vehicle_law_avoid(np.array(state), np.array(err), 1.0, 0.0, 3.0 if lead else 0.0, cm[0], cm[1],
                          lp.packed(), out, np.array(xi), 0, dt, True, terms, aw, push[0], push[1], pull_max)
    assert np.all(np.isfinite(out))
    assert abs(out[2]) <= lp.longitudinal.torque_bound + 1e-12
    assert abs(out[1]) <= lp.lateral.torque_bound + 1e-12
    assert lp.thrust_min - 1e-12 <= out[0] <= lp.thrust_max + 1e-12
    assert abs(out[3]) <= lp.yaw_torque_max + 1e-12


@settings(max_examples=200, deadline=None)
@given(state=st.lists(finite, min_size=12, max_size=12), err=st.lists(finite, min_size=4, max_size=4),
       xi=st.lists(small, min_size=law.IS_LEN, max_size=law.IS_LEN), cm=st.tuples(finite, finite),
       dt=st.floats(min_value=0.0, max_value=1.0), integral=st.booleans())
def test_no_term_is_the_law_without_avoidance_bit_for_bit(state, err, xi, cm, dt, integral):
    p = (LawParams(integral_gain=0.3) if integral else LawParams(integral_level=0.0)).packed()
    s, e = np.array(state), np.array(err)
    a, b = np.array(xi), np.array(xi)
    out_a, out_b, ta, tb = np.zeros(4), np.zeros(4), np.zeros(3), np.zeros(3)
    law.vehicle_law_avoid(s, e, 1.0, 0.0, 3.0, cm[0], cm[1], p, out_a, a, 0, dt, True, ta, 0.0, 0.0, 0.0)
    law.vehicle_law_integral(s, e, 1.0, 0.0, 3.0, cm[0], cm[1], p, out_b, b, 0, dt, True, tb)
    assert np.array_equal(out_a, out_b) and np.array_equal(ta, tb)
    assert np.array_equal(a, b, equal_nan=True)
    if not integral:
        ref = np.zeros(4)
        law.vehicle_law(s, e, 1.0, 0.0, 3.0, cm[0], cm[1], p, ref)
        assert np.array_equal(out_a, ref)


def test_full_weight_replaces_the_position_term():
    """aw = 1: the consensus and CM terms are out of sigma_1, the push alone holds it."""
    p = LawParams(integral_level=0.0).packed()
    s = np.zeros(12)
    s[law.Z] = 1.0
    out_far, out_push, out_only = np.zeros(4), np.zeros(4), np.zeros(4)
    xi, terms = step.new_mode(0)[step.MD_INT:step.MD_INT_T], np.zeros(3)
    law.vehicle_law_avoid(s, np.array([5.0, -3.0, 0, 0]), 1.0, 0.0, 3.0, 2.0, 1.0, p, out_far, xi.copy(), 0,
                          0.0, True, terms, 1.0, 0.2, -0.1)
    law.vehicle_law_avoid(s, np.zeros(4), 1.0, 0.0, 0.0, 0.0, 0.0, p, out_only, xi.copy(), 0, 0.0, True,
                          terms, 1.0, 0.2, -0.1)
    np.testing.assert_array_equal(out_far, out_only)
    # a positive push term moves the vehicle to -x and -y: pitch up (x'' = -pitch), roll left
    law.vehicle_law_avoid(s, np.zeros(4), 1.0, 0.0, 0.0, 0.0, 0.0, p, out_push, xi.copy(), 0, 0.0, True,
                          terms, 1.0, 0.2, 0.2)
    assert out_push[2] > 0 and out_push[1] < 0


def _lon_lat(err, aw, push, pull_max):
    p = LawParams(integral_level=0.0).packed()
    s = np.zeros(12)
    s[law.Z] = 1.0
    out = np.zeros(4)
    xi, terms = step.new_mode(0)[step.MD_INT:step.MD_INT_T], np.zeros(3)
    law.vehicle_law_avoid(s, np.array([err[0], err[1], 0.0, 0.0]), 1.0, 0.0, 0.0, 0.0, 0.0, p, out, xi, 0, 0.0,
                          True, terms, aw, push[0], push[1], pull_max)
    return out[1], out[2]


def test_the_pull_against_the_push_is_bounded_while_it_acts():
    """pull_max bounds w times q's component against the push: a consensus error of 8 against
    a push along +x (a vehicle far from its slot, beyond the one it avoids) at w = 0.5 pulls
    like one of 1.5 (0.5 x 1.5 = 0.75, the bound), its part across the push (3) kept; an
    error along the push, one within the bound, w = 0 or pull_max = 0 change nothing (bit
    for bit)."""
    push = (0.5, 0.0)
    far = _lon_lat((-8.0, 3.0), 0.5, push, 0.75)
    assert far == _lon_lat((-1.5, 3.0), 0.5, push, 0.0)
    assert far != _lon_lat((-8.0, 3.0), 0.5, push, 0.0)
    for err, aw in (((8.0, 3.0), 0.5), ((-1.0, 3.0), 0.5), ((-8.0, 3.0), 0.0)):
        assert _lon_lat(err, aw, push, 0.75) == _lon_lat(err, aw, push, 0.0), (err, aw)


def test_integrators_do_not_wind_up_against_the_push():
    """With k_I > 0, while the term pushes, the horizontal position-error integrators drop the
    part of their increment against the push (which would take the vehicle back towards the
    one it avoids): from 0 they move only across it; an increment along the push keeps its
    direction, (1 - m) of it (m the push's recent weight) and leaking, and the altitude
    integrator is kept whole; once the push is gone they still integrate."""
    lp = LawParams(integral_gain=0.5)
    p = lp.packed()
    s = np.zeros(12)
    s[law.Z] = 0.8
    err = np.array([0.3, -0.2, 0.0, 0.0])
    out, terms = np.zeros(4), np.zeros(3)

    def run(push, steps=50, xi=None):
        xi = step.new_mode(0)[step.MD_INT:step.MD_INT_T] if xi is None else xi
        for k in range(steps):
            law.vehicle_law_avoid(s, err, 1.0, 0.0, 0.0, 0.0, 0.0, p, out, xi, 0, 0.01 if k else 0.0, True,
                                  terms, 0.4 if any(push) else 0.0, push[0], push[1])
        return xi

    free = run((0.0, 0.0))
    assert free[law.IS_AW] == 0.0
    against = run((-0.1, 0.1))  # the increment (0.3, -0.2) k dt has a part against (-0.1, 0.1)
    assert abs(against[law.IS_XX] * -0.1 + against[law.IS_XY] * 0.1) < 1e-12
    assert against[law.IS_XX] > 0 and against[law.IS_XZ] == free[law.IS_XZ] != 0.0
    along = run((0.1, -0.1))
    assert along[law.IS_AW] == 0.4
    assert along[law.IS_XX] * free[law.IS_XY] == pytest.approx(along[law.IS_XY] * free[law.IS_XX], abs=1e-15)
    assert 0.0 < along[law.IS_XX] < 0.6 * free[law.IS_XX] and along[law.IS_XZ] == free[law.IS_XZ]
    before = against[law.IS_XY]
    run((0.0, 0.0), 10, against)
    assert against[law.IS_XY] < before


def test_integrators_leak_after_the_push_and_then_integrate_as_before():
    """The push's recent weight m follows its weight up at once and decays at
    ``AVOID_MEMORY_S`` once it is gone (0 below ``AVOID_MEMORY_MIN``); while it is above 0 the
    horizontal integrators leak at ``m INT_LEAK``; at 0 they integrate as if no push had
    been, bit for bit."""
    p = LawParams(integral_gain=0.1).packed()
    s = np.zeros(12)
    s[law.Z] = 1.0
    out, terms = np.zeros(4), np.zeros(3)
    zero = np.zeros(4)
    xi = step.new_mode(0)[step.MD_INT:step.MD_INT_T]
    law.vehicle_law_avoid(s, zero, 1.0, 0.0, 0.0, 0.0, 0.0, p, out, xi, 0, 0.0, True, terms, 1.0, 0.05, 0.0)
    assert xi[law.IS_AW] == 1.0
    xi[law.IS_XX] = 0.2  # held through the manoeuvre; no position error now (q = 0)
    law.vehicle_law_avoid(s, zero, 1.0, 0.0, 0.0, 0.0, 0.0, p, out, xi, 0, 0.5, True, terms, 0.0, 0.0, 0.0)
    m = math.exp(-0.5 / law.AVOID_MEMORY_S)
    assert xi[law.IS_AW] == pytest.approx(m, rel=1e-12)
    assert xi[law.IS_XX] == pytest.approx(0.2 * math.exp(-law.INT_LEAK * m * 0.5), rel=1e-12)
    for _ in range(int(law.AVOID_MEMORY_S * math.log(1.0 / law.AVOID_MEMORY_MIN)) + 1):
        law.vehicle_law_avoid(s, zero, 1.0, 0.0, 0.0, 0.0, 0.0, p, out, xi, 0, 1.0, True, terms, 0.0, 0.0, 0.0)
    assert xi[law.IS_AW] == 0.0
    err = np.array([0.3, -0.2, 0.0, 0.0])
    mine, fresh = xi.copy(), xi.copy()
    law.vehicle_law_avoid(s, err, 1.0, 0.0, 0.0, 0.0, 0.0, p, out, mine, 0, 0.01, True, terms, 0.0, 0.0, 0.0)
    law.vehicle_law_integral(s, err, 1.0, 0.0, 0.0, 0.0, 0.0, p, out, fresh, 0, 0.01, True, terms)
    assert np.array_equal(mine, fresh)
    assert mine[law.IS_XX] - xi[law.IS_XX] == pytest.approx(0.1 * 0.01 * 0.3, rel=1e-9)  # k_I dt q_x, whole


# ------------------------------------------------------------------ the step's term

def _table(rows):
    """A neighbour table heard now: rows of (id, x, y, z, vx, vy, vz)."""
    tab = step.new_table(len(rows))
    ids = np.array([r[0] for r in rows], dtype=np.int64)
    for e, (_, x, y, z, vx, vy, vz) in enumerate(rows):
        tab[e, [step.NB_X, step.NB_Y, step.NB_Z, step.NB_VX, step.NB_VY, step.NB_VZ]] = x, y, z, vx, vy, vz
        tab[e, step.NB_TPOS] = tab[e, step.NB_TATT] = 0.0
    return ids, tab


def _fp(n=3, model="paper", **safety):
    ov = [f"vehicles.count={n}", "formation.shape=polygon", "formation.radius=3", "topology.kind=complete",
          "law.normalise_consensus=true", f"dynamics.model={model}"] + [f"safety.{k}={v}" for k, v in safety.items()]
    m = scenario.load("paper-cyclic", ov).resolve()
    return step.fleet_params(m, 1.0, False)


@settings(max_examples=200, deadline=None)
@given(pts=st.lists(st.tuples(*[st.floats(-1.5, 1.5)] * 6), min_size=1, max_size=6),
       own_v=st.tuples(*[st.floats(-2, 2)] * 3), model=st.sampled_from(["paper", "si"]))
def test_the_push_is_bounded_and_its_weight_in_0_1(pts, own_v, model):
    fp = _fp(8, model)
    ids, tab = _table([(k + 1, *p) for k, p in enumerate(pts)])
    res = np.zeros(3)
    step.avoidance(0, 0.0, np.zeros(4), np.array(own_v), ids, tab, 0, len(pts), fp, np.zeros(4), res)
    assert 0.0 <= res[0] <= 1.0
    bound = max(fp[step.FP_SAFE_LEVEL], fp[step.FP_SAFE_AUTH])  # authority g: 0.3 m paper, 2.94 m SI
    assert math.hypot(res[1], res[2]) <= bound * (1 + 1e-12)
    if res[0] == 0.0:
        assert res[1] == 0.0 and res[2] == 0.0


def test_a_predicted_breach_raises_the_push_to_its_normalised_authority():
    """On the SI model (g = 9.81) the push of `level` m is 0.076 normalised; once d_eff is
    below min_separation it rises to `authority` (0.3 normalised: 2.94 m) over one span
    (0.5 m here: reach 1.1 m); on the paper model `level` is the larger and nothing changes."""
    si, paper = _fp(4, "si"), _fp(4, "paper")
    g = 9.80665  # the SI model's gravity
    assert si[step.FP_SAFE_AUTH] == pytest.approx(0.3 * g) and paper[step.FP_SAFE_AUTH] == pytest.approx(0.3)
    lvl = si[step.FP_SAFE_LEVEL]
    res = np.zeros(3)
    own = np.zeros(4)

    def push(fp, d):  # a neighbour d m ahead (+x), both at rest: d_eff = d
        ids, tab = _table([(1, d, 0.0, 0.0, 0.0, 0.0, 0.0)])
        step.avoidance(0, 0.0, own, np.zeros(3), ids, tab, 0, 1, fp, np.zeros(4), res)
        return res[0], math.hypot(res[1], res[2])

    # d = 0.75 m: s = 0.7, no breach predicted: level times s |n + n_left| on both models
    for fp in (si, paper):
        w, a = push(fp, 0.75)
        assert w == pytest.approx(0.7) and a == pytest.approx(lvl * 0.7 * math.sqrt(2))
    # d = 0.35 m: s = 1.5, halfway through the ramp: level (clipped) + half the way to authority g
    w, a = push(si, 0.35)
    assert w == 1.0 and a == pytest.approx(lvl + 0.5 * (0.3 * g - lvl), rel=1e-9)
    assert push(paper, 0.35)[1] == pytest.approx(lvl, rel=1e-12)  # clipped to level, no more
    # d = 0.05 m: s = 2.1, past the ramp: the whole authority, in the push's direction
    w, a = push(si, 0.05)
    assert a == pytest.approx(0.3 * g, rel=1e-9) and res[1] < 0 and res[2] < 0
    # authority 0: the push stays at level
    assert push(_fp(4, "si", authority=0), 0.05)[1] == pytest.approx(lvl, rel=1e-12)


def test_the_push_points_away_turns_left_and_counts_every_fresh_entry():
    fp = _fp(4)
    res = np.zeros(3)
    own = np.zeros(4)
    # a vehicle 0.7 m ahead (+x), both at rest: pushed back along n = (-1, 0), and by `turn`
    # along n turned a quarter left, (0, -1)
    ids, tab = _table([(1, 0.7, 0.0, 0.0, 0.0, 0.0, 0.0)])
    step.avoidance(0, 0.0, own, np.zeros(3), ids, tab, 0, 1, fp, np.zeros(4), res)
    assert 0 < res[0] < 1 and res[1] < 0 and res[2] < 0
    np.testing.assert_allclose(res[2] / res[1], fp[step.FP_SAFE_TURN])
    # far (1.2 m, beyond the 1.1 m reach) and at rest: nothing; closing at 0.5 m/s: within reach
    ids, tab = _table([(1, 1.2, 0.0, 0.0, 0.0, 0.0, 0.0)])
    step.avoidance(0, 0.0, own, np.zeros(3), ids, tab, 0, 1, fp, np.zeros(4), res)
    assert res[0] == 0.0
    step.avoidance(0, 0.0, own, np.array([0.5, 0.0, 0.0]), ids, tab, 0, 1, fp, np.zeros(4), res)
    assert res[0] > 0 and res[1] < 0
    # a vehicle of another configuration (not participating) is an obstacle all the same; a
    # stale one (older than the timeout) is not, nor is the own row
    ids, tab = _table([(0, 0.1, 0.0, 0.0, 0, 0, 0), (1, 0.5, 0.0, 0.0, 0, 0, 0), (2, -0.5, 0.0, 0.0, 0, 0, 0)])
    tab[1, step.NB_PART] = 0.0
    tab[2, step.NB_TPOS] = -5.0
    step.avoidance(0, 0.0, own, np.zeros(3), ids, tab, 0, 3, fp, np.zeros(4), res)
    assert res[0] > 0 and res[1] < 0  # pushed away from vehicle 1 (+x) only
    # 3-D: 0.7 m above is within reach, 1.2 m above is not
    for z, hit in ((0.7, True), (1.2, False)):
        ids, tab = _table([(1, 0.0, 0.0, z, 0, 0, 0)])
        step.avoidance(0, 0.0, own, np.zeros(3), ids, tab, 0, 1, fp, np.zeros(4), res)
        assert (res[0] > 0) == hit
    # one right above the other (no horizontal direction): the lower index goes -x
    ids, tab = _table([(1, 0.0, 0.0, 0.3, 0, 0, 0)])
    step.avoidance(0, 0.0, own, np.zeros(3), ids, tab, 0, 1, fp, np.zeros(4), res)
    assert res[0] == 1.0 and res[1] < 0
    # off: nothing, whatever is near
    fp0 = _fp(4, min_separation=0)
    ids, tab = _table([(1, 0.1, 0.0, 0.0, 0, 0, 0)])
    step.avoidance(0, 0.0, own, np.zeros(3), ids, tab, 0, 1, fp0, np.zeros(4), res)
    assert np.all(res == 0.0)


def _crossing(sep=None, reverse="line", duration=40.0):
    ov = ["vehicles.count=2", "formation.shape=custom", "formation.slots=[[-1.0, 0.0], [1.0, 0.0]]",
          "vehicles.initial_positions=[[2.0, 0.0, 1.0], [-2.0, 0.0, 1.0]]", "topology.kind=complete",
          "reference.waypoints=[{t=0.0, x=0.0, y=0.0}]", f"duration={duration}"]
    if sep is not None:
        ov.append(f"safety.min_separation={sep}")
    m = scenario.load("paper-cyclic", ov).resolve()
    return m, batch.simulate(m)


def test_head_on_crossing_keeps_the_separation():
    """Two vehicles at 1 m altitude, 4 m apart on the x axis, each with its slot on the other
    side: exactly head on. Without avoidance they fly through each other; with it they pass
    side by side (the quarter-left turn breaks the symmetry) at least 0.6 m apart, and reach
    their slots."""
    _, off = _crossing(0)
    assert _min_sep(off) < 0.05
    m, on = _crossing()
    assert _min_sep(on) >= SEP
    s = on.states[-1, 0]
    assert metrics.slot_error(s[:, 0:2], m.slots[:, 0:2]) < 0.05
    assert np.abs(on.states[..., 3:5]).max() < math.pi / 10


# ------------------------------------------------------------------ configuration

def test_safety_section_is_typed_and_refuses_unknown_keys():
    sc = scenario.load("paper-cyclic")
    assert (sc.safety.min_separation, sc.safety.margin) == (0.6, 0.5)
    with pytest.raises(ConfigError, match=r"safety\.min_sep\b"):
        scenario.load("paper-cyclic", ["safety.min_sep=1"])
    with pytest.raises(ConfigError, match=r"safety\.min_separation=-1"):
        scenario.load("paper-cyclic", ["safety.min_separation=-1"])
    with pytest.raises(ConfigError, match=r"safety\.margin=0"):
        scenario.load("paper-cyclic", ["safety.margin=0"])


def test_slots_closer_than_the_separation_are_refused_and_close_ones_shrink_the_reach():
    with pytest.raises(SeparationError, match=r"safety\.min_separation=0\.6"):
        scenario.load("line-x", ["formation.spacing=0.5"]).resolve()
    assert scenario.load("line-x", ["formation.spacing=0.5", "safety.min_separation=0"]).resolve()
    assert scenario.load("paper-cyclic").resolve().avoid_range_m == pytest.approx(1.1)
    # a line at 0.8 m: the term starts a tenth of the clearance inside the slots' distance
    assert scenario.load("line-x", ["formation.spacing=0.8"]).resolve().avoid_range_m == pytest.approx(0.78)
    assert scenario.load("paper-cyclic", ["safety.min_separation=0"]).resolve().avoid_range_m == 0.0


def test_safe_min_sep_parameter_is_fleet_wide_and_in_the_configuration_id():
    k = params.find("SAFE_MIN_SEP")
    assert k is not None and params.PARAMS[k].fleet and k in params.FLEET
    setup = Setup.load("paper-cyclic")
    assert params.value(setup, k) == pytest.approx(0.6)
    off = params.apply(setup, k, 0.0)
    assert off.scenario.safety.min_separation == 0.0
    assert fleetconfig.config_hash(off.scenario) != fleetconfig.config_hash(setup.scenario)
    assert "safety" in fleetconfig.fleet_values(setup.scenario)
    with pytest.raises(params.ParamRefused, match="out of range"):
        params.checked(k, -1.0)
