"""Nearest neighbours of a fleet's positions by a cell list (uniform grid over x, y).

For the metrics of large fleets (:mod:`flightcore.metrics`): the ``k`` nearest points of
some of the points, exactly, in O(N) for a fleet spread over its area (a formation, a
flying fleet). The points are binned into square cells of about ``CELL_FILL`` points each
over their bounding box; a query visits rings of cells around its own until it holds
``k`` points no farther than every point of the rings it has not visited (a point in
ring R is at least (R - 1) cell sides away horizontally, hence in 3-D too).

A fleet that does not spread (a cell would hold more than ``MAX_FILL`` points: a far
outlier stretching the box, a stack of vehicles one above the other) is left to the
caller's k-d tree (:func:`knn` returns None). The cell list exists because importing
``scipy.spatial`` costs 0.3-0.45 s per process here, a third of a 10,000-vehicle batch
run's start-up (docs/performance.md); it answers what ``cKDTree.query`` answers.
"""

from __future__ import annotations

import math

import numpy as np

from ._compile import jit

CELL_FILL = 2.0  # points per cell on average
MAX_FILL = 64    # points in the fullest cell beyond which the caller's k-d tree is used


@jit
def _column(v, v0, h, n):
    """The cell column (or row) 0..n-1 of coordinate ``v`` on a grid from ``v0`` of side ``h``."""
    c = int((v - v0) / h)
    return 0 if c < 0 else (n - 1 if c >= n else c)


@jit(nrt=True)
def _bin(p, x0, y0, h, nx, ny, start, order, cell):
    """Counting sort of the points into cells: ``order[start[c]:start[c + 1]]`` are the
    points of cell c = cx ny + cy. Returns the fullest cell's count."""
    n = p.shape[0]
    for c in range(start.shape[0]):
        start[c] = 0
    for i in range(n):
        c = _column(p[i, 0], x0, h, nx) * ny + _column(p[i, 1], y0, h, ny)
        cell[i] = c
        start[c + 1] += 1
    fullest = 0
    for c in range(nx * ny):
        if start[c + 1] > fullest:
            fullest = start[c + 1]
        start[c + 1] += start[c]
    fill = np.zeros(nx * ny, dtype=np.int64)
    for i in range(n):
        c = cell[i]
        order[start[c] + fill[c]] = i
        fill[c] += 1
    return fullest


@jit
def _search(p, own, start, order, x0, y0, h, nx, ny, dist, idx):
    """The ``k`` = dist.shape[1] nearest points of each ``p[own[q]]`` into dist/idx[q],
    ascending (the point itself included, at 0)."""
    k = dist.shape[1]
    dim = p.shape[1]
    for q in range(own.shape[0]):
        a = own[q]
        cx = _column(p[a, 0], x0, h, nx)
        cy = _column(p[a, 1], y0, h, ny)
        found = 0
        r_max = nx if nx > ny else ny
        for r in range(r_max + 1):
            for gx in range(cx - r, cx + r + 1):
                if gx < 0 or gx >= nx:
                    continue
                edge = gx == cx - r or gx == cx + r
                gy = cy - r
                while gy <= cy + r:
                    if 0 <= gy < ny:
                        c = gx * ny + gy
                        for s in range(start[c], start[c + 1]):
                            j = order[s]
                            d2 = 0.0
                            for m in range(dim):
                                dd = p[j, m] - p[a, m]
                                d2 += dd * dd
                            d = math.sqrt(d2)
                            if found < k or d < dist[q, k - 1]:
                                # insert, keeping dist[q, :found] ascending
                                pos = found if found < k else k - 1
                                while pos > 0 and dist[q, pos - 1] > d:
                                    if pos < k:
                                        dist[q, pos] = dist[q, pos - 1]
                                        idx[q, pos] = idx[q, pos - 1]
                                    pos -= 1
                                dist[q, pos] = d
                                idx[q, pos] = j
                                if found < k:
                                    found += 1
                    # a ring's inner rows hold only its two end cells
                    gy = gy + 1 if edge or gy == cy + r else cy + r
            if found == k and dist[q, k - 1] <= r * h:
                break


def knn(points: np.ndarray, own: np.ndarray, k: int):
    """(dist (Q, k), idx (Q, k)) of the ``k`` nearest of ``points`` (N, D >= 2, finite) to
    each ``points[own]``, ascending, the point itself included (as ``cKDTree.query(points[own],
    k)``; past N: inf and index -1, where cKDTree says N), or None when the points do not
    spread over their box or are not all finite (the caller's k-d tree decides then)."""
    p = np.ascontiguousarray(points, dtype=float)
    own = np.ascontiguousarray(own, dtype=np.int64)
    n = p.shape[0]
    if n == 0 or k < 1 or p.ndim != 2 or p.shape[1] < 2 or not np.isfinite(p).all():
        return None
    lo, hi = p[:, :2].min(axis=0), p[:, :2].max(axis=0)
    w, ll = float(hi[0] - lo[0]), float(hi[1] - lo[1])
    ext = max(w, ll)
    if not ext > 0.0:
        return None
    floor = ext / n  # a fleet on a line: cells of the line's length over N along the other axis
    h = math.sqrt(max(w, floor) * max(ll, floor) * CELL_FILL / n)
    nx, ny = int(w / h) + 1, int(ll / h) + 1
    start = np.zeros(nx * ny + 1, dtype=np.int64)
    order = np.empty(n, dtype=np.int64)
    cell = np.empty(n, dtype=np.int64)
    if _bin(p, float(lo[0]), float(lo[1]), h, nx, ny, start, order, cell) > MAX_FILL:
        return None
    dist = np.full((own.size, k), np.inf)
    idx = np.full((own.size, k), -1, dtype=np.int64)
    _search(p, own, start, order, float(lo[0]), float(lo[1]), h, nx, ny, dist, idx)
    return dist, idx
