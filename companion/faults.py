"""Faults the companion flies through: ground station lost, leader lost, nobody heard.

Functions over a :class:`~companion.vehicle.Companion` (like :mod:`companion.ground`); each
returns the STATUSTEXT events to send (docs/companion.md, Faults):

* **ground station lost** (:func:`gcs_lost`, called by the runner on the wall clock once a
  GCS HEARTBEAT has been heard and then nothing for ``companion.gcs_timeout_s``): the
  vehicle holds its current reference; after ``companion.gcs_loss_land_s`` more (companion
  clock; 0: never) it lands. Nothing happens if no GCS was ever heard, so a run without a
  ground station flies its scenario. :func:`gcs_restored` cancels a pending landing (the
  hold stays until the operator sends a new target).
* **a vehicle lost** (heard before, silent for ``NBR_TIMEOUT`` now) leaves the consensus and
  is *contracted* out of the graph: who listened to it listens to the vehicles it listened
  to (:func:`consensus_row`), so the survivors keep a connected graph (a cyclic graph stays
  a cycle) instead of a vehicle left with an empty row pulling against the others.
* **leader lost** (a follower no longer hears the leader, after having heard it): the
  followers hold their positions; with ``companion.leader_failover`` the lowest live sysid
  takes over CM tracking (:attr:`Companion.acting_leader`) until the leader is heard again.
* **nobody heard** (no other vehicle live), after the first ``NBR_TIMEOUT`` of flight: hold
  position.

Holding a position adds ``gain * (p - p_hold)`` (x, y, heading) to the consensus error, an
anchor at the point where the hold began; the altitude loop is absolute already.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from flightcore import law
from mavio.link import mavlink2 as mav

from .model import FlightState, Outgoing

if TYPE_CHECKING:  # pragma: no cover
    from .vehicle import Companion

SCHEDULE_MATCH_M = 1e-3  # a leader target this close to the schedule means "on schedule"


# ------------------------------------------------------------------ ground station

def gcs_lost(c: "Companion", silent_s: float) -> list[Outgoing]:
    """The runner heard no GCS HEARTBEAT for ``silent_s`` wall seconds (after hearing one)."""
    if c.gcs_lost_t is not None:
        return []
    c.gcs_lost_t = c.clock_s if c.clock_s is not None else 0.0
    ref = c.reference()
    c.ovr_x, c.ovr_y, c.ovr_alt, c.ovr_yaw = ref.x, ref.y, ref.alt, ref.yaw
    land = c.config.gcs_loss_land_s
    then = f"landing in {land:g} s" if land > 0 else "no landing (gcs_loss_land_s = 0)"
    return c.status(mav.MAV_SEVERITY_CRITICAL, f"ground station lost ({silent_s:.1f} s): holding, {then}")


def gcs_restored(c: "Companion") -> list[Outgoing]:
    if c.gcs_lost_t is None:
        return []
    c.gcs_lost_t = None
    return c.status(mav.MAV_SEVERITY_NOTICE, "ground station back: holding, landing cancelled")


def _gcs_land_due(c: "Companion", t: float) -> list[Outgoing]:
    land = c.config.gcs_loss_land_s
    if c.gcs_lost_t is None or land <= 0 or c.flight != FlightState.FLYING or c.gcs_landed:
        return []
    if t - c.gcs_lost_t < land:
        return []
    c.gcs_landed = True
    talt = c.own_target()[2]
    c.land_alt = min(talt, float(c.state[2]))
    c.set_flight(FlightState.LANDING)
    return c.status(mav.MAV_SEVERITY_CRITICAL, f"ground station lost {land:g} s: landing")


# ------------------------------------------------------------------ leader and neighbours

def _leader_lost(c: "Companion", t: float) -> bool:
    """The configured leader was heard and is not live any more (never heard: not lost)."""
    lead = c.leader_sysid
    if lead == c.sysid:
        return False
    h = c.neighbours.entry(lead)
    return h is not None and h.ever_fresh and not c.neighbours.live(lead, t)


def _choose_acting_leader(c: "Companion", t: float) -> int:
    if not (c.config.leader_failover and _leader_lost(c, t)):
        return c.leader_sysid
    live = [s for s in range(1, c.mission.n + 1)
            if s != c.leader_sysid and (s == c.sysid or c.neighbours.live(s, t))]
    return min(live)


def _take_over(c: "Companion") -> None:
    """A new acting leader keeps the reference it was following; if that is the schedule it
    follows the schedule on, otherwise it holds that reference."""
    ref = c.reference()
    sch = c.schedule_at(c.clock_s or 0.0)
    if max(abs(ref.x - sch.x), abs(ref.y - sch.y), abs(ref.alt - sch.alt)) > SCHEDULE_MATCH_M:
        c.ovr_x, c.ovr_y, c.ovr_alt, c.ovr_yaw = ref.x, ref.y, ref.alt, ref.yaw


def _lost(c: "Companion", j: int, t: float) -> bool:
    """0-based vehicle ``j`` was heard and is not live now (never heard: not lost)."""
    h = c.neighbours.entry(j + 1)
    heard = h is not None and (h.t_pos is not None or h.t_att is not None)
    return heard and not c.neighbours.live(j + 1, t)


def consensus_row(c: "Companion", t: float) -> list[int]:
    """The 0-based vehicles this one's consensus sums over at time ``t``: its row of the
    graph with every lost vehicle replaced by that vehicle's own row (repeatedly, never
    this vehicle itself): node contraction of the graph over the survivors."""
    graph = c.mission.graph
    row, seen = set(c.hears), set()
    todo = [j for j in row if _lost(c, j, t)]
    while todo:
        j = todo.pop()
        if j in seen:
            continue
        seen.add(j)
        row.discard(j)
        for k in graph.neighbours(j):
            if k != c.index and k not in row and k not in seen:
                row.add(k)
                if _lost(c, k, t):
                    todo.append(k)
    return sorted(row - seen)


def _alone(c: "Companion", t: float) -> bool:
    """No other vehicle of the fleet is live."""
    others = [s for s in range(1, c.mission.n + 1) if s != c.sysid]
    return bool(others) and not any(c.neighbours.live(s, t) for s in others)


def step(c: "Companion", t: float) -> list[Outgoing]:
    """Once per control step, after the neighbour events: leader choice, holds, GCS landing."""
    out: list[Outgoing] = []
    acting = _choose_acting_leader(c, t)
    if acting != c.acting_leader:
        old = c.acting_leader
        if acting == c.leader_sysid:
            out += c.status(mav.MAV_SEVERITY_NOTICE, f"leader {acting} back: CM tracking by {acting}")
        else:
            if acting == c.sysid:
                _take_over(c)
            out += c.status(mav.MAV_SEVERITY_WARNING,
                            f"leader {old} lost: vehicle {acting} takes over CM tracking")
        c.acting_leader = acting
    c.row = consensus_row(c, t)
    reason = None
    if t - (c.first_step_s if c.first_step_s is not None else t) > c.config.neighbour_timeout_s:
        if _alone(c, t):
            reason = "hears no one"
        elif not c.is_leader and _leader_lost(c, t) and acting == c.leader_sysid:
            reason = f"leader {c.leader_sysid} lost"
    if reason != c.hold_reason:
        if reason is None:
            c.hold_point = None
            out += c.status(mav.MAV_SEVERITY_NOTICE, f"{c.hold_reason} no more: formation resumed")
        else:
            s = c.state
            c.hold_point = (float(s[law.X]), float(s[law.Y]), float(s[law.YAW]))
            out += c.status(mav.MAV_SEVERITY_WARNING, f"{reason}: holding position")
        c.hold_reason = reason
    out += _gcs_land_due(c, t)
    return out


def add_hold(c: "Companion", own, err) -> bool:
    """Add the hold anchor to the consensus error ``err`` (4,) at pose ``own``; True if held."""
    hp = c.hold_point
    if hp is None:
        return False
    g = c.mission.law.consensus_gain
    err[0] += g * (own[0] - hp[0])
    err[1] += g * (own[1] - hp[1])
    err[3] += g * law.wrap_pi(own[3] - hp[2])
    return True
