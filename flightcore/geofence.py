"""The geofence's geometry: an inclusion polygon in the local paper frame (x north, y east,
m), pure numpy-free Python for the checks at resolve time and the companion's refusals.

The law's bounded term that holds a vehicle inside is :func:`flightcore.step.fence_push`
(compiled, reads the polygon packed in the fleet parameters); this module holds what the
resolve and the companion need: the signed distance of a point to the polygon (positive
inside) and the check of a point against the fence with its margin.
"""

from __future__ import annotations

import math

#: the most vertices a fence polygon may have (packed in the law's fleet parameters)
MAX_VERTICES = 32


def inside(poly, x: float, y: float) -> bool:
    """(x, y) is inside the simple polygon ``poly`` (list of (x, y)) by the crossing rule."""
    c = False
    n = len(poly)
    for k in range(n):
        x1, y1 = poly[k]
        x2, y2 = poly[(k + 1) % n]
        if (y1 > y) != (y2 > y):
            xc = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
            if x < xc:
                c = not c
    return c


def edge_distance(poly, x: float, y: float) -> float:
    """Distance (m) of (x, y) to the nearest edge of ``poly``."""
    best = math.inf
    n = len(poly)
    for k in range(n):
        x1, y1 = poly[k]
        x2, y2 = poly[(k + 1) % n]
        ex, ey = x2 - x1, y2 - y1
        ll = ex * ex + ey * ey
        u = 0.0 if ll <= 0.0 else max(0.0, min(1.0, ((x - x1) * ex + (y - y1) * ey) / ll))
        best = min(best, math.hypot(x - (x1 + u * ex), y - (y1 + u * ey)))
    return best


def signed_distance(poly, x: float, y: float) -> float:
    """Distance (m) of (x, y) to the boundary of ``poly``: positive inside, negative outside."""
    d = edge_distance(poly, x, y)
    return d if inside(poly, x, y) else -d


def simple(poly) -> bool:
    """No two non-adjacent edges of ``poly`` cross (a simple polygon)."""
    n = len(poly)

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        for j in range(i + 1, n):
            if j == i or (j + 1) % n == i or (i + 1) % n == j:
                continue
            c, d = poly[j], poly[(j + 1) % n]
            if (cross(a, b, c) * cross(a, b, d) < 0) and (cross(c, d, a) * cross(c, d, b) < 0):
                return False
    return True


def area(poly) -> float:
    """Signed area (m^2, positive counter-clockwise in (x, y))."""
    n = len(poly)
    return 0.5 * sum(poly[k][0] * poly[(k + 1) % n][1] - poly[(k + 1) % n][0] * poly[k][1] for k in range(n))


def violation(fence, x: float, y: float, z: float | None = None, margin: float | None = None) -> str | None:
    """Why (x, y[, z]) is not inside ``fence`` (a GeofenceConfig) by ``margin`` (default
    the fence's), or None when it is. The text names the fence."""
    m = fence.margin if margin is None else margin
    poly = fence.vertices()
    d = signed_distance(poly, x, y)
    if d < m:
        where = "outside the geofence" if d < 0 else f"{d:.2f} m inside the geofence, within its margin {m:g} m"
        return f"({x:g}, {y:g}) m is {where}" if d >= 0 else f"({x:g}, {y:g}) m is {-d:.2f} m {where}"
    if z is not None:
        if z > fence.alt_max - m:
            return f"altitude {z:g} m is above the geofence ceiling {fence.alt_max:g} m less its margin {m:g} m"
        if z < fence.alt_min + m and fence.alt_min > 0:
            return f"altitude {z:g} m is below the geofence floor {fence.alt_min:g} m plus its margin {m:g} m"
    return None
