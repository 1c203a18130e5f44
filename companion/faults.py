"""Faults the companion flies through: ground station lost, leader lost, nobody heard.

Functions over a :class:`~companion.vehicle.Companion` (like :mod:`companion.ground`); each
returns the STATUSTEXT events to send (docs/companion.md, Faults):

* **ground station lost** (:func:`gcs_lost`, called by the runner on the wall clock once a
  GCS HEARTBEAT has been heard and then nothing for ``companion.gcs_timeout_s``): the
  vehicle holds its current reference; after ``companion.gcs_loss_land_s`` more (companion
  clock; 0: never) it lands. Nothing happens if no GCS was ever heard, so a run without a
  ground station flies its scenario. :func:`gcs_restored` cancels a pending landing (the
  hold stays until the operator sends a new target).
* **a vehicle lost** (heard before and silent for ``NBR_TIMEOUT`` now, or never heard
  after the first ``NBR_TIMEOUT`` of flight) leaves the consensus and is *contracted* out
  of the graph: who listened to it listens to the vehicles it listened to, so the
  survivors keep a connected graph (a cyclic graph stays a cycle) instead of a vehicle left
  with an empty row pulling against the others.
* **leader lost** (a follower no longer hears the leader, after having heard it): the
  followers hold their positions; with ``companion.leader_failover`` the lowest live sysid
  takes over CM tracking (:attr:`Companion.acting_leader`) until the leader is heard again.
* **nobody heard** (no other vehicle live), after the first ``NBR_TIMEOUT`` of flight: hold
  position.

The decisions are :func:`flightcore.step.update_mode` and the contraction and hold anchor
:func:`flightcore.step.control_step`, the per-vehicle law step the batch engine flies too;
this module turns their changes into events. Holding a position adds ``gain * (p -
p_hold)`` (x, y, heading) to the consensus error, an anchor at the point where the hold
began; the altitude loop is absolute already.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from flightcore import step as fstep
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

def hold_text(c: "Companion", reason: int) -> str | None:
    """The words of a hold reason code of :mod:`flightcore.step` (None: no hold)."""
    if reason == fstep.HOLD_ALONE:
        return "hears no one"
    if reason == fstep.HOLD_LEADER:
        return f"leader {c.leader_sysid} lost"
    return None


def _take_over(c: "Companion") -> None:
    """A new acting leader keeps the reference it was following; if that is the schedule it
    follows the schedule on, otherwise it holds that reference."""
    ref = c.reference()
    sch = c.schedule_at(c.clock_s or 0.0)
    if max(abs(ref.x - sch.x), abs(ref.y - sch.y), abs(ref.alt - sch.alt)) > SCHEDULE_MATCH_M:
        c.ovr_x, c.ovr_y, c.ovr_alt, c.ovr_yaw = ref.x, ref.y, ref.alt, ref.yaw


def step(c: "Companion", t: float) -> list[Outgoing]:
    """Once per control step, after the neighbour events: the acting leader and the hold
    (:func:`flightcore.step.update_mode`, the batch engine's too), their STATUSTEXTs, and
    the ground-station landing."""
    out: list[Outgoing] = []
    mode = c.mode
    old_acting, old_hold = c.acting_leader, int(mode[fstep.MD_HOLD])
    nb = c.neighbours
    fstep.update_mode(c.index, t, c.state, nb.ids, nb.table, 0, nb.n, mode, c._fp)
    acting = c.acting_leader
    if acting != old_acting:
        if acting == c.leader_sysid:
            out += c.status(mav.MAV_SEVERITY_NOTICE, f"leader {acting} back: CM tracking by {acting}")
        else:
            if acting == c.sysid:
                mode[fstep.MD_ACTING] = old_acting - 1  # decide on the reference followed so far
                _take_over(c)
                mode[fstep.MD_ACTING] = acting - 1
            out += c.status(mav.MAV_SEVERITY_WARNING,
                            f"leader {old_acting} lost: vehicle {acting} takes over CM tracking")
    hold = int(mode[fstep.MD_HOLD])
    if hold != old_hold:
        if hold == fstep.HOLD_NONE:
            out += c.status(mav.MAV_SEVERITY_NOTICE, f"{hold_text(c, old_hold)} no more: formation resumed")
        else:
            out += c.status(mav.MAV_SEVERITY_WARNING, f"{hold_text(c, hold)}: holding position")
    out += _gcs_land_due(c, t)
    return out
