"""Topologies, Laplacians, the stability verdict, and formation shapes."""

import math

import numpy as np
import pytest

from flightcore import graphs, shapes
from flightcore.errors import ConfigError, InconsistentFormation, SeparationError, UnstableTopology


@pytest.mark.parametrize("kind", ["chain", "cyclic", "complete", "star"])
@pytest.mark.parametrize("n", [2, 3, 7])
def test_laplacian_rows_sum_to_zero(kind, n):
    g = graphs.make_topology(kind, n)
    for norm in (False, True):
        lap = g.laplacian(1.0, norm)
        np.testing.assert_allclose(lap.sum(axis=1), 0.0, atol=1e-12)
        assert np.all(np.diag(lap) > 0)


def test_definitions_2_and_3():
    chain = graphs.make_topology("chain", 4)
    assert set(chain.edges) == {(0, 1), (1, 0), (1, 2), (2, 1), (2, 3), (3, 2)}
    cyc = graphs.make_topology("cyclic", 3)  # agent i hears agent (i+1) mod n
    assert set(cyc.edges) == {(0, 1), (1, 2), (2, 0)}


def test_csr_matches_dense_weights():
    g = graphs.make_topology("custom", 4, edges=[[1, 2], [2, 3], [3, 4], [4, 1], [1, 3]])
    indptr, idx, w = g.csr(0.5, True)
    dense = np.zeros((4, 4))
    for i in range(4):
        dense[i, idx[indptr[i]:indptr[i + 1]]] = w[indptr[i]:indptr[i + 1]]
    np.testing.assert_allclose(dense, g.weights(0.5, True))
    np.testing.assert_allclose(dense.sum(axis=1), 0.5)


def test_mode_polynomial_routh_bound():
    """s^4+4s^3+6s^2+4s+lambda is Hurwitz for real 0 < lambda < 5 only."""
    for lam in (0.1, 1.0, 4.9):
        assert graphs.mode_polynomial_roots(lam).real.max() < 0
    assert graphs.mode_polynomial_roots(5.0).real.max() == pytest.approx(0.0, abs=1e-7)
    assert graphs.mode_polynomial_roots(5.5).real.max() > 0


@pytest.mark.parametrize("n,expected", [(6, 0.057), (10, 0.225)])
def test_complete_graph_unit_gains_unstable(n, expected):
    """docs/reproduction.md, errata 9: largest real part +0.06 at n = 6 and +0.23 at n = 10."""
    rep = graphs.stability_report(graphs.make_topology("complete", n), 0, 1.0, False, 1.5)
    assert not rep.stable
    assert rep.max_real_part == pytest.approx(expected, abs=0.01)
    with pytest.raises(UnstableTopology, match="unstable"):
        graphs.check_stable(graphs.make_topology("complete", n), 0, 1.0, False, 1.5)
    # forcing is explicit
    assert not graphs.check_stable(graphs.make_topology("complete", n), 0, 1.0, False, 1.5, force=True).stable


def test_complete_graph_normalised_is_stable():
    for n in (6, 10, 30):
        rep = graphs.stability_report(graphs.make_topology("complete", n), 0, 1.0, True, 1.5)
        assert rep.stable, rep.reason
        lam = np.linalg.eigvals(graphs.make_topology("complete", n).laplacian(1.0, True))
        assert np.abs(lam).max() <= 2 + 1e-9


@pytest.mark.parametrize("kind,n,expected", [("cyclic", 3, -0.134), ("cyclic", 10, -0.012), ("cyclic", 20, -0.003)])
def test_long_cycles_settle_slowly(kind, n, expected):
    """docs/reproduction.md, errata 9: slowest real part ~ -0.13 (n=3), -0.012 (n=10), -0.003 (n=20)."""
    rep = graphs.stability_report(graphs.make_topology(kind, n), 0, 1.0, False, 1.5)
    assert rep.stable
    assert rep.max_real_part == pytest.approx(expected, rel=0.1)
    assert rep.settling_time_s == pytest.approx(4 / abs(rep.max_real_part))


def test_unreachable_vehicle_is_reported():
    g = graphs.make_topology("custom", 3, edges=[[2, 1]])  # vehicle 3 hears nobody
    rep = graphs.stability_report(g, 0, 1.0, False, 1.5)
    assert not rep.stable and rep.unreached == (2,)
    assert "vehicles 3 never hear the leader" in rep.reason


def test_bad_topology_inputs():
    with pytest.raises(ConfigError, match="topology.kind='ring'"):
        graphs.make_topology("ring", 3)
    with pytest.raises(ConfigError, match=r"edge \(1, 4\)"):
        graphs.make_topology("custom", 3, edges=[[1, 4]])
    with pytest.raises(ConfigError, match="self-loop"):
        graphs.make_topology("custom", 3, edges=[[2, 2]])


# ------------------------------------------------------------------ shapes

def test_triangle_is_equilateral_with_side_r_sqrt3():
    s = shapes.make_shape("triangle", 3, radius_m=1.0)
    d = [np.hypot(*(s[a, :2] - s[b, :2])) for a, b in ((0, 1), (1, 2), (0, 2))]
    np.testing.assert_allclose(d, math.sqrt(3), atol=1e-12)
    np.testing.assert_allclose(s[:, :2].mean(axis=0), 0, atol=1e-12)


@pytest.mark.parametrize("shape", ["line-x", "line-y", "polygon", "v", "grid"])
@pytest.mark.parametrize("n", [2, 5, 9])
def test_shapes_are_centred_and_separated(shape, n):
    s = shapes.make_shape(shape, n, radius_m=2.0, spacing_m=1.0)
    assert s.shape == (n, 4)
    np.testing.assert_allclose(s[:, :2].mean(axis=0), 0, atol=1e-12)
    shapes.check_separation(s, 0.5)


def test_line_spacing():
    s = shapes.make_shape("line-y", 4, spacing_m=1.5)
    np.testing.assert_allclose(np.diff(s[:, 1]), -1.5)
    np.testing.assert_allclose(s[:, 0], 0)


def test_paper_cyclic_offsets_are_refused_naming_the_cycle():
    with pytest.raises(InconsistentFormation) as exc:
        shapes.pairwise(3, shapes.paper_cyclic_offsets(1.0))
    msg = str(exc.value)
    assert "cycle" in msg and "1 ->" in msg
    assert "residual 1.0000 m" in msg  # the y offsets sum to r = 1 around the cycle


def test_paper_chain_offsets_give_the_isosceles_triangle():
    s = shapes.pairwise(3, shapes.paper_chain_offsets())
    d = sorted(np.hypot(*(s[a, :2] - s[b, :2])) for a, b in ((0, 1), (1, 2), (0, 2)))
    np.testing.assert_allclose(d, [1.0, 1.0, math.sqrt(3)], atol=1e-12)


def test_pairwise_consistent_cycle_accepted():
    offs = [{"i": 1, "j": 2, "dx": 1.0, "dy": 0.0}, {"i": 2, "j": 3, "dx": 0.0, "dy": 1.0},
            {"i": 3, "j": 1, "dx": -1.0, "dy": -1.0}]
    s = shapes.pairwise(3, offs)
    np.testing.assert_allclose(s[0, :2] - s[1, :2], [1, 0], atol=1e-12)


def test_pairwise_errors():
    with pytest.raises(ConfigError, match="unconnected"):
        shapes.pairwise(3, [{"i": 1, "j": 2, "dx": 1, "dy": 0}])
    with pytest.raises(ConfigError, match="unknown key"):
        shapes.pairwise(2, [{"i": 1, "j": 2, "dx": 1, "dz": 0}])


def test_slots_too_close_are_refused():
    with pytest.raises(SeparationError, match="vehicles 1 and 2 are 0.100 m apart"):
        shapes.check_separation(shapes.make_shape("line-x", 3, spacing_m=0.1), 0.3)


def test_custom_slots_and_errors():
    s = shapes.make_shape("custom", 2, slots=[[1, 0], [-1, 0, 0.5]])
    np.testing.assert_allclose(s[:, :3], [[1, 0, 0], [-1, 0, 0.5]])
    with pytest.raises(ConfigError, match="must list 3 positions"):
        shapes.make_shape("custom", 3, slots=[[0, 0]])
    with pytest.raises(ConfigError, match="formation.radius"):
        shapes.make_shape("triangle", 3, radius_m=-1)


@pytest.mark.parametrize("kind", ["chain", "cyclic", "complete", "star"])
@pytest.mark.parametrize("normalise", [False, True])
def test_closed_form_spectra_match_dense(kind, normalise, monkeypatch):
    """The closed forms used above DENSE_LIMIT agree with the dense computation."""
    g = graphs.make_topology(kind, 40)
    dense = graphs.stability_report(g, 0, 0.7, normalise, 1.5)
    monkeypatch.setattr(graphs, "DENSE_LIMIT", 10)
    closed = graphs.stability_report(g, 0, 0.7, normalise, 1.5)
    assert closed.max_real_part == pytest.approx(dense.max_real_part, abs=1e-6)
    assert closed.stable == dense.stable


def test_large_chain_verdict_is_fast_and_slow_to_settle():
    rep = graphs.stability_report(graphs.make_topology("chain", 1000), 0, 1.0, False, 1.5)
    assert rep.settling_time_s > 1e5 and rep.marginal and not rep.stable  # -2.5e-6 1/s
    rep = graphs.stability_report(graphs.make_topology("chain", 10_000), 0, 1.0, False, 1.5)
    assert not rep.stable and "marginally stable" in rep.reason


# The two cases of issue 17: a gain-1.5 graph of 7 at -8.0e-4 1/s was accepted ("-0.000 1/s,
# settling ~5xxx s") while a 10,000-vehicle chain at -2.5e-8 1/s was refused.
N7_SLOW_EDGES = [[1, 2], [2, 3], [3, 4], [4, 5], [5, 6], [6, 7], [7, 1], [3, 2], [2, 1]]


def test_one_marginal_rule_for_every_size():
    """Marginal means a slowest real part within MARGINAL_REAL_PART of zero, whatever the size
    or the way the spectrum is computed; the message names the margin and prints the real
    part with three significant digits."""
    assert graphs.MARGINAL_REAL_PART == 1e-3
    small = graphs.stability_report(graphs.make_topology("custom", 7, edges=N7_SLOW_EDGES), 0, 1.5, False, 1.5)
    assert small.max_real_part == pytest.approx(-7.97e-4, rel=1e-3)
    big = graphs.stability_report(graphs.make_topology("chain", 10_000), 0, 1.0, False, 1.5)  # closed form
    assert big.max_real_part == pytest.approx(-2.47e-8, rel=1e-2)
    for rep in (small, big):
        assert rep.marginal and not rep.stable
        assert "within the margin of 0.001 1/s" in rep.reason
    assert "real part -0.000797 1/s" in small.reason and "~5,018 s" in small.reason
    with pytest.raises(UnstableTopology, match="marginally stable"):
        graphs.check_stable(graphs.make_topology("custom", 7, edges=N7_SLOW_EDGES), 0, 1.5, False, 1.5)
    # just outside the margin on either side: chain of 50 at -9.9e-4 is marginal, 40 at -1.5e-3 is not
    assert graphs.stability_report(graphs.make_topology("chain", 50), 0, 1.0, False, 1.5).marginal
    ok = graphs.stability_report(graphs.make_topology("chain", 40), 0, 1.0, False, 1.5)
    assert ok.stable and not ok.marginal and ok.max_real_part == pytest.approx(-1.545e-3, rel=1e-3)
    # a root on the axis (unit gains, complete graph of 5: lambda = 5) is marginal, not unstable
    k5 = graphs.stability_report(graphs.make_topology("complete", 5), 0, 1.0, False, 1.5)
    assert k5.marginal and not k5.stable and abs(k5.max_real_part) < 1e-12


def test_stable_verdict_says_its_settling_is_a_linear_zone_estimate():
    g = graphs.make_topology("custom", 7, edges=[[1, 2], [2, 3], [3, 4], [3, 7], [4, 5], [5, 6], [6, 7], [7, 1]])
    rep = graphs.stability_report(g, 0, 1.0, False, 1.5)
    assert rep.stable and rep.max_real_part == pytest.approx(-0.0342, abs=5e-5)
    assert rep.settling_time_s == pytest.approx(4 / 0.03425, rel=1e-3)
    assert "stable in the linear zone" in rep.reason and "marginal above -0.001" in rep.reason
    assert "linear-zone settling estimate ~117 s" in rep.reason


def test_leader_scale_generalises_n_for_unbalanced_graphs():
    """u1 = N k sigma(.) assumes a balanced graph. A normalised star gives the leader half the
    left null vector, so with N the CM mode sits near N k / 2 (unstable for N >= 4); the
    generalised factor 1 / pi_leader = 2 puts it back at k."""
    star = graphs.make_topology("star", 40)
    assert graphs.leader_scale(star, 0, 1.0, True) == pytest.approx(2.0)
    assert graphs.leader_scale(star, 0, 1.0, False) == pytest.approx(40.0)  # balanced: the paper's N
    rep = graphs.stability_report(star, 0, 1.0, True, 1.5)
    assert rep.max_real_part == pytest.approx(-1.34e-4, rel=1e-2) and rep.marginal  # decays, inside the margin
    assert graphs.stability_report(graphs.make_topology("star", 20), 0, 1.0, True, 1.5).stable  # -0.0081 1/s
    m = star.laplacian(1.0, True).astype(complex)
    m[0, :] += 1.5  # the paper's N k / N
    assert graphs.mode_max_real_parts(np.linalg.eigvals(m)).max() > 0
    lead_only = graphs.make_topology("custom", 2, edges=[[2, 1]])  # the leader hears nobody
    assert graphs.leader_scale(lead_only, 0) == pytest.approx(1.0)


def test_an_unstable_verdict_names_the_cm_gain_when_it_alone_leaves_the_hurwitz_region():
    g = graphs.make_topology("cyclic", 3)
    rep = graphs.stability_report(g, 0, 1.0, False, cm_gain_k=500.0)
    assert not rep.stable
    assert "law.cm_gain_k=500 is unstable" in rep.reason and rep.reason.endswith(
        "use a lower law.cm_gain_k (with 1.5 it is stable)")
    rep = graphs.stability_report(g, 0, 2.0, False, cm_gain_k=500.0)  # gain 2 is unstable with any k: the graph's
    assert not rep.stable and "cm_gain_k" not in rep.reason
    assert rep.reason.endswith("use normalised consensus gains or a lower consensus_gain")


def test_a_graph_too_large_to_check_is_refused_unless_forced_and_then_flown_unchecked():
    g = graphs.make_topology("star", 4 * graphs.DENSE_LIMIT + 1)
    with pytest.raises(UnstableTopology, match="too large to check .*set topology.force = true"):
        graphs.check_stable(g, 0, 1.0, True, 1.5)
    rep = graphs.check_stable(g, 0, 1.0, True, 1.5, force=True)
    assert not rep.stable and rep.reason.endswith("flown unchecked (topology.force = true)")
