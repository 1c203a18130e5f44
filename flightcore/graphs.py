"""Information graphs: topologies, weighted Laplacians and the linear-zone stability verdict.

Convention: ``edges`` are directed pairs ``(i, j)`` meaning *vehicle i hears vehicle j*
(j's state enters i's consensus sum, the paper's j in N_i). Vehicles are 0-based here;
user-facing text and scenario files are 1-based (vehicle 1 is the leader by default).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import ConfigError, UnstableTopology

TOPOLOGY_KINDS = ("chain", "cyclic", "complete", "star", "custom")


@dataclass(frozen=True)
class Graph:
    """A directed information graph over ``n`` vehicles (0-based)."""

    n: int
    edges: tuple[tuple[int, int], ...]
    kind: str = "custom"

    def __post_init__(self):
        if self.n < 1:
            raise ConfigError(f"vehicles.count={self.n} must be at least 1")
        if not self.edges:
            return
        # vectorised (10^5 edges in milliseconds); reports the first bad edge in list order
        e = np.asarray(self.edges, dtype=np.int64).reshape(-1, 2)
        i, j = e[:, 0], e[:, 1]
        outside = (i < 0) | (i >= self.n) | (j < 0) | (j >= self.n)
        loop = i == j
        code = i * self.n + j
        order = np.argsort(code, kind="stable")
        repeat = np.zeros(len(e), dtype=bool)
        repeat[order[1:][code[order][1:] == code[order][:-1]]] = True
        bad = outside | loop | repeat
        if not bad.any():
            return
        k = int(np.argmax(bad))
        a, b = int(i[k]) + 1, int(j[k]) + 1
        if outside[k]:
            raise ConfigError(f"topology edge ({a}, {b}) names a vehicle outside 1..{self.n}")
        if loop[k]:
            raise ConfigError(f"topology edge ({a}, {b}) is a self-loop")
        raise ConfigError(f"topology edge ({a}, {b}) is listed twice")

    def adjacency(self) -> np.ndarray:
        """(n, n) 0/1 matrix, A[i, j] = 1 when i hears j."""
        a = np.zeros((self.n, self.n))
        for i, j in self.edges:
            a[i, j] = 1.0
        return a

    def neighbours(self, i: int) -> list[int]:
        return sorted(j for (a, j) in self.edges if a == i)

    def weights(self, gain: float = 1.0, normalise: bool = False) -> np.ndarray:
        """(n, n) consensus weights w_ij: ``gain`` per edge, divided by in-degree if normalised."""
        a = self.adjacency() * gain
        if normalise:
            deg = self.adjacency().sum(axis=1)
            a = a / np.where(deg > 0, deg, 1.0)[:, None]
        return a

    def laplacian(self, gain: float = 1.0, normalise: bool = False) -> np.ndarray:
        """Weighted Laplacian L = D - W of the consensus term (row sums zero)."""
        w = self.weights(gain, normalise)
        return np.diag(w.sum(axis=1)) - w

    def csr(self, gain: float = 1.0, normalise: bool = False):
        """(indptr, indices, weights) arrays of the weighted graph, row i = who i hears.

        Built from the edge list (no dense matrix), so it scales to 10^5 vehicles."""
        e = np.asarray(self.edges, dtype=np.int64).reshape(-1, 2)
        order = np.lexsort((e[:, 1], e[:, 0]))
        e = e[order]
        deg = np.bincount(e[:, 0], minlength=self.n).astype(np.int64)
        indptr = np.zeros(self.n + 1, dtype=np.int64)
        np.cumsum(deg, out=indptr[1:])
        w = np.full(e.shape[0], float(gain))
        if normalise:
            w = w / deg[e[:, 0]]
        return indptr, e[:, 1].copy(), w

    def unreached_from(self, root: int) -> list[int]:
        """Vehicles that information from ``root`` never reaches (empty when all are reached)."""
        e = np.asarray(self.edges, dtype=np.int64).reshape(-1, 2)
        order = np.argsort(e[:, 1], kind="stable")  # group listeners i by the vehicle j they hear
        listeners = e[order, 0].tolist()
        start = np.searchsorted(e[order, 1], np.arange(self.n + 1)).tolist()
        seen = bytearray(self.n)
        seen[root] = 1
        stack = [root]
        while stack:
            v = stack.pop()
            for w in listeners[start[v]:start[v + 1]]:
                if not seen[w]:
                    seen[w] = 1
                    stack.append(w)
        return [k for k in range(self.n) if not seen[k]] if seen.count(0) else []


def make_topology(kind: str, n: int, edges=None, undirected: bool = False, leader: int = 0) -> Graph:
    """Build a named topology over ``n`` vehicles.

    chain (Definition 2): i and i+1 hear each other. cyclic (Definition 3): i hears
    (i+1) mod n. complete: everyone hears everyone. star: the leader and each follower
    hear each other. custom: ``edges`` as 1-based (i, j) pairs "i hears j"; with
    ``undirected`` each pair is added both ways.
    """
    if kind == "chain":
        e = [(i, i + 1) for i in range(n - 1)] + [(i + 1, i) for i in range(n - 1)]
    elif kind == "cyclic":
        e = [(i, (i + 1) % n) for i in range(n)] if n > 1 else []
    elif kind == "complete":
        e = [(i, j) for i in range(n) for j in range(n) if i != j]
    elif kind == "star":
        e = [(i, leader) for i in range(n) if i != leader] + [(leader, i) for i in range(n) if i != leader]
    elif kind == "custom":
        if edges is None:
            raise ConfigError("topology.kind='custom' needs topology.edges = [[i, j], ...] (1-based, i hears j)")
        e = []
        for pair in edges:
            if not (isinstance(pair, (list, tuple)) and len(pair) == 2 and all(isinstance(v, int) for v in pair)):
                raise ConfigError(f"topology.edges entry {pair!r} must be a pair of vehicle numbers [i, j]")
            i, j = pair[0] - 1, pair[1] - 1
            e.append((i, j))
            if undirected and (j, i) not in e:
                e.append((j, i))
    else:
        raise ConfigError(f"topology.kind={kind!r} is not one of {', '.join(TOPOLOGY_KINDS)}")
    # keep order stable but drop duplicates from undirected expansion
    uniq = list(dict.fromkeys(e))
    return Graph(n=n, edges=tuple(uniq), kind=kind)


# ---------------------------------------------------------------- stability verdict

#: The one marginal rule (docs/reproduction.md, "The stability verdict"): a formation whose
#: slowest closed-loop root has a real part within ``MARGINAL_REAL_PART`` 1/s of zero
#: (either side) is called marginal and refused like an unstable one. At the margin the
#: linear-zone envelope e^(Re t) needs 4 / 1e-3 = 4,000 s (over an hour; a mini
#: rotorcraft's battery lasts 10-20 min) to fall to e^-4 (2 %), so no flight can tell such
#: a mode from an undamped one. The same number for every fleet size and for both ways of
#: computing the spectrum (dense eigenvalues, closed forms above DENSE_LIMIT).
MARGINAL_REAL_PART = 1e-3  # 1/s
SETTLING_ENVELOPE = 4.0  # the linear-zone settling estimate is SETTLING_ENVELOPE / |Re| (e^-4, 2 %)


@dataclass(frozen=True)
class StabilityReport:
    """Linear-zone verdict for a topology with its gains.

    ``max_real_part`` is the largest real part over every closed-loop root (1/s); the
    formation is stable when it is below ``-margin`` (:data:`MARGINAL_REAL_PART`).
    ``settling_time_s`` = 4 / |max_real_part| is a **linear-zone estimate**: the time the
    slowest mode's envelope takes to fall to 2 % while no saturation is active. It says
    nothing about how long the saturated transient before it lasts (the simulated check,
    :mod:`sim_bridge.verdict`, measures that). ``eigenvalues`` holds (at most the first
    64) eigenvalues of L_w + k b 1^T.
    """

    stable: bool
    max_real_part: float
    eigenvalues: tuple[complex, ...]
    worst_eigenvalue: complex
    settling_time_s: float
    unreached: tuple[int, ...]
    reason: str
    margin: float = MARGINAL_REAL_PART

    @property
    def marginal(self) -> bool:
        """The slowest root is within the margin of the imaginary axis (either side of it)."""
        return not self.unreached and abs(self.max_real_part) <= self.margin


def mode_polynomial_roots(lam: complex) -> np.ndarray:
    """Roots of s^4 + 4 s^3 + 6 s^2 + 4 s + lambda: one Laplacian mode of laws (41)/(42)."""
    return np.roots([1.0, 4.0, 6.0, 4.0, lam])


def mode_max_real_parts(lams) -> np.ndarray:
    """Largest root real part of s^4+4s^3+6s^2+4s+lambda for each lambda (vectorised).

    The polynomial is (s + 1)^4 - (1 - lambda), so its roots are -1 + (1 - lambda)^(1/4)
    i^k and the largest real part is -1 + |1 - lambda|^(1/4) cos(arg(1 - lambda) / 4),
    evaluated as expm1(x) cos y - 2 sin^2(y / 2) to keep small lambdas precise: O(N)."""
    lams = np.asarray(lams, dtype=complex).ravel()
    with np.errstate(divide="ignore"):
        x = 0.125 * np.log1p(np.abs(lams) ** 2 - 2.0 * lams.real)  # log |1 - lambda| / 4
    y = 0.25 * np.angle(1.0 - lams)
    return np.expm1(x) * np.cos(y) - 2.0 * np.sin(0.5 * y) ** 2


def _max_real_roots(coeffs) -> np.ndarray:
    """Largest root real part of each monic polynomial, ``coeffs`` (m, d) the coefficients
    below the leading 1 (highest power first): eigenvalues of the companion matrices."""
    c = np.asarray(coeffs, dtype=complex)
    m, d = c.shape
    comp = np.zeros((m, d, d), dtype=complex)
    comp[:, 0, :] = -c
    comp[:, np.arange(1, d), np.arange(d - 1)] = 1.0
    return np.linalg.eigvals(comp).real.max(axis=1) if m else np.zeros(0)


def integral_mode_max_real_parts(lams, integral_gain: float) -> np.ndarray:
    """With the position-error integrators (xi' = k_I q inside sigma_1), each mode lambda of
    the horizontal loop is s^5 + 4s^4 + 6s^3 + 4s^2 + lambda s + k_I lambda: its largest
    root real part per lambda (the disturbance observer adds only its own stable pole, at
    -law.observer_rate, whatever the graph: docs/reproduction.md, Wind)."""
    lams = np.asarray(lams, dtype=complex).ravel()
    uniq, inv = np.unique(np.round(lams, 12), return_inverse=True)
    one = np.ones_like(uniq)
    coeffs = np.stack([4 * one, 6 * one, 4 * one, uniq, integral_gain * uniq], axis=1)
    return _max_real_roots(coeffs)[inv]


def altitude_integral_max_real_parts(lap_eigs, kd: float, kp: float, integral_gain: float) -> np.ndarray:
    """The altitude loop of eq (7) with its consensus and the integrator xi_z' = k_I a2 e_z:
    per Laplacian eigenvalue lambda (mu = 1 + lambda, the own slot plus the consensus),
    s^3 + a1 s^2 + a2 mu s + k_I a2 mu; its largest root real part per lambda."""
    mu = 1.0 + np.asarray(lap_eigs, dtype=complex).ravel()
    uniq, inv = np.unique(np.round(mu, 12), return_inverse=True)
    coeffs = np.stack([kd * np.ones_like(uniq), kp * uniq, integral_gain * kp * uniq], axis=1)
    return _max_real_roots(coeffs)[inv]


def is_balanced_kind(kind: str, normalise: bool) -> bool:
    """Named topologies that are balanced (1^T L = 0) by construction."""
    return kind in ("cyclic", "complete") or (kind in ("chain", "star") and not normalise)


def leader_scale(graph: Graph, leader: int, gain: float = 1.0, normalise: bool = False) -> float:
    """The factor that replaces N in eq (58): 1 / pi_leader, pi the left null vector of L_w.

    For a balanced graph pi = 1/N and this is the paper's N. For an unbalanced one (a
    normalised star or chain, a leader that hears nobody) N would put the CM-tracking mode
    at N k pi_leader instead of k; 1 / pi_leader keeps it at k for every graph.
    """
    n = graph.n
    if n == 1 or is_balanced_kind(graph.kind, normalise):
        return float(n)
    lap = graph.laplacian(gain, normalise)
    a = np.vstack([lap.T, np.ones((1, n))])
    b = np.zeros(n + 1)
    b[-1] = 1.0
    pi = np.linalg.lstsq(a, b, rcond=None)[0]
    if not np.allclose(a @ pi, b, atol=1e-8) or pi[leader] <= 1e-9:
        return float(n)  # no unique left null vector (the leader does not reach everyone)
    return float(1.0 / pi[leader])


def horizontal_closed_loop_matrix(graph: Graph, leader: int, gain: float, normalise: bool,
                                  cm_gain_k: float) -> np.ndarray:
    """Matrix M with linear-zone horizontal dynamics x'''' + 4x''' + 6x'' + 4x' + M x = const.

    M = L_w + (c k / N) b 1^T: the weighted Laplacian plus the leader's CM-tracking term of
    (58) (u1 = c k (x_cm^d - x_cm) enters only the leader's row, b = e_leader), with
    c = leader_scale (the paper's N for balanced graphs).
    """
    m = graph.laplacian(gain, normalise).astype(complex)
    m[leader, :] += cm_gain_k * leader_scale(graph, leader, gain, normalise) / graph.n
    return m


def seconds_text(s: float) -> str:
    """A duration for messages: ``29.9``, ``117``, ``5,018``, ``1.62e+06``."""
    if not math.isfinite(s):
        return "inf"
    if s < 100:
        return f"{s:.3g}"
    return f"{s:,.0f}" if s < 1e5 else f"{s:.3g}"


DENSE_LIMIT = 600  # vehicles; above it named topologies use their closed-form spectra


def _named_spectrum(graph: Graph, gain: float, normalise: bool, cm_gain_k: float):
    """Closed-form Laplacian spectrum of a balanced named topology, its zero mode replaced by
    the CM-tracking mode k; None where no closed form applies.

    For a balanced graph 1^T L = 0, so 1^T is a left eigenvector of L + k b 1^T with
    eigenvalue k and the other modes are the Laplacian's. In-degree normalisation unbalances
    the chain and the star (the leader's share of the left null vector grows), so those
    go through the dense computation."""
    n = graph.n
    k = np.arange(1, n)
    if not is_balanced_kind(graph.kind, normalise):
        return None
    if graph.kind == "chain":
        lam = 2 - 2 * np.cos(np.pi * k / n)
    elif graph.kind == "cyclic":
        lam = 1 - np.exp(2j * np.pi * k / n)
    elif graph.kind == "complete":
        lam = np.full(n - 1, n / (n - 1) if normalise else float(n))
    elif graph.kind == "star":
        lam = np.concatenate([np.ones(n - 2), [float(n)]])
    else:
        return None
    return np.concatenate([[cm_gain_k], gain * np.asarray(lam, dtype=complex)])


class TooLargeToCheck(UnstableTopology):
    """A graph with no closed-form spectrum beyond the size the numerical check takes."""


def _vehicles(n: int) -> str:
    return "1 vehicle" if n == 1 else f"{n} vehicles"


CM_GAIN_REFERENCE = 1.5  # law.cm_gain_k's default: the gain an unstable verdict is retried with to name k


def stability_report(graph: Graph, leader: int = 0, gain: float = 1.0, normalise: bool = False,
                     cm_gain_k: float = 1.5, margin: float = MARGINAL_REAL_PART, integral_gain: float = 0.0,
                     altitude_gains: tuple[float, float] = (2.0, 1.0)) -> StabilityReport:
    """Stability of the formation modes in the linear zone (docs/reproduction.md).

    Up to ``DENSE_LIMIT`` vehicles (and for custom graphs up to 4x that) the eigenvalues
    of L_w + k b 1^T are computed numerically; larger named topologies use closed forms.
    Stable means every root's real part is below ``-margin`` 1/s (:data:`MARGINAL_REAL_PART`,
    the same for every size); a slowest root within ``margin`` of zero (either side) is
    called marginal, one further right unstable. With position-error integrators
    (``integral_gain`` = k_I > 0) each mode gains a state
    (:func:`integral_mode_max_real_parts`), and the altitude modes, which depend on k_I
    then (:func:`altitude_integral_max_real_parts`, ``altitude_gains`` = (a1, a2)), are
    checked too.
    """
    unreached = tuple(graph.unreached_from(leader))
    eig = _named_spectrum(graph, gain, normalise, cm_gain_k) if graph.n > DENSE_LIMIT else None
    dense = eig is None
    if eig is None:
        if graph.n > 4 * DENSE_LIMIT:
            raise TooLargeToCheck(
                f"{graph.kind} topology of {_vehicles(graph.n)}{' with normalised gains' if normalise else ''} "
                f"is too large to check (limit {4 * DENSE_LIMIT}); set topology.force = true to fly it unchecked")
        eig = np.linalg.eigvals(horizontal_closed_loop_matrix(graph, leader, gain, normalise, cm_gain_k))
    ki = float(integral_gain)
    reals = integral_mode_max_real_parts(eig, ki) if ki > 0 else mode_max_real_parts(eig)
    worst = int(np.argmax(reals))
    worst_re, worst_lam = float(reals[worst]), complex(eig[worst])
    alt_re = -np.inf
    if ki > 0:
        lap = (np.linalg.eigvals(graph.laplacian(gain, normalise)) if dense
               else np.concatenate([[0.0], eig[1:]]))  # the named spectra: the CM mode is the zero mode
        alt = altitude_integral_max_real_parts(lap, altitude_gains[0], altitude_gains[1], ki)
        alt_re = float(alt.max())
    slowest = max(worst_re, alt_re)
    stable = slowest < -margin and not unreached
    settle = SETTLING_ENVELOPE / abs(slowest) if slowest < 0 else float("inf")
    norm = "in-degree normalised" if normalise else "unit"
    what = f"{graph.kind} topology of {_vehicles(graph.n)} with {norm} consensus gain {gain:g}"
    lam = f"lambda={worst_lam.real:.3g}{worst_lam.imag:+.3g}j"
    poly = ("s^5+4s^4+6s^3+4s^2+lambda s+k_I lambda with the position-error integrators, "
            f"k_I={ki:g}" if ki > 0 else "s^4+4s^3+6s^2+4s+lambda is Hurwitz only for real 0<lambda<5")
    if unreached:
        reason = (f"vehicles {', '.join(str(v + 1) for v in unreached)} never hear the leader "
                  f"(vehicle {leader + 1}) through the {graph.kind} graph")
    elif abs(slowest) <= margin:
        est = (f"a linear-zone settling estimate of ~{seconds_text(settle)} s" if slowest < 0
               else "it does not decay in the linear zone")
        mode = f"mode ({lam})" if worst_re >= alt_re else "altitude mode (with the position-error integrators)"
        reason = (f"{what} is only marginally stable: its slowest {mode} has real part "
                  f"{slowest:+.3g} 1/s, within the margin of {margin:g} 1/s of zero ({est}; the rule, "
                  f"for every fleet size: a slowest real part within +-{margin:g} 1/s of zero is marginal)")
    elif not stable and worst_re < -margin:
        reason = (f"the altitude loop of {graph.kind} topology of {_vehicles(graph.n)} with the position-error "
                  f"integrators (law.integral_gain={ki:g}) is unstable in the linear zone: a root with real part "
                  f"{alt_re:+.3g} 1/s (s^3+a1 s^2+a2 mu s+k_I a2 mu, mu = 1 + a Laplacian eigenvalue); "
                  f"use a law.integral_gain below law.altitude_kd")
    elif not stable:
        # the CM gain k is in the leader's row: if a moderate k would be stable, it is k's doing
        cm_fault = cm_gain_k > CM_GAIN_REFERENCE and stability_report(
            graph, leader, gain, normalise, CM_GAIN_REFERENCE, margin, integral_gain, altitude_gains).stable
        hint = (f"use a lower law.cm_gain_k (with {CM_GAIN_REFERENCE:g} it is stable)" if cm_fault
                else "use a lower law.integral_gain" if ki > 0
                else "use normalised consensus gains or a lower consensus_gain")
        reason = (f"{what}{f' and law.cm_gain_k={cm_gain_k:g}' if cm_fault else ''} is unstable in the linear "
                  f"zone: Laplacian mode {lam} gives a root with real part {worst_re:+.3g} 1/s ({poly}); {hint}")
    else:
        reason = (f"{graph.kind} topology of {_vehicles(graph.n)}, {norm} gain {gain:g}"
                  + (f", position-error integrators k_I {ki:g}" if ki > 0 else "")
                  + f": stable in the linear zone, slowest mode real part {slowest:.3g} 1/s (marginal above "
                  f"-{margin:g}), linear-zone settling estimate ~{seconds_text(settle)} s (4/|Re|, saturation "
                  f"not counted)")
    return StabilityReport(stable, slowest, tuple(complex(v) for v in eig[:64]), worst_lam, settle,
                           unreached, reason, margin)


def check_stable(graph: Graph, leader: int, gain: float, normalise: bool, cm_gain_k: float,
                 force: bool = False, integral_gain: float = 0.0,
                 altitude_gains: tuple[float, float] = (2.0, 1.0)) -> StabilityReport:
    """Refuse an unstable combination with :class:`UnstableTopology` unless ``force``."""
    try:
        rep = stability_report(graph, leader, gain, normalise, cm_gain_k, integral_gain=integral_gain,
                               altitude_gains=altitude_gains)
    except TooLargeToCheck as exc:
        if not force:
            raise
        why = str(exc).split(";")[0] + "; flown unchecked (topology.force = true)"
        return StabilityReport(False, float("nan"), (), complex("nan"), float("inf"), (), why, MARGINAL_REAL_PART)
    if not rep.stable and not force:
        raise UnstableTopology(rep.reason + " (set topology.force = true to fly it anyway)")
    return rep
