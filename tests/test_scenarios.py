"""Scenarios: schema, overrides, and convergence of every built-in (the paper's checkpoints)."""

import math

import numpy as np
import pytest

from flightcore import metrics, scenario
from flightcore.errors import ConfigError, InconsistentFormation, UnstableTopology
from sim_bridge import batch

SQRT3 = math.sqrt(3.0)


def _sample(result, t):
    i = int(np.argmin(np.abs(result.t - t)))
    return result.states[i, 0]


@pytest.fixture(scope="module")
def paper_runs():
    return {name: batch.simulate(scenario.load(name).resolve()) for name in ("paper-cyclic", "paper-chain")}


@pytest.mark.parametrize("name", ["paper-cyclic", "paper-chain"])
@pytest.mark.parametrize("t_check,cm_ref", [(60.0, (3.0, 0.0)), (120.0, (10.0, 0.0))])
def test_paper_checkpoints(paper_runs, name, t_check, cm_ref):
    """By t = 60 s the CM is within 0.05 m of (3, 0) and every pairwise distance within 0.05 m
    of r sqrt(3); by t = 120 s the same around (10, 0)."""
    r = paper_runs[name]
    # the last sample before the reference change at 60 s, and the final sample
    s = _sample(r, t_check - 0.05) if t_check == 60.0 else r.states[-1, 0]
    cm = s[:, 0:2].mean(axis=0)
    assert np.hypot(*(cm - cm_ref)) < 0.05
    d = metrics.pairwise_distances(s[:, 0:2])[np.triu_indices(3, 1)]
    np.testing.assert_allclose(d, SQRT3, atol=0.05)


@pytest.mark.parametrize("name", ["paper-cyclic", "paper-chain"])
def test_paper_attitude_and_torque_bounds_every_sample(paper_runs, name):
    r = paper_runs[name]
    law = r.mission.law
    assert np.abs(r.states[..., 3:5]).max() < math.pi / 10
    assert np.abs(r.inputs[..., 2]).max() <= law.longitudinal.torque_bound + 1e-12
    assert np.abs(r.inputs[..., 1]).max() <= law.lateral.torque_bound + 1e-12
    assert np.all(np.isfinite(r.states))


def test_paper_takes_off_from_rest_at_ground():
    m = scenario.load("paper-cyclic").resolve()
    np.testing.assert_allclose(m.initial_states[:, 0:3], [[3, 2, 0], [1, 0.5, 0], [-1, -2, 0]])
    assert np.all(m.initial_states[:, 3:] == 0)


@pytest.mark.parametrize("name", ["line-x", "line-y"])
def test_line_scenarios_converge(name):
    m = scenario.load(name).resolve()
    r = batch.simulate(m)
    s = r.states[-1, 0]
    assert np.hypot(*(s[:, 0:2].mean(axis=0) - [3.0, 0.0])) < 0.05
    assert metrics.slot_error(s[:, 0:2], m.slots[:, 0:2]) < 0.05
    assert np.abs(s[:, 2] - 1.0).max() < 0.05


def test_yaw_experiment_scenario_tracks_the_steps():
    m = scenario.load("yaw-experiment").resolve()
    r = batch.simulate(m)
    for t_end, ref in zip([20, 40, 60, 80, 100], [0.5, -0.5, 0.5, -0.5, 0.5]):
        s = _sample(r, t_end - 0.05)
        assert abs(s[0, 5] - ref) < 0.02  # leader vs its reference
        assert abs(s[1, 5] - s[0, 5]) < 0.02  # follower vs leader, law (39)


def test_every_builtin_resolves_and_is_stable():
    names = scenario.builtin_names()
    assert {"paper-cyclic", "paper-chain", "line-x", "line-y", "yaw-experiment"} <= set(names)
    for n in names:
        m = scenario.load(n).resolve()
        assert m.stability.stable, (n, m.stability.reason)


def test_complete_six_unit_gains_refused_normalised_flies():
    ov = ["vehicles.count=6", "topology.kind='complete'", "formation.shape='polygon'"]
    with pytest.raises(UnstableTopology, match="unstable"):
        scenario.load("paper-cyclic", ov).resolve()
    m = scenario.load("paper-cyclic", ov + ["law.normalise_consensus=true"]).resolve()
    r = batch.simulate(m)
    s = r.states[-1, 0]
    assert np.hypot(*(s[:, 0:2].mean(axis=0) - [10.0, 0.0])) < 0.05
    assert metrics.distance_error(s[:, 0:2], m.slots[:, 0:2]) < 0.05


def test_forced_unstable_complete_graph_diverges():
    ov = ["vehicles.count=6", "topology.kind='complete'", "formation.shape='polygon'", "topology.force=true",
          "duration=120"]
    m = scenario.load("paper-cyclic", ov).resolve()
    assert not m.stability.stable
    r = batch.simulate(m)
    err = metrics.slot_error(r.states[:, 0, :, 0:2], m.slots[:, 0:2])
    # the saturations keep it bounded, but it never settles
    assert err[-200:].min() > 0.05


def test_literal_cyclic_offsets_file_refused(tmp_path):
    f = tmp_path / "lit.toml"
    f.write_text('base = "paper-cyclic"\n[formation]\nshape = "pairwise"\n'
                 '[[formation.offsets]]\ni = 1\nj = 2\ndx = 0.8660254\ndy = 0.5\n'
                 '[[formation.offsets]]\ni = 3\nj = 1\ndx = -0.8660254\ndy = -0.5\n'
                 '[[formation.offsets]]\ni = 2\nj = 3\ndx = 0.0\ndy = 1.0\n')
    with pytest.raises(InconsistentFormation, match="cycle"):
        scenario.load(str(f)).resolve()


def test_pairwise_chain_offsets_file_flies(tmp_path):
    f = tmp_path / "chain.toml"
    f.write_text('base = "paper-chain"\n[formation]\nshape = "pairwise"\n'
                 '[[formation.offsets]]\ni = 1\nj = 2\ndx = 0.8660254\ndy = 0.5\n'
                 '[[formation.offsets]]\ni = 2\nj = 3\ndx = 0.0\ndy = 1.0\n')
    m = scenario.load(str(f)).resolve()
    r = batch.simulate(m, duration=60.0)
    s = r.states[-1, 0]
    d = sorted(metrics.pairwise_distances(s[:, 0:2])[np.triu_indices(3, 1)])
    np.testing.assert_allclose(d, [1.0, 1.0, SQRT3], atol=0.05)


def test_unknown_keys_are_refused_by_name(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text('base = "paper-cyclic"\n[formation]\nradiuss = 2.0\n')
    with pytest.raises(ConfigError, match=r"formation\.radiuss"):
        scenario.load(str(f))
    with pytest.raises(ConfigError, match=r"law\.gain"):
        scenario.load("paper-cyclic", ["law.gain=2"])
    with pytest.raises(ConfigError, match="not valid TOML"):
        (tmp_path / "broken.toml").write_text("[formation\n")
        scenario.load(str(tmp_path / "broken.toml"))
    with pytest.raises(ConfigError, match="neither a file nor a built-in"):
        scenario.load("no-such-scenario")
    with pytest.raises(ConfigError, match=r"vehicles\.count=0"):
        scenario.load("paper-cyclic", ["vehicles.count=0"])
    with pytest.raises(ConfigError, match="formation.radius"):
        scenario.load("paper-cyclic", ["formation.radius='big'"])


def test_base_and_set_overrides():
    sc = scenario.load("paper-cyclic", ["duration=30", "formation.radius=2.5", "sim.dt=0.002",
                                        "output.rate_hz=50", "topology.kind=chain"])
    assert sc.duration == 30 and sc.formation.radius == 2.5 and sc.sim.dt == 0.002
    assert sc.output.rate_hz == 50 and sc.topology.kind == "chain"
    assert sc.vehicles.initial_positions[0] == (3.0, 2.0, 0.0)  # inherited
    line = scenario.load("line-x")
    assert line.formation.shape == "line-x" and line.topology.kind == "chain"


def test_extra_vehicles_are_placed_on_a_grid():
    m = scenario.load("paper-cyclic", ["vehicles.count=7", "formation.shape='polygon'",
                                       "topology.kind='chain'"]).resolve()
    pos = m.initial_states[:, 0:2]
    np.testing.assert_allclose(pos[:3], [[3, 2], [1, 0.5], [-1, -2]])
    d = metrics.pairwise_distances(pos)[np.triu_indices(7, 1)]
    assert d.min() >= 1.5 - 1e-9  # grid spacing keeps every start apart
    assert len({tuple(p) for p in pos.round(6)}) == 7


def test_single_vehicle_converges_from_random_initial_states():
    """Independent runs of one vehicle from random states inside the bounds all settle."""
    m = scenario.load("paper-cyclic", ["vehicles.count=1", "formation.shape='custom'",
                                       "formation.slots=[[0.0, 0.0]]", "topology.kind='complete'",
                                       "duration=60"]).resolve()
    rng = np.random.default_rng(7)
    runs = 64
    s0 = np.zeros((runs, 1, 12))
    s0[:, 0, 0:2] = rng.uniform(-5, 5, size=(runs, 2))
    s0[:, 0, 2] = rng.uniform(0.5, 3.0, size=runs)
    s0[:, 0, 3:5] = rng.uniform(-0.25, 0.25, size=(runs, 2))  # inside |phi| < pi/10
    s0[:, 0, 5] = rng.uniform(-1, 1, size=runs)
    s0[:, 0, 6:9] = rng.uniform(-0.5, 0.5, size=(runs, 3))
    s0[:, 0, 9:12] = rng.uniform(-0.3, 0.3, size=(runs, 3))
    r = batch.simulate(m, initial_states=s0, record=False)
    final = r.states[-1, :, 0]
    np.testing.assert_allclose(final[:, 0:3], np.tile([3.0, 0.0, 1.0], (runs, 1)), atol=0.05)
    np.testing.assert_allclose(final[:, 5], 0.0, atol=0.02)
    np.testing.assert_allclose(final[:, 6:12], 0.0, atol=0.02)


def test_seeded_noise_is_reproducible_and_still_converges():
    ov = ["noise.position_m=0.01", "noise.attitude_rad=0.002", "duration=60"]
    m = scenario.load("paper-cyclic", ov).resolve()
    a = batch.simulate(m, seed=3)
    b = batch.simulate(m, seed=3)
    c = batch.simulate(m, seed=4)
    np.testing.assert_array_equal(a.states, b.states)
    assert np.abs(a.states - c.states).max() > 0
    s = a.states[-1, 0]
    assert metrics.distance_error(s[:, 0:2], m.slots[:, 0:2]) < 0.05
