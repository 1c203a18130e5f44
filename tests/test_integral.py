"""The bounded integral action (flightcore.law, Bounded integral action): bounds, the
paper's law at level 0, the observer, anti-windup, resets, the verdict, and the formation
held in wind end to end."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion import params
from companion.config import Setup
from companion.model import FlightState, Port
from companion.vehicle import Companion
from flightcore import graphs, law, metrics, scenario, step
from flightcore.errors import ConfigError, FormationError, UnstableTopology
from flightcore.params import LawParams
from mavio.codec import FrameCodec
from mavio.link import mavlink2 as mav
from sim_bridge import batch

SQRT3 = math.sqrt(3.0)
finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)
small = st.floats(min_value=-10.0, max_value=10.0, allow_nan=False, allow_infinity=False)
WIND = ["dynamics.model=si", "wind.mean_mps=[2.0,0.0,0.0]", "wind.gust_std_mps=1.0"]


def _law_step(p, state, err, xi, dt, cm=(0.0, 0.0), lead=0.0, z_on=True):
    out = np.zeros(4)
    terms = np.zeros(3)
    law.vehicle_law_integral(state, err, 1.0, 0.0, lead, cm[0], cm[1], p, out, xi, 0, dt, z_on, terms)
    return out, terms


# ------------------------------------------------------------------ bounds and level 0

@settings(max_examples=300, deadline=None)
@given(state=st.lists(finite, min_size=12, max_size=12), err=st.lists(finite, min_size=4, max_size=4),
       xi=st.lists(small, min_size=law.IS_LEN, max_size=law.IS_LEN), cm=st.tuples(finite, finite),
       dt=st.floats(min_value=0.0, max_value=1.0), lead=st.booleans(), landing=st.booleans())
def test_inputs_stay_bounded_with_the_integral_terms_anywhere(state, err, xi, cm, dt, lead, landing):
    """Whatever the integral state holds (saturated integrators, absurd estimates, a thrust
    of 10 weights remembered), every input keeps the paper's bound and every term |iota| <= L."""
    lp = LawParams(integral_gain=0.5)
    xi = np.array(xi)
    out, terms = _law_step(lp.packed(), np.array(state), np.array(err), xi, dt, cm, 3.0 if lead else 0.0,
                           not landing)
    assert np.all(np.isfinite(out)) and np.all(np.isfinite(xi[:law.IS_THRUST]))
    assert abs(out[2]) <= lp.longitudinal.torque_bound + 1e-12
    assert abs(out[1]) <= lp.lateral.torque_bound + 1e-12
    assert lp.thrust_min - 1e-12 <= out[0] <= lp.thrust_max + 1e-12
    assert abs(out[3]) <= lp.yaw_torque_max + 1e-12
    assert np.all(np.abs(terms) <= lp.integral_level + 1e-15)
    assert np.all(np.abs(xi[law.IS_XX:law.IS_XZ + 1]) <= lp.integral_level + 1e-15)
    assert np.all(np.abs(xi[law.IS_DX:law.IS_DZ + 1]) <= law.DIST_MAX)
    if landing:
        assert xi[law.IS_XZ] == 0.0 and xi[law.IS_DZ] == 0.0 and terms[2] == 0.0


@settings(max_examples=200, deadline=None)
@given(state=st.lists(finite, min_size=12, max_size=12), err=st.lists(finite, min_size=4, max_size=4),
       xi=st.lists(small, min_size=law.IS_LEN, max_size=law.IS_LEN), cm=st.tuples(finite, finite),
       dt=st.floats(min_value=0.0, max_value=1.0))
def test_level_zero_is_the_paper_law_bit_for_bit(state, err, xi, cm, dt):
    p = LawParams(integral_level=0.0, integral_gain=0.3).packed()
    s, e = np.array(state), np.array(err)
    xi = np.array(xi)
    out, terms = _law_step(p, s, e, xi, dt, cm, 3.0)
    ref = np.zeros(4)
    law.vehicle_law(s, e, 1.0, 0.0, 3.0, cm[0], cm[1], p, ref)
    assert np.array_equal(out, ref)
    assert np.all(terms == 0.0) and np.all(xi[:law.IS_THRUST] == 0.0) and math.isnan(xi[law.IS_THRUST])


# ------------------------------------------------------------------ the observer

def _hover_state(roll, pitch, v):
    s = np.zeros(12)
    s[law.Z] = 1.0
    s[law.ROLL], s[law.PITCH] = roll, pitch
    s[law.VX:law.VZ + 1] = v
    return s


def test_observer_measures_a_constant_acceleration_and_compensates_it():
    """A vehicle held at a tilt by a constant push d (normalised) it is not commanded to feel:
    the velocity it reports changes by what the paper's model predicts plus d per second.
    d^ converges to d (to 1e-6: it reads the velocity at float32 precision, as MAVLink carries
    it) at the observer's rate, d^' to 0, and the integral terms become 6 d (horizontal) and d
    (vertical): what cancels d in the linear zone."""
    lp = LawParams(observer_rate=8.0, gravity_mps2=9.80665)
    p = lp.packed()
    g = lp.gravity_mps2
    d = np.array([0.02, -0.01, 0.005])
    roll, pitch = 0.05, -0.03
    xi = step.new_mode(0)[step.MD_INT:step.MD_INT_T]
    v = np.zeros(3)
    dt = 0.01
    terms = None
    hist = []
    for k in range(300):
        s = _hover_state(roll, pitch, v)
        out, terms = _law_step(p, s, np.zeros(4), xi, dt if k else 0.0)
        f = out[0]
        model = np.array([-f * math.sin(pitch), f * math.cos(pitch) * math.sin(roll),
                          f * math.cos(roll) * math.cos(pitch) - 1.0])
        v = v + dt * g * (model + d)  # attitude held: the model's acceleration is constant
        hist.append(xi[law.IS_DX:law.IS_DZ + 1].copy())
    np.testing.assert_allclose(xi[law.IS_DX:law.IS_DZ + 1], d, rtol=0, atol=1e-6)
    np.testing.assert_allclose(xi[law.IS_RX:law.IS_RZ + 1], 0.0, atol=1e-5)
    np.testing.assert_allclose(terms, [6 * d[0], 6 * d[1], d[2]], rtol=0, atol=1e-5)
    # first-order at 8 rad/s: 1 - e^-1 of the way after 1/8 s (one step of delay: the first
    # step only stores the state)
    frac = hist[int(round(1 / 8 / dt))][0] / d[0]
    assert 1 - math.exp(-1) - 0.08 < frac < 1 - math.exp(-1) + 0.02


def test_observer_rate_zero_and_gain_zero_leave_the_law_alone():
    lp = LawParams(observer_rate=0.0, integral_gain=0.0)
    s = _hover_state(0.1, 0.05, [0.3, -0.2, 0.1])
    err = np.array([0.4, -0.3, 0.1, 0.0])
    xi = step.new_mode(0)[step.MD_INT:step.MD_INT_T]
    ref = np.zeros(4)
    law.vehicle_law(s, err, 1.0, 0.0, 0.0, 0.0, 0.0, lp.packed(), ref)
    for k in range(5):
        out, terms = _law_step(lp.packed(), s, err, xi, 0.01)
        np.testing.assert_array_equal(out, ref)
        assert np.all(terms == 0.0)


def test_an_observer_switched_on_mid_flight_starts_from_the_current_state():
    """INT_OBS_RATE 0 -> 8 while cruising at 1 m/s: the observer kept the velocity and the
    model terms, so its first estimate is of the push there is (none), not of a stale step."""
    s = _hover_state(0.0, 0.0, [1.0, -0.5, 0.0])
    xi = step.new_mode(0)[step.MD_INT:step.MD_INT_T]
    off = LawParams(observer_rate=0.0).packed()
    for k in range(10):
        _law_step(off, s, np.zeros(4), xi, 0.01 if k else 0.0)
    assert np.all(xi[law.IS_DX:law.IS_DZ + 1] == 0.0)
    on = LawParams(observer_rate=8.0).packed()
    out, terms = _law_step(on, s, np.zeros(4), xi, 0.01)
    # level, hovering thrust: the model predicts no velocity change, and there was none
    np.testing.assert_allclose(xi[law.IS_DX:law.IS_DZ + 1], 0.0, atol=1e-9)


# ------------------------------------------------------------------ integrators, anti-windup

def test_position_integrator_integrates_q_and_is_clamped_at_the_level():
    lp = LawParams(observer_rate=0.0, integral_gain=0.2, integral_level=0.3)
    p = lp.packed()
    xi = step.new_mode(0)[step.MD_INT:step.MD_INT_T]
    err = np.array([0.05, -0.02, 0.0, 0.0])  # normalised (g = 1): q inside sigma_1's linear zone
    s = _hover_state(0.0, 0.0, [0.0, 0.0, 0.0])
    _law_step(p, s, err, xi, 0.1)
    assert xi[law.IS_XX] == pytest.approx(0.2 * 0.1 * 0.05, rel=1e-12)
    assert xi[law.IS_XY] == pytest.approx(0.2 * 0.1 * -0.02, rel=1e-12)
    for _ in range(2000):
        _law_step(p, s, err, xi, 0.1)
    assert xi[law.IS_XX] == 0.3 and xi[law.IS_XY] == pytest.approx(-0.3)  # hit the level and stopped there


def test_position_integrator_does_not_wind_up_while_sigma1_is_saturated():
    """A leader 20 m short of its CM reference: sigma_1 is saturated by the CM term, so the
    integrators hold; once the error is small they integrate again."""
    lp = LawParams(observer_rate=0.0, integral_gain=0.2)
    p = lp.packed()
    xi = step.new_mode(0)[step.MD_INT:step.MD_INT_T]
    s = _hover_state(0.0, 0.0, [0.0, 0.0, 0.0])
    for _ in range(100):
        _law_step(p, s, np.zeros(4), xi, 0.01, cm=(20.0, -20.0), lead=3.0)
    assert xi[law.IS_XX] == 0.0 and xi[law.IS_XY] == 0.0
    _law_step(p, s, np.zeros(4), xi, 0.01, cm=(0.01, 0.0), lead=3.0)
    assert xi[law.IS_XX] < 0.0  # q_x = -u1x: the integrator pushes the way u1 does
    # a follower whose sigma_1 a fast sideways speed saturates: no increment that pushes it
    # further in, but one that pulls it out (unwinding) goes through
    fast = _hover_state(0.0, 0.0, [0.0, 10.0, 0.0])
    xi[law.IS_XY] = 0.2
    _law_step(p, fast, np.array([0.0, 0.01, 0.0, 0.0]), xi, 0.01)
    assert xi[law.IS_XY] == 0.2
    fast[law.VY] = -10.0
    _law_step(p, fast, np.array([0.0, 0.01, 0.0, 0.0]), xi, 0.01)
    assert xi[law.IS_XY] == pytest.approx(0.2 + 0.2 * 0.01 * 0.01)


def test_altitude_integrator_holds_at_the_thrust_bound():
    """Far below its altitude the thrust is at thrust_max: the altitude integrator holds."""
    lp = LawParams(observer_rate=0.0, integral_gain=0.5, altitude_error_saturation=1.5, thrust_max=1.2)
    p = lp.packed()
    xi = step.new_mode(0)[step.MD_INT:step.MD_INT_T]
    s = _hover_state(0.0, 0.0, [0.0, 0.0, 0.0])
    s[law.Z] = -0.5
    out, _ = _law_step(p, s, np.zeros(4), xi, 0.01)
    assert out[0] == 1.2 and xi[law.IS_XZ] == 0.0
    s[law.Z] = 0.98  # close: thrust inside its bounds, the integrator moves
    _law_step(p, s, np.zeros(4), xi, 0.01)
    assert xi[law.IS_XZ] == pytest.approx(0.5 * 0.01 * -0.02)


def test_a_gap_longer_than_int_dt_max_only_stores_the_state():
    m = scenario.load("paper-cyclic", ["law.integral_gain=0.1"]).resolve()
    fp = step.fleet_params(m, 1.0, False)
    mode = step.new_mode(0)
    table = step.new_table(2)
    ids = np.array([1, 2])
    indptr, indices, _ = m.csr()
    s = m.initial_states[0].copy()
    s[law.Z] = 0.9
    args = (np.array([3.0, 0.0, 1.0, 0.0]), 1.0, 0, m.slots, indptr, indices, ids, table, 0, 2, mode, fp,
            m.law.packed(), np.zeros(4), np.zeros(3 * m.n, dtype=np.int64), np.zeros(4), np.zeros(4), np.zeros(4))
    step.vehicle_step(0, 0.0, s, *args)
    step.vehicle_step(0, 0.01, s, *args)
    before = mode[step.MD_INT:step.MD_INT_T].copy()
    step.vehicle_step(0, 0.01 + law.INT_DT_MAX + 0.5, s, *args)
    after = mode[step.MD_INT:step.MD_INT_T]
    assert np.array_equal(after[law.IS_XX:law.IS_XZ + 1], before[law.IS_XX:law.IS_XZ + 1])
    assert np.array_equal(after[law.IS_DX:law.IS_DZ + 1], before[law.IS_DX:law.IS_DZ + 1])
    assert mode[step.MD_INT_T] == pytest.approx(1.51)


# ------------------------------------------------------------------ resets in the companion

def _bench(overrides=()):
    return Companion(1, Setup.load("paper-cyclic", list(overrides)))


def _feed(c, fc, t_ms, z, vx=0.0):
    from companion import messages

    s = np.zeros(12)
    s[0], s[1], s[2], s[6] = 3.0, 2.0, z, vx
    c.receive(Port.AUTOPILOT, fc.relay(messages.attitude(t_ms, s)))
    c.receive(Port.AUTOPILOT, fc.relay(messages.local_position(t_ms, s)))


def test_take_off_resets_the_integral_action_landing_resets_its_altitude_part():
    c = _bench(["companion.autostart=false", "law.integral_gain=0.1", "dynamics.model=si"])
    fc, gcs = FrameCodec(1, mav.MAV_COMP_ID_AUTOPILOT1), FrameCodec(255, 190)

    def cmd(command, p1=0.0, p7=0.0):
        c.receive(Port.RADIO, gcs.relay(mav.MAVLink_command_long_message(1, 191, command, 0, p1, 0, 0, 0, 0, 0, p7)))

    cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    cmd(mav.MAV_CMD_NAV_TAKEOFF)
    assert c.flight.state == FlightState.FLYING
    for k in range(50):  # 0.5 s, climbing with a push it does not command: d^ and xi move
        _feed(c, fc, 10 * k, 0.2 + 0.002 * k, vx=0.01 * k)
    st0 = c.integral_state
    assert st0[law.IS_DX] != 0.0 and st0[law.IS_XZ] != 0.0 and st0[law.IS_DZ] != 0.0
    cmd(mav.MAV_CMD_NAV_LAND)
    _feed(c, fc, 500, 0.3)
    st1 = c.integral_state
    assert c.flight.state == FlightState.LANDING
    assert st1[law.IS_XZ] == 0.0 and st1[law.IS_DZ] == 0.0 and st1[law.IS_DX] != 0.0  # horizontal kept
    cmd(mav.MAV_CMD_NAV_TAKEOFF)  # from LANDING: still airborne, nothing reset
    assert c.integral_state[law.IS_DX] == st1[law.IS_DX]
    cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, 0.0)  # refused: airborne
    c.flight.set(FlightState.DISARMED)
    c.flight.set(FlightState.ARMED)
    cmd(mav.MAV_CMD_NAV_TAKEOFF)
    st2 = c.integral_state
    assert np.all(st2[:law.IS_THRUST] == 0.0) and math.isnan(st2[law.IS_THRUST])
    assert math.isnan(c.faults.mode[step.MD_INT_T])


def test_a_parameter_change_keeps_the_wind_estimate_and_a_lower_level_clamps_it():
    c = _bench(["dynamics.model=si", "law.observer_drag=0"])  # no drag expected: all of it is a push
    fc = FrameCodec(1, mav.MAV_COMP_ID_AUTOPILOT1)
    for k in range(100):
        _feed(c, fc, 10 * k, 1.0, vx=0.003 * k)  # accelerating 0.3 m/s^2 along x, level: a push
    d0 = c.integral_state[law.IS_DX]
    assert d0 == pytest.approx(0.3 / 9.80665, rel=0.05)

    def param(name, value):  # what the fleet agreement installs at the commit of a change of all
        try:
            c.install(params.apply(c.setup, params.BY_NAME[name.decode()], value))
        except (params.ParamRefused, FormationError, ConfigError) as exc:
            return str(exc)
        return None

    param(b"FORM_RADIUS", 1.5)
    assert c.mission.slots[0, 0] == pytest.approx(1.5)
    assert c.integral_state[law.IS_DX] == d0  # kept through the rebuild
    param(b"INT_LEVEL", 0.1)
    _feed(c, fc, 1000, 1.0, vx=3.0)
    assert c.mission.law.integral_level == pytest.approx(0.1)
    assert abs(c._own[0]) <= 0.1 + 1e-12  # the x term, clamped to the new level
    param(b"INT_LEVEL", 0.0)
    _feed(c, fc, 1010, 1.0, vx=3.0)
    assert np.all(c.integral_state[:law.IS_THRUST] == 0.0)
    why = param(b"INT_LEVEL", 0.55)  # above SAT_LAT_M1 = 0.5: refused
    assert why is not None and "integral_level" in why
    assert c.mission.law.integral_level == 0.0


# ------------------------------------------------------------------ parameters, verdict

def test_bad_integral_settings_are_refused_by_name():
    with pytest.raises(ConfigError, match=r"law\.integral_level=-0\.1"):
        scenario.load("paper-cyclic", ["law.integral_level=-0.1"])
    with pytest.raises(ConfigError, match=r"law\.integral_level=0\.5 must be below law\.lateral M1=0\.5"):
        scenario.load("paper-cyclic", ["law.integral_level=0.5"])
    with pytest.raises(ConfigError, match=r"law\.longitudinal M1=0\.05"):
        scenario.load("paper-cyclic", ["law.saturation_profile=halved"])
    with pytest.raises(ConfigError, match=r"law\.observer_rate=2000"):
        scenario.load("paper-cyclic", ["law.observer_rate=2000"])
    with pytest.raises(ConfigError, match=r"law\.integral_gain"):
        scenario.load("paper-cyclic", ["law.integral_gain=nan"])
    with pytest.raises(ConfigError, match=r"law\.integral_levle"):
        scenario.load("paper-cyclic", ["law.integral_levle=0.1"])


def test_verdict_counts_the_integrator_states():
    """k_I > 0 adds a state to every mode: s^5+4s^4+6s^3+4s^2+lambda s+k_I lambda; the
    cyclic triangle's complex mode crosses at k_I ~ 0.18, the chain's survives k_I = 0.3."""
    g = graphs.make_topology("cyclic", 3)
    lams = np.linalg.eigvals(graphs.horizontal_closed_loop_matrix(g, 0, 1.0, False, 1.5))
    for ki in (0.05, 0.1, 0.3):
        want = [max(np.roots([1, 4, 6, 4, lam, ki * lam]).real) for lam in lams]
        np.testing.assert_allclose(graphs.integral_mode_max_real_parts(lams, ki), want, atol=1e-9)
    assert scenario.load("paper-cyclic", ["law.integral_gain=0.1"]).resolve().stability.max_real_part == \
        pytest.approx(-0.0579, abs=1e-4)
    with pytest.raises(UnstableTopology, match=r"k_I=0\.2\).*lower law\.integral_gain"):
        scenario.load("paper-cyclic", ["law.integral_gain=0.2"]).resolve()
    assert scenario.load("paper-chain", ["law.integral_gain=0.3"]).resolve().stability.stable
    # the level switches the integrators off: the paper's verdict
    m = scenario.load("paper-cyclic", ["law.integral_gain=0.2", "law.integral_level=0"]).resolve()
    assert m.stability.max_real_part == pytest.approx(-0.1340, abs=1e-4)
    # the observer alone leaves the verdict as it is (its pole is its own: docs/reproduction.md)
    assert scenario.load("paper-cyclic").resolve().stability.max_real_part == pytest.approx(-0.1340, abs=1e-4)


def test_verdict_checks_the_altitude_integrator():
    """s^3 + a1 s^2 + a2 mu s + k_I a2 mu is Hurwitz for real mu > 0 only while k_I < a1."""
    lap = np.linalg.eigvals(graphs.make_topology("chain", 3).laplacian())
    assert graphs.altitude_integral_max_real_parts(lap, 2.0, 1.0, 1.9).max() < 0
    assert graphs.altitude_integral_max_real_parts(lap, 2.0, 1.0, 2.1).max() > 0
    with pytest.raises(UnstableTopology, match="altitude loop"):
        scenario.load("paper-chain", ["law.integral_gain=0.2", "law.altitude_kd=0.15"]).resolve()


# ------------------------------------------------------------------ end to end

@pytest.fixture(scope="module")
def wind_runs():
    m = scenario.load("paper-cyclic", WIND).resolve()
    m0 = scenario.load("paper-cyclic", WIND + ["law.integral_level=0", "safety.min_separation=0"]).resolve()
    return m, batch.simulate(m, seeds=[0, 1, 2, 3]), m0, batch.simulate(m0)


def _at(res, t):
    return res.states[int(np.argmin(np.abs(res.t - t)))]


def test_formation_holds_in_wind_with_the_defaults(wind_runs):
    """The issue's command (2 m/s mean, 1 m/s gusts), seeds 0-3: at the end (120 s) and at
    the summary's checkpoint (119.95 s) the CM within 0.1 m of (10, 0) and every side within
    0.2 m of sqrt 3; just before the reference change (59.95 s) the same around (3, 0); every
    input inside its bound at every sample."""
    m, r, _, _ = wind_runs
    for t, ref in ((59.95, (3.0, 0.0)), (119.95, (10.0, 0.0)), (120.0, (10.0, 0.0))):
        s = _at(r, t)
        cm = s[:, :, 0:2].mean(axis=1)
        assert np.hypot(*(cm - ref).T).max() <= 0.1
        assert metrics.distance_error(s[:, :, 0:2], m.slots).max() <= 0.2
    lp = m.law
    assert np.abs(r.inputs[..., 2]).max() <= lp.longitudinal.torque_bound + 1e-12
    assert np.abs(r.inputs[..., 1]).max() <= lp.lateral.torque_bound + 1e-12
    assert np.all((r.inputs[..., 0] >= lp.thrust_min) & (r.inputs[..., 0] <= lp.thrust_max))


def test_level_zero_reproduces_the_paper_law_in_wind(wind_runs):
    """integral_level = 0: the figures the issue measured before the integral action (the
    summary's checkpoints, 59.95 s and 119.95 s)."""
    m, _, m0, r0 = wind_runs
    got = []
    for t, ref in ((59.95, (3.0, 0.0)), (119.95, (10.0, 0.0))):
        s = _at(r0, t)[0]
        got += [np.hypot(*(s[:, 0:2].mean(axis=0) - ref)), float(metrics.distance_error(s[:, 0:2], m0.slots))]
    np.testing.assert_allclose(got, [0.9375, 1.4757, 0.7044, 0.4254], atol=1e-4)


def test_observer_rejects_gusts_and_a_steady_wind():
    """Hovering at (3, 0) in 3 m/s with 1 m/s gusts, from 40 s to 120 s: with the integral
    action the CM stays within 0.1 m and the sides within 0.3 m at every sample of 4 runs,
    and the RMS side error is a quarter of the paper law's or less."""
    ov = ["dynamics.model=si", "wind.mean_mps=[0.0,3.0,0.0]", "wind.gust_std_mps=1.0", "duration=120",
          "reference.waypoints=[{t=0,x=3,y=0}]"]
    res = {}
    for lvl in (0.45, 0.0):
        m = scenario.load("paper-cyclic", ov + [f"law.integral_level={lvl}"]).resolve()
        r = batch.simulate(m, seeds=[10, 11, 12, 13])
        keep = r.t >= 40.0
        pos = r.states[keep][..., 0:2]
        de = metrics.pair_distances(pos, metrics.metric_pairs(m.slots[:, :2])) - SQRT3
        res[lvl] = (np.hypot(*(pos.mean(axis=2) - [3.0, 0.0]).transpose(2, 0, 1)), de)
    cm, de = res[0.45]
    assert cm.max() <= 0.1 and np.abs(de).max() <= 0.3
    assert np.sqrt((de ** 2).mean()) <= 0.25 * np.sqrt((res[0.0][1] ** 2).mean())
    assert res[0.0][0].mean() > 0.5  # the paper law's CM sits metres-scale off in that wind
