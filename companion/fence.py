"""The companion's geofence watch: a breach announced once, and the landing it may call.

The law holds a vehicle inside the fence with a bounded term (:func:`flightcore.step.fence_push`,
``[geofence]``). Should the vehicle still cross the boundary (a gust stronger than the
term, a fence parameter changed in flight), :class:`FenceWatch` reports the breach once
(STATUSTEXT CRITICAL naming the fence) and, with ``geofence.action = "land"``, asks the
companion to land (``FlightControl.begin_landing``); with ``hold`` the vehicle keeps
flying, the term pushing it back in. The breach clears once the vehicle is back inside
by half the margin (a vehicle landing stays landing). Pure: no clock, no link.
"""

from __future__ import annotations

from flightcore import geofence as gf


class FenceWatch:
    def __init__(self):
        self.breached = False
        self.breaches = 0  # how many times the fence was crossed (for tests and logs)

    def update(self, fence, x: float, y: float, z: float, flying: bool) -> tuple[str | None, bool]:
        """(the text of a new breach or None, land now) for the vehicle at (x, y, z) m."""
        if not fence.on or not flying:
            return None, False
        d = gf.signed_distance(fence.vertices(), x, y)
        if self.breached:
            if d > 0.5 * fence.margin and z < fence.alt_max - 0.5 * fence.margin:
                self.breached = False
            return None, False
        if d >= 0.0 and z <= fence.alt_max:
            return None, False
        self.breached = True
        self.breaches += 1
        where = (f"{-d:.2f} m outside the geofence polygon" if d < 0.0
                 else f"{z:.2f} m, above the geofence ceiling {fence.alt_max:g} m")
        land = fence.action == "land"
        return f"geofence breached at ({x:.1f}, {y:.1f}) m: {where}; {'landing' if land else 'holding inside'}", land
