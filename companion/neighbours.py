"""Last-heard states of the other vehicles, from their radio broadcasts.

Each vehicle broadcasts LOCAL_POSITION_NED + ATTITUDE (docs/protocol.md). The table keeps
the latest of each per sysid, stamped with the receive time on *this* vehicle's clock
(the companion clock, seconds), converted to the paper frame (z up). A vehicle is

* **fresh** while both its position and attitude are younger than the timeout;
* **participating** unless its last HEARTBEAT says it is disarmed or not flying the
  formation (custom_mode other than FLYING): a landing or parked vehicle must not pull
  the others' altitude or CM estimate;
* **live** when fresh and participating: only live vehicles enter the consensus sum and
  the leader's CM estimate.

Poses are dead-reckoned to the query time: ``p + v * age`` and ``yaw + yaw_rate * age``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from flightcore import frames
from flightcore.law import wrap_pi


@dataclass
class Heard:
    """What is known of one vehicle; times in seconds of the companion clock (None: never)."""

    sysid: int
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)  # paper frame, m
    vel: tuple[float, float, float] = (0.0, 0.0, 0.0)  # paper frame, m/s
    t_pos: float | None = None
    yaw: float = 0.0  # rad
    yaw_rate: float = 0.0  # rad/s
    t_att: float | None = None
    participating: bool = True
    was_fresh: bool = False  # freshness at the last refresh(), for lost/restored events
    ever_fresh: bool = False  # the first time a vehicle is heard is not a "restored" event

    def age(self, t: float) -> float:
        """Age of the older of position and attitude, s (inf if either was never heard)."""
        if self.t_pos is None or self.t_att is None:
            return math.inf
        return max(t - self.t_pos, t - self.t_att, 0.0)


class NeighbourTable:
    """Latest broadcast state per sysid with freshness, participation and dead reckoning."""

    def __init__(self, own_sysid: int, timeout_s: float):
        self.own_sysid = own_sysid
        self.timeout_s = float(timeout_s)
        self._heard: dict[int, Heard] = {}

    def _entry(self, sysid: int) -> Heard:
        h = self._heard.get(sysid)
        if h is None:
            h = self._heard[sysid] = Heard(sysid)
        return h

    # -- updates (values already checked finite by the caller)
    def on_position(self, sysid: int, x: float, y: float, z_ned: float, vx: float, vy: float,
                    vz_ned: float, t: float) -> None:
        """LOCAL_POSITION_NED heard at companion time ``t`` (s)."""
        h = self._entry(sysid)
        h.pos = frames.position_ned_to_paper(x, y, z_ned)
        h.vel = frames.velocity_ned_to_paper(vx, vy, vz_ned)
        h.t_pos = t

    def on_attitude(self, sysid: int, yaw: float, yaw_rate: float, t: float) -> None:
        """ATTITUDE heard at companion time ``t`` (s)."""
        h = self._entry(sysid)
        h.yaw = yaw
        h.yaw_rate = yaw_rate
        h.t_att = t

    def on_heartbeat(self, sysid: int, participating: bool) -> None:
        self._entry(sysid).participating = participating

    # -- queries
    def entry(self, sysid: int) -> Heard | None:
        """What is known of ``sysid`` (None if never heard)."""
        return self._heard.get(sysid)

    def fresh(self, sysid: int, t: float) -> bool:
        h = self._heard.get(sysid)
        return h is not None and h.age(t) <= self.timeout_s

    def live(self, sysid: int, t: float) -> bool:
        h = self._heard.get(sysid)
        return h is not None and h.participating and h.age(t) <= self.timeout_s

    def participating(self, sysid: int) -> bool:
        """False once the vehicle's HEARTBEAT said it is not flying the formation."""
        h = self._heard.get(sysid)
        return h is None or h.participating

    def live_sysids(self, t: float) -> list[int]:
        return sorted(s for s in self._heard if self.live(s, t))

    def pose_at(self, sysid: int, t: float, out) -> None:
        """Dead-reckoned pose (x, y, z up, yaw) of ``sysid`` at time ``t`` into ``out`` (4,)."""
        h = self._heard[sysid]
        dt_p = max(t - h.t_pos, 0.0)
        dt_a = max(t - h.t_att, 0.0)
        out[0] = h.pos[0] + h.vel[0] * dt_p
        out[1] = h.pos[1] + h.vel[1] * dt_p
        out[2] = h.pos[2] + h.vel[2] * dt_p
        out[3] = wrap_pi(h.yaw + h.yaw_rate * dt_a)

    def refresh(self, t: float, watched) -> list[tuple[int, bool, float]]:
        """Freshness transitions since the last call among ``watched`` sysids.

        Returns ``(sysid, fresh_now, age_s)`` for every vehicle that went from fresh to
        silent (lost) or back (restored); being heard for the first time is no event.
        """
        events = []
        for s in watched:
            h = self._heard.get(s)
            if h is None:
                continue
            now = h.age(t) <= self.timeout_s
            if now != h.was_fresh:
                h.was_fresh = now
                if h.ever_fresh:
                    events.append((s, now, h.age(t)))
                h.ever_fresh = h.ever_fresh or now
        return events

    def clear(self) -> None:
        self._heard.clear()

    def __contains__(self, sysid: int) -> bool:
        return sysid in self._heard
