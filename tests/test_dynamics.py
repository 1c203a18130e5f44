"""Dynamics: the paper model (1)-(6), RK4 accuracy, the ground plane, SI -> normalised reduction."""

import math

import numpy as np
import pytest

from flightcore import law
from flightcore.params import LawParams
from sim_bridge import dynamics


def si_unit_vehicle(fmax=100.0, drag=0.0):
    vp = np.zeros(dynamics.N_VEHICLE)
    vp[dynamics.MASS] = 1.0
    vp[dynamics.JX] = vp[dynamics.JY] = vp[dynamics.JZ] = 1.0
    vp[dynamics.GRAV] = 1.0
    vp[dynamics.ARM] = 4.0  # long arms so unit-inertia torques need no negative rotor force
    vp[dynamics.YAWC] = 2.0
    vp[dynamics.FMAX] = fmax
    vp[dynamics.DRAG] = drag
    return vp


def test_paper_model_equations():
    s = np.zeros(12)
    s[3], s[4] = 0.1, -0.2
    u = np.array([1.3, 0.4, -0.5, 0.6])
    ds = np.zeros(12)
    dynamics.deriv_paper(s, u, ds)
    assert ds[6] == pytest.approx(-1.3 * math.sin(-0.2))  # (1)
    assert ds[7] == pytest.approx(1.3 * math.cos(-0.2) * math.sin(0.1))  # (2)
    assert ds[8] == pytest.approx(1.3 * math.cos(-0.2) * math.cos(0.1) - 1)  # (3)
    np.testing.assert_allclose(ds[9:12], u[1:])  # (4)-(6)


def test_hover_is_an_equilibrium():
    s = np.zeros(12)
    s[2] = 1.0
    out = dynamics.step(s, np.array([1.0, 0, 0, 0]), 0.01)
    np.testing.assert_allclose(out, s, atol=1e-14)


def test_rk4_is_fourth_order():
    """Halving dt divides the global error by ~16 on a smooth manoeuvre (constant tilt and thrust)."""
    s0 = np.zeros(12)
    s0[2] = 5.0
    u = np.array([1.2, 0.05, -0.03, 0.02])

    def run(dt, t=2.0):
        s = s0.copy()
        for _ in range(int(round(t / dt))):
            s = dynamics.step(s, u, dt)
        return s

    ref = run(0.0005)
    e1 = np.abs(run(0.02) - ref).max()
    e2 = np.abs(run(0.01) - ref).max()
    assert 12 < e1 / e2 < 20


def test_ground_holds_vehicle_until_thrust_exceeds_weight():
    s = np.zeros(12)
    s[3] = 0.1
    for _ in range(100):
        s = dynamics.step(s, np.array([0.8, 0.5, 0.5, 0.0]), 0.01)
    assert s[2] == 0.0 and np.all(s[6:9] == 0.0) and s[3] == 0.0
    for _ in range(100):
        s = dynamics.step(s, np.array([1.5, 0.0, 0.0, 0.0]), 0.01)
    assert s[2] == pytest.approx(0.5 * 0.5 * 1.0 ** 2, rel=1e-6)  # z = a t^2 / 2 with a = 0.5


def test_landing_stops_on_the_ground():
    s = np.zeros(12)
    s[2], s[8] = 0.5, -1.0
    for _ in range(200):
        s = dynamics.step(s, np.array([0.5, 0, 0, 0]), 0.01)
    assert s[2] == 0.0 and s[8] == 0.0


def test_mixer_reproduces_unclipped_command_and_clips():
    vp = si_unit_vehicle()
    w = np.zeros(4)
    dynamics.mix_x(np.array([1.1, 0.2, -0.1, 0.05]), vp, w)
    np.testing.assert_allclose(w, [1.1, 0.2, -0.1, 0.05], atol=1e-12)
    vp = si_unit_vehicle(fmax=0.3)
    dynamics.mix_x(np.array([2.0, 0.0, 0.0, 0.0]), vp, w)
    assert w[0] == pytest.approx(1.2)  # four rotors at 0.3


def _closed_loop(model, vp, t=6.0, dt=0.001, ctrl_every=10):
    """One vehicle flying to a lateral/longitudinal offset under the law, heading held at 0
    (the paper model leaves yaw out of eqs (1)-(2); the SI model rotates thrust with yaw)."""
    p = LawParams().packed()
    s = np.zeros(12)
    s[2] = 1.0
    out = np.zeros(4)
    traj = []
    for k in range(int(round(t / dt))):
        if k % ctrl_every == 0:
            err = np.array([s[0] - 0.3, s[1] + 0.2, 0.0, s[5]])
            law.vehicle_law(s, err, 1.0, 0.0, 0.0, 0.0, 0.0, p, out)
        s = dynamics.step(s, out, dt, model=model, vehicle=vp)
        traj.append(s.copy())
    return np.array(traj)


def test_si_model_reduces_to_the_paper_model():
    """m = 1, g = 1, J = I, no drag, wide rotor limits: the SI model flies like eqs (1)-(6)."""
    a = _closed_loop(dynamics.MODEL_PAPER, np.zeros(dynamics.N_VEHICLE))
    b = _closed_loop(dynamics.MODEL_SI, si_unit_vehicle())
    assert np.abs(a[:, 0:3] - b[:, 0:3]).max() < 2e-3  # metres, over a 0.36 m manoeuvre
    assert np.abs(a[:, 3:6] - b[:, 3:6]).max() < 5e-3  # radians
    # and both actually moved towards the offsets
    assert a[-1, 0] == pytest.approx(0.3, abs=0.05) and a[-1, 1] == pytest.approx(-0.2, abs=0.05)


def test_si_vehicle_with_earth_gravity_converges_with_normalised_law():
    """With g = 9.81 the law normalises lengths by g and still converges."""
    vp = si_unit_vehicle()
    vp[dynamics.MASS], vp[dynamics.GRAV] = 0.5, 9.80665
    vp[dynamics.JX] = vp[dynamics.JY] = 2.3e-3
    vp[dynamics.JZ] = 4e-3
    vp[dynamics.FMAX] = 2 * 0.5 * 9.80665 / 4
    p = LawParams(gravity_mps2=9.80665).packed()
    s = np.zeros(12)
    out = np.zeros(4)
    for k in range(20000):
        if k % 10 == 0:
            err = np.array([s[0] - 2.0, s[1] - 1.0, 0.0, s[5] - 0.5])
            law.vehicle_law(s, err, 1.0, 0.0, 0.0, 0.0, 0.0, p, out)
        s = dynamics.step(s, out, 0.001, model=dynamics.MODEL_SI, vehicle=vp)
    np.testing.assert_allclose(s[[0, 1, 2, 5]], [2.0, 1.0, 1.0, 0.5], atol=0.02)


def test_closed_form_paper_step_equals_generic_rk4():
    """rk4_step_paper (angle-addition trig, closed-form stages) gives the classical RK4 numbers."""
    rng = np.random.default_rng(1)
    k = [np.zeros(12) for _ in range(5)]
    for _ in range(50):
        s = rng.normal(size=12) * np.array([3, 3, 3, 0.4, 0.4, 2, 1, 1, 1, 2, 2, 2])
        s[2] = abs(s[2]) + 1.0
        u = np.array([rng.uniform(0.5, 2.0), *rng.normal(size=3)])
        a = s.copy()
        b = s.copy()
        trig = np.zeros(4)
        dynamics.paper_trig(b, trig)
        for _ in range(10):
            dynamics.rk4_step(dynamics.MODEL_PAPER, a, u, np.zeros(9), np.zeros(3), 0.001, *k, np.zeros(4))
            dynamics.rk4_step_paper(b, u, 0.001, trig)
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-12)
        np.testing.assert_allclose(trig, [np.sin(b[3]), np.cos(b[3]), np.sin(b[4]), np.cos(b[4])], atol=1e-13)
    # a fast spin takes the libm branch and still agrees
    s = np.zeros(12)
    s[2], s[9] = 1.0, 400.0
    a, b = s.copy(), s.copy()
    trig = np.zeros(4)
    dynamics.paper_trig(b, trig)
    dynamics.rk4_step(dynamics.MODEL_PAPER, a, np.array([1.0, 0, 0, 0]), np.zeros(9), np.zeros(3), 0.001, *k,
                      np.zeros(4))
    dynamics.rk4_step_paper(b, np.array([1.0, 0, 0, 0]), 0.001, trig)
    np.testing.assert_allclose(b, a, atol=1e-12)


def _one_at_a_time(states, inputs, n_steps, dt, out_every, g0=0, sample0=0, n_samples=None):
    """rk4_step_paper on each vehicle of (R, N, 12) in turn, with the kernel's sampling
    (before global step g0 + st when it is a multiple of out_every, into sample
    (g0 + st) // out_every - sample0 if within the n_samples)."""
    s = states.copy()
    n_samples = n_steps // out_every + 1 if n_samples is None else n_samples
    samples = np.full((n_samples, *states.shape), np.nan)
    u_samples = np.full((n_samples, *inputs.shape), np.nan)
    for r in range(s.shape[0]):
        for i in range(s.shape[1]):
            trig = np.zeros(4)
            dynamics.paper_trig(s[r, i], trig)
            for st in range(n_steps):
                g = g0 + st
                if g % out_every == 0 and 0 <= g // out_every - sample0 < n_samples:
                    samples[g // out_every - sample0, r, i] = s[r, i]
                    u_samples[g // out_every - sample0, r, i] = inputs[r, i]
                if not dynamics.rk4_step_paper(s[r, i], inputs[r, i], dt, trig):
                    dynamics.paper_trig(s[r, i], trig)
    return s, samples, u_samples


def _fleet(runs, n, seed=7):
    rng = np.random.default_rng(seed)
    s = rng.normal(size=(runs, n, 12)) * np.array([3, 3, 0.5, 0.4, 0.4, 2, 1, 1, 1, 2, 2, 2])
    s[..., 2] = np.abs(s[..., 2]) + 0.02
    u = np.concatenate([rng.uniform(0.5, 2.0, size=(runs, n, 1)), rng.normal(size=(runs, n, 3))], axis=-1)
    return s, u


@pytest.mark.parametrize("n", [1, 3, 4, 9])
@pytest.mark.parametrize("g0, sample0, n_samples", [(0, 0, None), (3, 1, 4)])
def test_paper_rk4_blocks_equal_one_vehicle_at_a_time(n, g0, sample0, n_samples):
    """The lanes' integrator (vector instructions, lanes of LANES vehicles) gives
    rk4_step_paper's numbers vehicle by vehicle, with short blocks, a landing vehicle on the
    ground plane, a fast spin outside the series' range, and the samples where the kernel
    records them (a later first step, a record that starts later and ends sooner)."""
    runs = 2
    s, u = _fleet(runs, n)
    s[0, 0, 2], s[0, 0, 8] = 0.05, -3.0  # falls through the ground plane within the steps
    u[0, 0, 0] = 0.2
    n_steps, dt, out_every = 50, 0.001, 7
    fits = [dynamics.series_fits(dt, float(a), float(b), float(c), float(d))
            for a, b, c, d in zip(s[..., 9].ravel(), s[..., 10].ravel(), u[..., 1].ravel(), u[..., 2].ravel())]
    assert all(fits), "the normal lanes take the vector step"
    if n > 2:
        s[1, 2, 9] = 400.0  # a stage angle beyond the series: that vehicle steps alone
        assert not dynamics.series_fits(dt, float(s[1, 2, 9]), float(s[1, 2, 10]), float(u[1, 2, 1]),
                                        float(u[1, 2, 2]))
    ref, ref_smp, ref_u = _one_at_a_time(s, u, n_steps, dt, out_every, g0, sample0, n_samples)
    got = s.copy()
    smp = np.full_like(ref_smp, np.nan)
    smp_u = np.full_like(ref_u, np.nan)
    dynamics.paper_rk4_blocks(got, u, 0, runs * n, n_steps, dt, g0, out_every, sample0, smp, smp_u)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-13)
    np.testing.assert_allclose(smp, ref_smp, rtol=0, atol=1e-13)  # NaN where neither records
    np.testing.assert_array_equal(smp_u, ref_u)
    assert got[0, 0, 2] == 0.0 and got[0, 0, 8] == 0.0  # it sits on the ground
    # a sub-range leaves the other vehicles alone
    part = s.copy()
    dynamics.paper_rk4_blocks(part, u, 1, runs * n - 1, n_steps, dt, g0, out_every, sample0, smp[:0], smp_u[:0])
    np.testing.assert_array_equal(part[0, 0], s[0, 0])
    np.testing.assert_array_equal(part[-1, -1], s[-1, -1])
    if runs * n > 2:
        np.testing.assert_allclose(part.reshape(-1, 12)[1:-1], ref.reshape(-1, 12)[1:-1], rtol=0, atol=1e-13)


def test_a_vehicles_numbers_do_not_depend_on_the_vehicles_beside_it_in_its_block():
    """A vehicle flown in a block beside one that spins outside the series' range (which
    steps alone) gets bit for bit what it gets in a block of its own: a run's numbers do not
    depend on how the kernel packs vehicles into lanes."""
    s, u = _fleet(1, 4, seed=3)
    s[0, 1, 9] = 400.0
    empty, empty_u = np.zeros((0, 1, 4, 12)), np.zeros((0, 1, 4, 4))
    together = s.copy()
    dynamics.paper_rk4_blocks(together, u, 0, 4, 30, 0.001, 0, 10, 0, empty, empty_u)
    for i in (0, 2, 3):
        alone = s[:, i:i + 1].copy()
        dynamics.paper_rk4_blocks(alone, u[:, i:i + 1], 0, 1, 30, 0.001, 0, 10, 0, empty[:, :, :1],
                                  empty_u[:, :, :1])
        np.testing.assert_array_equal(together[0, i], alone[0, 0])
