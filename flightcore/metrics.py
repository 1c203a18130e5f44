"""Formation metrics on sampled trajectories (numpy; a cell list or scipy.spatial's k-d tree for large fleets).

positions are (..., N, 2) horizontal positions in metres (``...`` = samples, runs),
slots (N, 2) formation slots. Every metric costs O(N) or O(N log N) time and O(N) memory
per sample, so a 10^5-vehicle fleet is measured as fast as it is simulated:

- the **distance error** max |d_ij - d_ij*| is a maximum over a :class:`PairSet`: every
  pair up to ``ALL_PAIRS_MAX_N`` vehicles (exact), else the information graph's edges
  plus each slot's ``KNN_K`` nearest slots (``"edges+knn"``: the pairs the law regulates
  and the local shape; the global shape is in the exact slot error);
- the **slot error** and the **coordination error** (RMS over every pair, through the
  closed form sum_{i<j} |e_i - e_j|^2 = N sum_i |e_i - mean e|^2) are exact at any N;
- the **minimum separation** (3-D, centre to centre) is exact at any N: brute force over
  every pair up to ``ALL_PAIRS_MAX_N`` vehicles, else each vehicle's nearest neighbour.

Nearest neighbours of large fleets come from a cell list (:mod:`flightcore.cells`: exact,
O(N) for a fleet spread over its area, and no ``scipy.spatial`` import, 0.3-0.45 s of a
process's start-up), else (a fleet bunched in a few cells of its box) from scipy's k-d tree.

Large temporaries are built in chunks of about ``CHUNK_VALUES`` numbers; nothing here
builds an N x N array above ``ALL_PAIRS_MAX_N`` vehicles (``pairwise_distances`` is the
one all-pairs helper, for small fleets and tests).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ALL_PAIRS_MAX_N = 256  # vehicles; above this, pairs are graph edges + k nearest slots
KNN_K = 8              # nearest slots per vehicle in the "edges+knn" pair set
CHUNK_VALUES = 1 << 21  # numbers per temporary array (16 MiB of float64)


@dataclass(frozen=True)
class PairSet:
    """Vehicle pairs (i[p] < j[p], 0-based) over which the distance error is taken."""

    i: np.ndarray
    j: np.ndarray
    method: str        # "all" | "edges+knn"
    k: int | None      # nearest slots per vehicle ("edges+knn"), else None
    threshold_n: int   # every pair up to this many vehicles

    def __len__(self) -> int:
        return int(self.i.size)

    def describe(self) -> dict:
        """The ``metrics`` entry of summary.json."""
        return {"pairs": self.method, "k": self.k, "threshold_n": self.threshold_n,
                "n_pairs": len(self)}


def _kdtree(points: np.ndarray):
    from scipy.spatial import cKDTree  # imported only for large fleets (~0.25 s)

    return cKDTree(points, balanced_tree=False, compact_nodes=False)


def _query(p: np.ndarray, own: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(dist (Q, k), idx (Q, k)): the ``k`` nearest points of ``p`` (N, D, finite) to each
    ``p[own]``, ascending, the point itself included (``cKDTree(p).query(p[own], k)``): the
    cell list where the points spread over their box, else the k-d tree."""
    from . import cells

    own = np.asarray(own, dtype=np.int64)
    res = cells.knn(p, own, k)
    if res is None:
        dist, idx = _kdtree(p).query(p[own], k=k)
        return np.asarray(dist).reshape(own.size, k), np.asarray(idx).reshape(own.size, k)
    return res


def _unique_pairs(a: np.ndarray, b: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Sorted unique undirected pairs (lo < hi) of the 0-based index arrays a, b."""
    a, b = np.asarray(a, dtype=np.int64), np.asarray(b, dtype=np.int64)
    keep = a != b
    lo, hi = np.minimum(a[keep], b[keep]), np.maximum(a[keep], b[keep])
    code = np.sort(lo * n + hi)
    code = code[np.concatenate([[True], code[1:] != code[:-1]])] if code.size else code
    return code // n, code % n


def knn_pairs(points: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Unique pairs (i < j) joining each point to its ``k`` nearest others (:func:`_query`)."""
    n = len(points)
    kk = min(k + 1, n)  # the point itself comes back as its own nearest
    _, idx = _query(np.asarray(points, dtype=float), np.arange(n), kk)
    rows = np.repeat(np.arange(n), kk)
    return _unique_pairs(rows, idx.ravel(), n)


def metric_pairs(slots: np.ndarray, edges=None, k: int = KNN_K,
                 threshold_n: int = ALL_PAIRS_MAX_N) -> PairSet:
    """The pair set of a formation: every pair for N <= ``threshold_n``, else the graph
    ``edges`` ((E, 2) 0-based, either direction) plus each slot's ``k`` nearest slots."""
    slots = np.asarray(slots, dtype=float)[:, :2]
    n = len(slots)
    if n <= threshold_n:
        i, j = np.triu_indices(n, 1)
        return PairSet(i, j, "all", None, threshold_n)
    ki, kj = knn_pairs(slots, k)
    e = np.asarray(edges if edges is not None else np.zeros((0, 2)), dtype=np.int64).reshape(-1, 2)
    i, j = _unique_pairs(np.concatenate([ki, e[:, 0]]), np.concatenate([kj, e[:, 1]]), n)
    return PairSet(i, j, "edges+knn", k, threshold_n)


def _chunks(n_rows: int, values_per_row: int):
    step = max(1, CHUNK_VALUES // max(1, values_per_row))
    for a in range(0, n_rows, step):
        yield slice(a, min(a + step, n_rows))


def centre_of_mass(positions: np.ndarray) -> np.ndarray:
    """(..., N, 2) -> (..., 2)."""
    return positions.mean(axis=-2)


def pairwise_distances(positions: np.ndarray) -> np.ndarray:
    """(..., N, 2) -> (..., N, N) horizontal distances. O(N^2): small fleets only."""
    d = positions[..., :, None, :] - positions[..., None, :, :]
    return np.sqrt((d ** 2).sum(axis=-1))


def pair_distances(positions: np.ndarray, pairs: PairSet) -> np.ndarray:
    """(..., N, D) -> (..., P) distances over ``pairs``."""
    d = positions[..., pairs.i, :] - positions[..., pairs.j, :]
    return np.sqrt((d ** 2).sum(axis=-1))


def distance_error(positions: np.ndarray, slots: np.ndarray, pairs: PairSet | None = None) -> np.ndarray:
    """Largest |d_ij - d_ij*| over ``pairs`` (default :func:`metric_pairs` of the slots,
    without graph edges), metres: (..., N, 2) -> (...)."""
    positions = np.asarray(positions, dtype=float)
    n = positions.shape[-2]
    lead = positions.shape[:-2]
    if n < 2:
        return np.zeros(lead)
    slots = np.asarray(slots, dtype=float)[:, :2]
    pairs = metric_pairs(slots) if pairs is None else pairs
    want = pair_distances(slots, pairs)
    flat = positions.reshape(-1, n, positions.shape[-1])
    out = np.empty(flat.shape[0])
    for c in _chunks(flat.shape[0], 3 * len(pairs)):
        out[c] = np.abs(pair_distances(flat[c], pairs) - want).max(axis=-1)
    return out.reshape(lead)


def slot_error(positions: np.ndarray, slots: np.ndarray) -> np.ndarray:
    """Largest distance of a vehicle from its slot relative to the CM, metres: (..., N, 2) -> (...).

    Translation-invariant: the formation shape error, not the tracking error."""
    rel = positions - centre_of_mass(positions)[..., None, :]
    s = slots - slots.mean(axis=0)
    return np.sqrt(((rel - s) ** 2).sum(axis=-1)).max(axis=-1)


def coordination_error(positions: np.ndarray, slots: np.ndarray,
                       threshold_n: int = ALL_PAIRS_MAX_N) -> np.ndarray:
    """RMS over every pair of ((p_i - p_j) - (p_i* - p_j*)), metres: (..., N, 2) -> (...).

    Pair by pair up to ``threshold_n`` vehicles; above, the exact O(N) closed form
    sum_{i<j} |e_i - e_j|^2 = N sum_i |e_i - mean e|^2 with e = p - p*."""
    n = positions.shape[-2]
    if n < 2:
        return np.zeros(positions.shape[:-2])
    if n > threshold_n:
        e = positions - slots
        e = e - e.mean(axis=-2, keepdims=True)
        return np.sqrt(2.0 * (e ** 2).sum(axis=(-2, -1)) / (n - 1))
    d = positions[..., :, None, :] - positions[..., None, :, :]
    ds = slots[:, None, :] - slots[None, :, :]
    e = ((d - ds) ** 2).sum(axis=-1)
    iu = np.triu_indices(n, 1)
    return np.sqrt(e[..., iu[0], iu[1]].mean(axis=-1))


def _nearest_brute(p: np.ndarray):
    """(C, N, D) -> per row (distance, i, j) of the closest pair, every pair."""
    n = p.shape[1]
    d2 = ((p[:, :, None, :] - p[:, None, :, :]) ** 2).sum(axis=-1)
    d2[:, np.arange(n), np.arange(n)] = np.inf
    d2[~np.isfinite(d2)] = np.inf
    flat = d2.reshape(len(p), -1).argmin(axis=1)
    i, j = flat // n, flat % n
    dist = np.sqrt(d2.reshape(len(p), -1)[np.arange(len(p)), flat])
    return dist, np.minimum(i, j), np.maximum(i, j)


def _neighbours(p: np.ndarray, own: np.ndarray):
    """Nearest other point of each of ``p[own]``: (distance, index). The point itself
    comes back first, unless a duplicate does."""
    own = np.asarray(own, dtype=np.int64)
    dist, idx = _query(p, own, 2)
    first_is_self = idx[:, 0] == own
    return np.where(first_is_self, dist[:, 1], dist[:, 0]), np.where(first_is_self, idx[:, 1], idx[:, 0])


def _nearest_tree(p: np.ndarray):
    """(N, D) -> (distance, i, j) of the closest pair from each point's nearest neighbour."""
    ok = np.nonzero(np.isfinite(p).all(axis=1))[0]
    if ok.size < 2:
        return np.inf, -1, -1
    q = p[ok]
    dist, idx = _neighbours(q, np.arange(ok.size))
    a = int(np.argmin(dist))
    i, j = int(ok[a]), int(ok[idx[a]])
    return float(dist[a]), min(i, j), max(i, j)


def min_separation(positions: np.ndarray, threshold_n: int = ALL_PAIRS_MAX_N):
    """Closest approach between two vehicles, centre to centre, at each sample.

    positions : (..., N, D) (D = 3 for the 3-D separation). Returns (distance (...),
    i (...), j (...)) with i < j 0-based (inf, -1, -1 where fewer than two vehicles are
    finite). Exact: every pair up to ``threshold_n`` vehicles, else each vehicle's nearest
    neighbour (:func:`_query`: a cell list, or a k-d tree; O(N) to O(N log N))."""
    positions = np.asarray(positions, dtype=float)
    n, dim = positions.shape[-2:]
    lead = positions.shape[:-2]
    flat = positions.reshape(-1, n, dim)
    dist = np.full(flat.shape[0], np.inf)
    i = np.full(flat.shape[0], -1, dtype=np.int64)
    j = np.full(flat.shape[0], -1, dtype=np.int64)
    if n >= 2 and n <= threshold_n:
        for c in _chunks(flat.shape[0], n * n * (dim + 1)):
            dist[c], i[c], j[c] = _nearest_brute(flat[c])
        bad = ~np.isfinite(dist)
        i[bad], j[bad] = -1, -1
    elif n >= 2:
        for s in range(flat.shape[0]):
            dist[s], i[s], j[s] = _nearest_tree(flat[s])
    return dist.reshape(lead), i.reshape(lead), j.reshape(lead)


def closest_approach(positions: np.ndarray, threshold_n: int = ALL_PAIRS_MAX_N):
    """Closest approach of two vehicles over every sample: (distance, sample, i, j), exact
    (inf, -1, -1, -1 without two finite vehicles). positions : (S, N, D).

    Above ``threshold_n`` vehicles, a full nearest-neighbour pass (:func:`_query`) at an anchor
    sample gives each vehicle's clearance r_i. Distances do not change under a common
    translation c, so with m_i = |moved_i - c| no pair (i, j) is closer than
    r_i - m_i - m_j later on. With tau the 99th percentile of m, a vehicle is queried when
    m_i > tau or r_i - m_i - tau is below the best distance so far: every pair closer than
    that has a queried member, whose nearest neighbour the query finds. The anchor moves
    when more than an eighth of the fleet needs a query."""
    positions = np.asarray(positions, dtype=float)
    n_s, n = positions.shape[:2]
    none = (np.inf, -1, -1, -1)
    if n < 2 or n_s == 0:
        return none
    if n <= threshold_n:
        d, i, j = min_separation(positions, threshold_n)
        s = int(np.argmin(d))
        return (float(d[s]), s, int(i[s]), int(j[s])) if np.isfinite(d[s]) else none
    best = none
    anchor = clearance = None
    for s in range(n_s):
        p = positions[s]
        if anchor is not None:
            delta = p - anchor
            moved = np.sqrt(((delta - np.median(delta, axis=0)) ** 2).sum(axis=1))
            tau = np.partition(moved, (99 * n) // 100)[(99 * n) // 100]
            active = np.nonzero((moved > tau) | ~(clearance - moved - tau >= best[0]))[0]  # nan: query
            if active.size <= n // 8:
                if active.size:
                    d, j = _neighbours(p, active)
                    a = int(np.argmin(d))
                    if d[a] < best[0]:
                        i, jj = int(active[a]), int(j[a])
                        best = (float(d[a]), s, min(i, jj), max(i, jj))
                continue
        if not np.isfinite(p).all():  # a diverged vehicle: this sample alone, no anchor
            d, i, j = _nearest_tree(p)
            anchor = None
        else:
            clearance, nn = _neighbours(p, np.arange(n))
            anchor = p.copy()
            a = int(np.argmin(clearance))
            d, i, j = float(clearance[a]), min(a, int(nn[a])), max(a, int(nn[a]))
        if d < best[0]:
            best = (d, s, i, j)
    return best


def tilt(roll: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    """Angle between the body z axis and the vertical, rad (any yaw): acos(cos roll cos pitch),
    computed as atan2(sqrt(sin^2 roll + cos^2 roll sin^2 pitch), cos roll cos pitch) so
    that small angles keep their precision."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    return np.arctan2(np.sqrt(sr * sr + (cr * sp) ** 2), cr * cp)


def settling_time(t: np.ndarray, err: np.ndarray, tol: float, t_from: float = 0.0,
                  t_to: float | None = None) -> float:
    """First time after ``t_from`` from which ``err`` stays below ``tol`` until ``t_to``
    (nan if it never settles)."""
    t_to = t[-1] if t_to is None else t_to
    m = (t >= t_from) & (t <= t_to)
    tt, ee = t[m], err[m]
    if tt.size == 0 or not ee[-1] < tol:
        return float("nan")
    bad = np.nonzero(~(ee < tol))[0]
    return float(tt[0] if bad.size == 0 else tt[min(bad[-1] + 1, tt.size - 1)])
