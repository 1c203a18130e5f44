"""The control law: saturation properties, bounded inputs, the linear-zone polynomial."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightcore import law
from flightcore.params import LawParams, SaturationLevels

finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)
level = st.floats(min_value=1e-3, max_value=10.0)


@settings(deadline=None)
@given(s=finite, m=level)
def test_saturation_is_a_linear_saturation(s, m):
    """Definition 1: s sigma(s) > 0 for s != 0, sigma(s) = s inside, |sigma| <= M."""
    v = law.sat(s, m)
    assert abs(v) <= m
    if abs(s) <= m:
        assert v == s
    if s != 0:
        assert math.copysign(1.0, v) == math.copysign(1.0, s) and v != 0


def test_saturation_is_nondecreasing():
    s = np.linspace(-5, 5, 2001)
    v = np.array([law.sat(x, 1.3) for x in s])
    assert np.all(np.diff(v) >= 0)


@settings(max_examples=300, deadline=None)
@given(state=st.lists(finite, min_size=12, max_size=12), err=st.lists(finite, min_size=4, max_size=4),
       cm=st.tuples(finite, finite), lead=st.booleans())
def test_inputs_are_bounded_for_any_state(state, err, cm, lead):
    """Bounded inputs: |tau_pitch| <= sum of longitudinal levels, |tau_roll| <= lateral sum,
    thrust within [thrust_min, thrust_max], |tau_yaw| <= yaw_torque_max, for any state."""
    p = LawParams()
    out = np.zeros(4)
    law.vehicle_law(np.array(state), np.array(err), 1.0, 0.3, 3.0 if lead else 0.0, cm[0], cm[1], p.packed(), out)
    assert np.all(np.isfinite(out))
    assert abs(out[2]) <= p.longitudinal.torque_bound + 1e-12
    assert abs(out[1]) <= p.lateral.torque_bound + 1e-12
    assert p.thrust_min - 1e-12 <= out[0] <= p.thrust_max + 1e-12
    assert abs(out[3]) <= p.yaw_torque_max + 1e-12


def _closed_loop_matrix(axis: str, p: LawParams, h: float = 1e-6) -> np.ndarray:
    """Jacobian of (pos, vel, angle, rate) under the law in its linear zone.

    Lateral: y'' = roll (eq (11)); longitudinal: x'' = -pitch (eq (9) linearised)."""
    pk = p.packed()

    def f(z):
        pos, vel, ang, rate = z
        s = np.zeros(12)
        out = np.zeros(4)
        err = np.zeros(4)
        if axis == "lat":
            s[law.VY], s[law.ROLL], s[law.P] = vel, ang, rate
            err[1] = pos
            law.vehicle_law(s, err, 0.0, 0.0, 0.0, 0.0, 0.0, pk, out)
            return np.array([vel, ang, rate, out[1]])
        s[law.VX], s[law.PITCH], s[law.Q] = vel, ang, rate
        err[0] = pos
        law.vehicle_law(s, err, 0.0, 0.0, 0.0, 0.0, 0.0, pk, out)
        return np.array([vel, -ang, rate, out[2]])

    a = np.zeros((4, 4))
    for k in range(4):
        e = np.zeros(4)
        e[k] = h
        a[:, k] = (f(e) - f(-e)) / (2 * h)
    return a


@pytest.mark.parametrize("axis", ["lat", "lon"])
@pytest.mark.parametrize("levels", ["uniform", "halved"])
def test_linear_zone_polynomial_is_s_plus_1_to_the_fourth(axis, levels):
    """Laws (25) and (26) give (s+1)^4 = s^4 + 4s^3 + 6s^2 + 4s + 1 in their linear zone."""
    if levels == "uniform":
        p = LawParams()
    else:
        p = LawParams(longitudinal=SaturationLevels.halved(0.75), lateral=SaturationLevels.halved(0.5),
                      integral_level=0.0)  # the integral term needs room below M1 (0.033 here)
    a = _closed_loop_matrix(axis, p)
    np.testing.assert_allclose(np.poly(a), [1, 4, 6, 4, 1], atol=1e-6)


def test_longitudinal_sign_slip_would_be_unstable():
    """Guard the sign pattern of (26): flipping x in the law gives a non-Hurwitz loop."""
    p = LawParams()
    a = _closed_loop_matrix("lon", p)
    a_wrong = a.copy()
    a_wrong[3, 0] *= -1  # position term with the lateral sign
    a_wrong[3, 1] *= -1
    assert np.max(np.linalg.eigvals(a_wrong).real) > 0
    assert np.max(np.linalg.eigvals(a).real) < 0


def test_separated_saturations_matches_eq_25_by_hand():
    m = (0.2, 0.3, 0.4, 0.5)
    rate, ang, vel, pos = 0.1, -0.05, 0.3, 2.0
    expect = -(law.sat(rate, m[3]) + law.sat(rate + ang, m[2]) + law.sat(rate + 2 * ang + vel, m[1])
               + law.sat(rate + 3 * ang + 3 * vel + pos, m[0]))
    assert law.separated_saturations(rate, ang, vel, pos, *m) == pytest.approx(expect, abs=1e-15)
    # terms: 0.1, 0.05, 0.3 (= M2, at its edge), position 2.85 saturated at M1 = 0.2
    assert expect == pytest.approx(-(0.1 + 0.05 + 0.3 + 0.2), abs=1e-15)


def test_leader_input_eq_58():
    p = LawParams().packed()
    assert law.leader_input(3.0, 0.1, p) == pytest.approx(3 * 1.5 * 0.1)
    assert law.leader_input(3.0, 50.0, p) == pytest.approx(3 * 1.5 * 0.8)  # saturated at cm_saturation
    assert law.leader_input(0.0, 5.0, p) == 0.0


def test_heading_consensus_pulls_towards_neighbour_and_wraps():
    p = LawParams().packed()
    err = np.zeros(4)
    own = np.array([0, 0, 1, math.pi - 0.1])
    nbr = np.array([1, 0, 1, -math.pi + 0.1])  # 0.2 rad away across the wrap
    law.accumulate_pair_error(own, np.zeros(4), nbr, np.zeros(4), 1.0, err)
    assert err[3] == pytest.approx(-0.2, abs=1e-12)
    out = np.zeros(4)
    law.vehicle_law(np.zeros(12), err, 0.0, 0.0, 0.0, 0.0, 0.0, p, out)
    assert out[3] > 0  # turns towards the neighbour (increasing yaw through +pi)


def test_hover_thrust_compensates_tilt():
    p = LawParams().packed()
    s = np.zeros(12)
    s[law.Z] = 1.0
    s[law.ROLL] = 0.2
    out = np.zeros(4)
    law.vehicle_law(s, np.zeros(4), 1.0, 0.0, 0.0, 0.0, 0.0, p, out)
    assert out[0] == pytest.approx(1 / math.cos(0.2), rel=1e-12)  # eq (7) at z = z_d


def test_params_refuse_bad_values():
    from flightcore.errors import ConfigError

    with pytest.raises(ConfigError, match="cm_gain_k"):
        LawParams(cm_gain_k=-1.0)
    with pytest.raises(ConfigError, match="m2"):
        SaturationLevels(0.1, float("nan"), 0.1, 0.1)
    with pytest.raises(ConfigError, match="thrust_max"):
        LawParams(thrust_max=0.9)


def test_halved_levels_satisfy_theorem_1():
    s = SaturationLevels.halved(0.75)
    assert s.torque_bound == pytest.approx(0.75)
    assert s.m1 < s.m2 / 2 + 1e-12 and s.m2 < s.m3 / 2 + 1e-12 and s.m3 < s.m4 / 2 + 1e-12
    assert s.m1 == pytest.approx(0.05)
