"""Formation shapes as absolute slots p_i* in the formation frame.

Every shape returns an (N, 4) array of slots (x, y, z offset, yaw offset), metres and
radians, centred so that the mean of x and y is zero: a CM reference then places the
formation's centre. Feeding slots to the consensus term, sum_j w_ij((p_i - p_i*) - (p_j - p_j*)),
makes every shape consistent by construction. The paper's pairwise form (desired
p_i - p_j per edge) is converted to slots here and refused when it is inconsistent.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from .config import finite, toml_text
from .errors import ConfigError, InconsistentFormation, SeparationError

SHAPES = ("triangle", "line-x", "line-y", "polygon", "v", "grid", "custom", "pairwise")


def _centred(xy: np.ndarray) -> np.ndarray:
    slots = np.zeros((xy.shape[0], 4))
    slots[:, :2] = xy - xy.mean(axis=0)
    return slots


def polygon(n: int, radius_m: float) -> np.ndarray:
    """Regular n-gon of circumradius ``radius_m``; vehicle 1 ahead (+x), then counter-clockwise
    seen from above in the x-north, y-east frame (i.e. towards -y first)."""
    k = np.arange(n)
    ang = 2 * np.pi * k / n
    return _centred(np.stack([radius_m * np.cos(ang), -radius_m * np.sin(ang)], axis=1))


def triangle(n: int, radius_m: float) -> np.ndarray:
    """Equilateral triangle of circumradius r (side r*sqrt(3)); needs exactly 3 vehicles."""
    if n != 3:
        raise ConfigError(f"formation.shape='triangle' needs vehicles.count=3, got {n}; use 'polygon'")
    return polygon(3, radius_m)


def line(n: int, spacing_m: float, axis: str) -> np.ndarray:
    """Line of ``n`` vehicles ``spacing_m`` apart, vehicle 1 first along +axis (eqs (53)-(56))."""
    offs = -np.arange(n) * spacing_m
    xy = np.zeros((n, 2))
    xy[:, 0 if axis == "x" else 1] = offs
    return _centred(xy)


def v_shape(n: int, spacing_m: float, half_angle_deg: float = 35.0) -> np.ndarray:
    """V with the leader at the apex and followers alternating on the two arms behind it."""
    a = math.radians(half_angle_deg)
    xy = np.zeros((n, 2))
    for i in range(1, n):
        rank = (i + 1) // 2
        side = 1 if i % 2 else -1
        xy[i] = (-rank * spacing_m * math.cos(a), side * rank * spacing_m * math.sin(a))
    return _centred(xy)


def grid(n: int, spacing_m: float) -> np.ndarray:
    """Rows of ceil(sqrt(n)) vehicles, ``spacing_m`` apart."""
    cols = int(math.ceil(math.sqrt(n)))
    i = np.arange(n)
    xy = np.stack([-(i // cols) * spacing_m, (i % cols) * spacing_m], axis=1).astype(float)
    return _centred(xy)


def custom(n: int, slots) -> np.ndarray:
    """User slots: a list of [x, y] or [x, y, z] per vehicle, metres."""
    if slots is None or len(slots) != n:
        got = "none" if slots is None else len(slots)
        raise ConfigError(f"formation.slots must list {n} positions (one per vehicle), got {got}")
    out = np.zeros((n, 4))
    for k, s in enumerate(slots):
        if not (isinstance(s, (list, tuple)) and len(s) in (2, 3)
                and all(isinstance(v, (int, float)) and math.isfinite(v) for v in s)):
            raise ConfigError(f"formation.slots[{k}]={s!r} must be [x, y] or [x, y, z] in metres")
        out[k, :len(s)] = s
    out[:, :2] -= out[:, :2].mean(axis=0)
    return out


def pairwise(n: int, offsets, tol_m: float = 1e-6) -> np.ndarray:
    """Slots from desired offsets ``p_i - p_j = (dx, dy)`` (the paper's (43)-(56) form).

    ``offsets`` is a list of dicts with 1-based ``i``, ``j`` and ``dx``, ``dy`` (metres).
    The offsets must connect every vehicle and sum to zero around every cycle; otherwise
    :class:`InconsistentFormation` names the cycle and its residual.
    """
    if not offsets:
        raise ConfigError("formation.shape='pairwise' needs [[formation.offsets]] tables with i, j, dx, dy")
    adj: dict[int, list[tuple[int, np.ndarray]]] = {k: [] for k in range(n)}
    edges = []
    for k, o in enumerate(offsets):
        if not isinstance(o, dict):
            raise ConfigError(f"formation.offsets[{k}]={o!r} must be a table with keys i, j, dx, dy")
        unknown = set(o) - {"i", "j", "dx", "dy"}
        if unknown:
            raise ConfigError(f"formation.offsets[{k}] has unknown key(s) {sorted(unknown)}; accepted: i, j, dx, dy")
        ij, dxy = (o.get("i"), o.get("j")), (o.get("dx", 0.0), o.get("dy", 0.0))
        if not (all(isinstance(v, int) and not isinstance(v, bool) for v in ij)
                and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in dxy)):
            raise ConfigError(f"formation.offsets[{k}]={toml_text(o)} needs whole numbers i, j and numbers dx, dy "
                              "(m)")
        i, j = int(o["i"]) - 1, int(o["j"]) - 1
        if not all(finite(v) for v in dxy):  # (an integer too large for a float included)
            raise ConfigError(f"formation.offsets[{k}] has a non-finite offset {toml_text(list(dxy))}")
        d = np.array([float(dxy[0]), float(dxy[1])])
        if not (0 <= i < n and 0 <= j < n) or i == j:
            raise ConfigError(f"formation.offsets[{k}] pairs vehicles {i + 1} and {j + 1}; "
                              f"both must be distinct in 1..{n}")
        if not np.all(np.isfinite(d)):
            raise ConfigError(f"formation.offsets[{k}] has a non-finite offset {d.tolist()}")
        adj[i].append((j, -d))  # p_j = p_i - d
        adj[j].append((i, d))   # p_i = p_j + d
        edges.append((i, j, d))
    # spanning tree by BFS from vehicle 1
    pos = {0: np.zeros(2)}
    parent: dict[int, int | None] = {0: None}
    queue = deque([0])
    while queue:
        v = queue.popleft()
        for w, step in adj[v]:
            if w not in pos:
                pos[w] = pos[v] + step
                parent[w] = v
                queue.append(w)
    missing = [k + 1 for k in range(n) if k not in pos]
    if missing:
        raise ConfigError(f"formation.offsets leave vehicle(s) {missing} unconnected to vehicle 1")

    def path_to_root(v):
        out = []
        while v is not None:
            out.append(v)
            v = parent[v]
        return out

    for i, j, d in edges:
        resid = (pos[i] - pos[j]) - d
        if np.linalg.norm(resid) > tol_m:
            pi, pj = path_to_root(i), path_to_root(j)
            common = next(v for v in pi if v in pj)
            cycle = pi[:pi.index(common) + 1] + list(reversed(pj[:pj.index(common)]))
            names = " -> ".join(str(v + 1) for v in cycle + [cycle[0]])
            raise InconsistentFormation(
                f"formation.offsets are inconsistent around the cycle {names}: offsets along it "
                f"sum to ({resid[0] + 0.0:+.4f}, {resid[1] + 0.0:+.4f}) m (residual {np.linalg.norm(resid):.4f} m) "
                f"instead of zero (offset {i + 1}-{j + 1} "
                f"disagrees with the others); no positions satisfy them")
    xy = np.array([pos[k] for k in range(n)])
    return _centred(xy)


def check_separation(slots: np.ndarray, min_separation_m: float) -> None:
    """Refuse slots closer than ``min_separation_m`` in the horizontal plane, naming the
    closest pair: every pair for small fleets, else each slot's nearest neighbour
    (:func:`flightcore.metrics.min_separation`), O(N) to O(N log N)."""
    n = slots.shape[0]
    if n < 2 or min_separation_m <= 0:
        return
    from .metrics import min_separation

    d, a, b = (float(v[0]) if k == 0 else int(v[0])
               for k, v in enumerate(min_separation(np.asarray(slots, dtype=float)[None, :, :2])))
    if d < min_separation_m:
        raise SeparationError(
            f"formation slots of vehicles {a + 1} and {b + 1} are {d:.3f} m apart, closer than "
            f"formation.min_separation={min_separation_m:g} m")


def paper_cyclic_offsets(radius_m: float = 1.0) -> list[dict]:
    """The paper's literal cyclic offsets (43)-(48). Inconsistent: y sums to r around the cycle."""
    r, c, s = radius_m, math.cos, math.sin
    return [
        {"i": 1, "j": 2, "dx": r * c(math.pi / 6), "dy": r * s(math.pi / 6)},
        {"i": 3, "j": 1, "dx": -r * c(math.pi / 6), "dy": -r * s(math.pi / 6)},
        {"i": 2, "j": 3, "dx": r * c(math.pi / 2), "dy": 2 * r * s(math.pi / 6)},
    ]


def paper_chain_offsets() -> list[dict]:
    """The paper's chain offsets (49)-(52): consistent, an isosceles triangle (1, 1, sqrt 3)."""
    return [
        {"i": 1, "j": 2, "dx": math.cos(math.pi / 6), "dy": math.sin(math.pi / 6)},
        {"i": 2, "j": 3, "dx": math.cos(math.pi / 2), "dy": 2 * math.sin(math.pi / 6)},
    ]


def make_shape(shape: str, n: int, radius_m: float = 1.0, spacing_m: float = 1.0,
               slots=None, offsets=None, angle_deg: float = 35.0) -> np.ndarray:
    """Dispatch on the shape name (see ``SHAPES``)."""
    for name, v in (("formation.radius", radius_m), ("formation.spacing", spacing_m)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ConfigError(f"{name}={v!r} must be a positive number of metres")
    if shape == "triangle":
        return triangle(n, radius_m)
    if shape == "polygon":
        return polygon(n, radius_m)
    if shape == "line-x":
        return line(n, spacing_m, "x")
    if shape == "line-y":
        return line(n, spacing_m, "y")
    if shape == "v":
        return v_shape(n, spacing_m, angle_deg)
    if shape == "grid":
        return grid(n, spacing_m)
    if shape == "custom":
        return custom(n, slots)
    if shape == "pairwise":
        return pairwise(n, offsets)
    raise ConfigError(f"formation.shape={shape!r} is not one of {', '.join(SHAPES)}")
