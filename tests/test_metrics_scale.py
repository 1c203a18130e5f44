"""Metrics that scale: the pair sets, the k-d tree and the closed forms against brute force,
and no N x N temporaries for large fleets."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from flightcore import graphs, metrics, scenario, shapes
from flightcore.errors import ConfigError, SeparationError
from sim_bridge import runmetrics


def brute_distance_error(pos, slots, pairs=None):
    """The pre-scaling definition: every pair of the N x N matrices (or the given pairs)."""
    n = pos.shape[-2]
    i, j = np.triu_indices(n, 1) if pairs is None else (pairs.i, pairs.j)
    err = metrics.pairwise_distances(pos)[..., i, j] - metrics.pairwise_distances(slots)[i, j]
    return np.abs(err).max(axis=-1)


def brute_min_separation(p):
    d = metrics.pairwise_distances(p)
    d[np.arange(len(p)), np.arange(len(p))] = np.inf
    k = int(np.argmin(d))
    return d.flat[k], k // len(p), k % len(p)


@pytest.mark.parametrize("n", [2, 3, 7, 40])
def test_all_pairs_below_the_threshold_are_exactly_the_old_numbers(n):
    rng = np.random.default_rng(n)
    slots = rng.normal(size=(n, 2)) * 3
    pos = slots + rng.normal(size=(5, n, 2)) * 0.2 + 10.0
    pairs = metrics.metric_pairs(slots)
    assert pairs.method == "all" and len(pairs) == n * (n - 1) // 2
    np.testing.assert_array_equal(metrics.distance_error(pos, slots), brute_distance_error(pos, slots))
    np.testing.assert_array_equal(metrics.distance_error(pos, slots, pairs), brute_distance_error(pos, slots))


def test_edges_plus_knn_pair_set_holds_every_edge_and_each_slots_k_nearest():
    n, k = 60, 5
    slots = shapes.make_shape("grid", n, spacing_m=2.0)[:, :2]
    g = graphs.make_topology("cyclic", n)
    pairs = metrics.metric_pairs(slots, edges=np.array(g.edges), k=k, threshold_n=10)
    assert pairs.method == "edges+knn" and pairs.describe() == {
        "pairs": "edges+knn", "k": k, "threshold_n": 10, "n_pairs": len(pairs)}
    have = set(zip(pairs.i.tolist(), pairs.j.tolist()))
    assert all(a < b for a, b in have) and len(have) == len(pairs)
    for a, b in g.edges:
        assert (min(a, b), max(a, b)) in have
    d = metrics.pairwise_distances(slots)
    np.fill_diagonal(d, np.inf)
    for a in range(n):
        kth = np.sort(d[a])[k - 1]  # every slot nearer than the k-th nearest must be paired
        for b in np.nonzero(d[a] < kth - 1e-9)[0]:
            assert (min(a, b), max(a, b)) in have
    assert len(pairs) < n * (n - 1) // 2 / 3


def test_edges_plus_knn_distance_error_is_the_max_over_its_pairs_and_bounded_by_all_pairs():
    rng = np.random.default_rng(1)
    n = 120
    slots = shapes.make_shape("grid", n, spacing_m=2.0)[:, :2]
    pairs = metrics.metric_pairs(slots, k=8, threshold_n=50)
    pos = slots + rng.normal(size=(4, n, 2)) * 0.1
    got = metrics.distance_error(pos, slots, pairs)
    np.testing.assert_allclose(got, brute_distance_error(pos, slots, pairs), rtol=0, atol=1e-12)
    assert np.all(got <= brute_distance_error(pos, slots) + 1e-12)


def test_one_displaced_vehicle_is_measured_the_same_by_both_pair_sets():
    n = 100
    slots = shapes.make_shape("grid", n, spacing_m=2.0)[:, :2]
    pos = slots + np.array([5.0, -3.0])  # translated: no shape error
    pos[37, 0] += 0.05  # along a grid axis: a neighbour sees the whole displacement
    pairs = metrics.metric_pairs(slots, k=8, threshold_n=10)
    exact = float(brute_distance_error(pos, slots))
    assert exact == pytest.approx(0.05, abs=1e-9)
    assert float(metrics.distance_error(pos, slots, pairs)) == pytest.approx(exact, abs=1e-12)


@pytest.mark.parametrize("n", [3, 30, 300])
def test_coordination_closed_form_equals_the_pairwise_rms(n):
    rng = np.random.default_rng(n)
    slots = rng.normal(size=(n, 2)) * 2
    pos = slots + rng.normal(size=(3, n, 2)) * 0.3 + 50.0
    pairwise = metrics.coordination_error(pos, slots, threshold_n=10_000)
    closed = metrics.coordination_error(pos, slots, threshold_n=1)
    np.testing.assert_allclose(closed, pairwise, rtol=1e-10, atol=0)


@pytest.mark.parametrize("n", [2, 5, 50, 400, 2000])
def test_min_separation_from_the_kd_tree_equals_brute_force(n):
    rng = np.random.default_rng(n)
    p = rng.uniform(-20, 20, size=(3, n, 3))
    p[1, n - 1] = p[1, 0] + [1e-3, 0, 0]  # one near collision
    d_tree, i_tree, j_tree = metrics.min_separation(p, threshold_n=1)
    d_all, i_all, j_all = metrics.min_separation(p, threshold_n=10_000)
    for s in range(3):
        ref, a, b = brute_min_separation(p[s])
        assert d_tree[s] == pytest.approx(ref, rel=1e-12)
        assert d_all[s] == pytest.approx(ref, rel=1e-12)
        assert i_tree[s] < j_tree[s] and i_all[s] < j_all[s]
        assert np.linalg.norm(p[s, i_tree[s]] - p[s, j_tree[s]]) == pytest.approx(ref, rel=1e-12)
    assert d_tree[1] == pytest.approx(1e-3, rel=1e-9) and (i_tree[1], j_tree[1]) == (0, n - 1)


def test_min_separation_skips_non_finite_vehicles_and_needs_two():
    p = np.array([[[0, 0, 0], [np.nan, 0, 0], [3, 4, 0]]], dtype=float)
    for thr in (1, 100):
        d, i, j = metrics.min_separation(p, threshold_n=thr)
        assert d[0] == pytest.approx(5.0) and (i[0], j[0]) == (0, 2)
    d, i, j = metrics.min_separation(np.zeros((2, 1, 3)))
    assert np.all(np.isinf(d)) and np.all(i == -1)


def test_tilt_is_the_angle_from_vertical():
    r = np.array([0.0, 0.3, 0.0, 0.2, 1e-9])
    p = np.array([0.0, 0.0, -0.4, 0.1, 0.0])
    body_z = np.stack([np.cos(r) * np.sin(p), -np.sin(r), np.cos(r) * np.cos(p)], axis=-1)
    want = np.arccos(np.clip(body_z[:, 2], -1, 1))
    np.testing.assert_allclose(metrics.tilt(r, p)[:4], want[:4], rtol=1e-12, atol=1e-15)
    assert metrics.tilt(r, p)[4] == pytest.approx(1e-9, rel=1e-9)  # acos would give 0


def test_settling_time():
    t = np.arange(11.0)
    err = np.array([1, 1, 0.01, 1, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01, 0.01])
    assert metrics.settling_time(t, err, 0.05) == 4.0
    assert metrics.settling_time(t, err, 0.05, t_from=5.0) == 5.0
    assert np.isnan(metrics.settling_time(t, np.append(err[:-1], np.nan), 0.05))


def test_mode_real_parts_closed_form_equals_polynomial_roots():
    rng = np.random.default_rng(3)
    lam = np.concatenate([rng.normal(size=300) * 3 + 1j * rng.normal(size=300) * 3,
                          rng.uniform(0, 6, 100), [0.0, 1e-9, 5.0, 2 + 2j]])
    lam = lam[np.abs(lam - 1) > 1e-2]  # a 4-fold root at lambda = 1 is ill-conditioned for np.roots
    ref = np.array([np.roots([1, 4, 6, 4, x]).real.max() for x in lam])
    np.testing.assert_allclose(graphs.mode_max_real_parts(lam), ref, rtol=0, atol=1e-9)
    assert graphs.mode_max_real_parts([1e-9])[0] == pytest.approx(-2.5e-10, rel=1e-6)
    assert graphs.mode_max_real_parts([1.0])[0] == pytest.approx(-1.0, abs=1e-15)


@pytest.mark.parametrize("edges,needle", [
    (((0, 1), (1, 3), (2, 2)), r"edge \(2, 4\) names a vehicle outside 1..3"),
    (((0, 1), (2, 2), (1, 3)), r"edge \(3, 3\) is a self-loop"),
    (((0, 1), (1, 0), (0, 1), (2, 2)), r"edge \(1, 2\) is listed twice"),
])
def test_graph_reports_the_first_bad_edge(edges, needle):
    with pytest.raises(ConfigError, match=needle):
        graphs.Graph(3, edges)


def test_reachability_on_a_large_graph():
    g = graphs.Graph(5000, tuple((i + 1, i) for i in range(4998)))  # 5000th vehicle hears nobody
    assert g.unreached_from(0) == [4999]
    assert graphs.make_topology("chain", 5000).unreached_from(17) == []


def test_separation_check_on_a_large_fleet_names_the_closest_pair():
    slots = shapes.make_shape("grid", 2500, spacing_m=1.0)
    shapes.check_separation(slots, 0.99)
    slots = slots.copy()
    slots[1234, :2] = slots[77, :2] + [0.1, 0.0]
    with pytest.raises(SeparationError, match="vehicles 78 and 1235 are 0.100 m apart"):
        shapes.check_separation(slots, 0.3)


def test_no_n_by_n_temporaries_at_20000_vehicles():
    """Every summary metric on 20,000 vehicles stays within tens of MB (an N x N float64
    array alone would be 3.2 GB)."""
    n = 20_000
    m = scenario.load("paper-cyclic", [f"vehicles.count={n}", "formation.shape=grid", "formation.spacing=2",
                                       "topology.kind=chain", "topology.force=true"]).resolve()
    rng = np.random.default_rng(0)
    s = 3
    states = np.zeros((s, n, 12))
    states[..., 0:2] = m.slots[:, :2] + rng.normal(size=(s, n, 2)) * 0.05
    states[..., 2] = 1.0
    states[..., 3:5] = rng.normal(size=(s, n, 2)) * 0.05
    inputs = rng.normal(size=(s, n, 4))
    t = np.arange(s) * 1.0
    tracemalloc.start()
    try:
        ev = runmetrics.evaluate(m, t, states, inputs)
        metrics.coordination_error(states[..., 0:2], m.slots[:, :2])
        metrics.distance_error(states[..., 0:2], m.slots[:, :2])
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 80e6, f"peak {peak / 1e6:.0f} MB"
    assert ev["method"]["pairs"] == "edges+knn" and ev["method"]["k"] == metrics.KNN_K
    assert 0 < ev["scalars"]["distance_error_end"] < 0.5
    assert ev["scalars"]["min_separation_m"] > 1.0


@pytest.mark.parametrize("case", ["coherent", "random-walk", "collision", "duplicate", "nan"])
def test_closest_approach_over_samples_equals_brute_force(case):
    rng = np.random.default_rng(hash(case) % 2**32)
    n, s = 300, 40
    base = np.zeros((n, 3))
    base[:, :2] = shapes.make_shape("grid", n, spacing_m=2.0)[:, :2]
    steps = rng.normal(size=(s, n, 3)) * (0.01 if case == "coherent" else 0.08)
    steps[..., 2] *= 0.1
    p = base + np.cumsum(steps, axis=0) + np.linspace(0, 30, s)[:, None, None]  # the fleet flies along
    if case == "collision":
        p[25:, 17] = p[25:, 18] + [0.02, 0.0, 0.0]
        p[5, 200] = 50.0  # one outlier jumps far
    if case == "duplicate":
        p[10:, 5] = p[10:, 6]
    if case == "nan":
        p[12:, 40] = np.nan
    want = [brute_min_separation(np.where(np.isfinite(q).all(axis=1)[:, None], q, 1e9)) for q in p]
    k = int(np.argmin([w[0] for w in want]))
    d, sample, i, j = metrics.closest_approach(p, threshold_n=1)
    assert d == pytest.approx(want[k][0], rel=1e-12, abs=1e-15)
    assert np.linalg.norm(p[sample, i] - p[sample, j]) == pytest.approx(d, rel=1e-12, abs=1e-15)
    assert i < j
    assert metrics.closest_approach(p)[0] == pytest.approx(d, rel=1e-12, abs=1e-15)  # all-pairs path


def _spread_sets():
    rng = np.random.default_rng(11)
    grid = shapes.make_shape("grid", 900, spacing_m=2.0)[:, :2]
    jitter = grid + rng.normal(scale=0.3, size=grid.shape)
    flying = np.column_stack([jitter, 1.0 + rng.normal(scale=0.2, size=len(jitter))])  # 3-D
    line = np.column_stack([np.arange(500.0) * 1.5, np.zeros(500)])
    dup = np.vstack([grid[:400], grid[:5]])  # coincident vehicles
    uniform = rng.uniform(-50, 50, size=(2000, 2))
    return {"grid": grid, "jittered": jitter, "flying 3-D": flying, "line": line, "duplicates": dup,
            "uniform": uniform}


@pytest.mark.parametrize("name", list(_spread_sets()))
@pytest.mark.parametrize("k", [1, 2, 9])
def test_cell_list_finds_what_the_k_d_tree_finds(name, k):
    """The cell list's k nearest (the point itself included) are the k-d tree's: the same
    distances to 1e-12 for every query, on grids, jittered and 3-D fleets, a line, coincident
    vehicles and uniform points; each index it names is at the distance it says."""
    from scipy.spatial import cKDTree

    from flightcore import cells

    p = _spread_sets()[name]
    own = np.arange(0, len(p), 3)
    res = cells.knn(p, own, k)
    assert res is not None, "these fleets spread over their box"
    dist, idx = res
    ref, _ = cKDTree(p).query(p[own], k=k)
    np.testing.assert_allclose(dist, np.asarray(ref).reshape(len(own), k), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.sqrt(((p[idx] - p[own][:, None, :]) ** 2).sum(-1)), dist, rtol=0, atol=1e-12)


def test_cell_list_declines_a_bunched_fleet_and_the_metrics_still_use_the_tree():
    """A far outlier stretches the box until the fleet shares a few cells: the cell list
    declines (None) and the metrics fall back to the k-d tree with the same answer; it
    declines points that are not finite too."""
    from flightcore import cells

    p = shapes.make_shape("grid", 400, spacing_m=1.0)[:, :2].copy()
    p[17] = (1e6, 1e6)
    assert cells.knn(p, np.arange(len(p)), 2) is None
    for bad in (np.nan, np.inf):  # not finite: left to the tree (which refuses it by name)
        q = shapes.make_shape("grid", 400, spacing_m=1.0)[:, :2].copy()
        q[5, 1] = bad
        assert cells.knn(q, np.arange(len(q)), 2) is None
    d, i, j = metrics.min_separation(p[None], threshold_n=10)
    bd, _, _ = brute_min_separation(p)
    assert d[0] == pytest.approx(bd, abs=1e-12)
    assert np.hypot(*(p[int(i[0])] - p[int(j[0])])) == pytest.approx(bd, abs=1e-12)  # a pair at that distance


def test_a_batch_run_of_a_large_spread_fleet_does_not_import_scipy_spatial(tmp_path):
    """resolve, the run and its metrics at 1,000 vehicles on a grid need no k-d tree (the
    import is 0.3-0.45 s of a process's start-up): checked in a fresh process."""
    import subprocess
    import sys

    code = ("import sys; from pathlib import Path; from flightcore import scenario; "
            "from sim_bridge import batch, output; "
            "m = scenario.load('paper-cyclic', ['vehicles.count=1000', \"formation.shape='grid'\", "
            "'formation.spacing=2.0', \"topology.kind='chain'\", 'topology.force=true', 'duration=0.05']).resolve(); "
            f"output.write_run(Path({str(tmp_path)!r}), batch.simulate(m), {{}}); "
            "print('scipy.spatial' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "False"
    assert (tmp_path / "summary.json").is_file()
