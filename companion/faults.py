"""Faults the companion flies through: ground station lost, leader lost, nobody heard.

:class:`FaultMonitor` owns the fault and mode state of one vehicle: the per-vehicle law
step's mode array (acting leader, hold and its anchor, first step; :mod:`flightcore.step`)
and the ground-station watch. Its methods return events as ``(severity, text)`` pairs,
which the companion sends as STATUSTEXT (docs/companion.md, Faults):

* **ground station lost** (:meth:`FaultMonitor.gcs_lost`, called by the runner on the wall
  clock once a GCS HEARTBEAT has been heard and then nothing for ``companion.gcs_timeout_s``):
  the vehicle holds its current reference; after ``companion.gcs_loss_land_s`` more
  (companion clock; 0: never) it lands (:meth:`FaultMonitor.gcs_land_due`). Nothing happens
  if no GCS was ever heard, so a run without a ground station flies its scenario.
  :meth:`FaultMonitor.gcs_restored` cancels a pending landing (the hold stays until the
  operator sends a new target); a landing that has begun continues to the ground.
* **a vehicle lost** (heard before and silent for ``NBR_TIMEOUT`` now, or never heard
  after the first ``NBR_TIMEOUT`` of flight) leaves the consensus and is *contracted* out
  of the graph: who listened to it listens to the vehicles it listened to, so the
  survivors keep a connected graph (a cyclic graph stays a cycle) instead of a vehicle left
  with an empty row pulling against the others.
* **leader lost** (a follower no longer hears the leader, after having heard it): the
  followers hold their positions; with ``companion.leader_failover`` the lowest live sysid
  takes over CM tracking (:attr:`FaultMonitor.acting_leader`) until the leader is heard
  again.
* **nobody heard** (no other vehicle live), after the first ``NBR_TIMEOUT`` of flight: hold
  position.

The decisions are :func:`flightcore.step.update_mode` and the contraction and hold anchor
:func:`flightcore.step.control_step`, the per-vehicle law step the batch engine flies too;
this module turns their changes into events. Holding a position adds ``gain * (p -
p_hold)`` (x, y, heading) to the consensus error, an anchor at the point where the hold
began; the altitude loop is absolute already.
"""

from __future__ import annotations

import numpy as np

from flightcore import step as fstep
from mavio.link import mavlink2 as mav

from .neighbours import NeighbourTable

Event = tuple[int, str]  # (MAV_SEVERITY, text)
SCHEDULE_MATCH_M = 1e-3  # a leader's reference this close to the schedule means "on schedule"


class FaultMonitor:
    """Fault and mode state of vehicle ``sysid`` in a fleet led by ``leader_sysid``."""

    def __init__(self, sysid: int, leader_sysid: int):
        self.sysid = sysid
        self.leader_sysid = leader_sysid
        self.mode = fstep.new_mode(leader_sysid - 1)
        self.gcs_heartbeats = 0  # GCS HEARTBEATs heard (the runner watches it on the wall clock)
        self.gcs_lost_t: float | None = None  # companion time the GCS was declared lost
        self.gcs_lost_flying = False  # whether it was airborne then
        self.gcs_landed = False

    # ------------------------------------------------------------ views of the mode
    @property
    def acting_leader(self) -> int:
        """Sysid tracking the CM: the leader, or its stand-in on failover."""
        return int(self.mode[fstep.MD_ACTING]) + 1

    @property
    def first_step_s(self) -> float | None:
        t = float(self.mode[fstep.MD_FIRST_T])
        return None if np.isnan(t) else t

    def hold_text(self, reason: int) -> str | None:
        """The words of a hold reason code (None: no hold)."""
        if reason == fstep.HOLD_ALONE:
            return "hears no one"
        if reason == fstep.HOLD_LEADER:
            return f"leader {self.leader_sysid} lost"
        return None

    @property
    def hold_reason(self) -> str | None:
        return self.hold_text(int(self.mode[fstep.MD_HOLD]))

    @property
    def hold_point(self) -> tuple[float, float, float] | None:
        """(x, y, yaw) anchor of the hold, paper frame (None: no hold)."""
        if int(self.mode[fstep.MD_HOLD]) == fstep.HOLD_NONE:
            return None
        x, y, yaw = (float(v) for v in self.mode[fstep.MD_HOLD_X:fstep.MD_HOLD_YAW + 1])
        return x, y, yaw

    @property
    def cm_vehicles(self) -> int:
        return int(self.mode[fstep.MD_NCM])

    # ------------------------------------------------------------ changes
    def reinstall(self, leader_sysid: int) -> None:
        """A new Setup: the acting leader is the (new) leader; the flight's clock and hold stay."""
        old = self.mode
        self.leader_sysid = leader_sysid
        self.mode = fstep.new_mode(leader_sysid - 1)
        self.mode[fstep.MD_HOLD:] = old[fstep.MD_HOLD:]

    def reset(self) -> None:
        """The autopilot clock went back: as at start."""
        self.mode[:] = fstep.new_mode(self.leader_sysid - 1)

    def update(self, t: float, state: np.ndarray, neighbours: NeighbourTable,
               fp: np.ndarray) -> tuple[list[Event], int | None]:
        """Once per control step, after the neighbour events: the acting leader and the hold
        (:func:`flightcore.step.update_mode`). Returns the events and, when this vehicle
        just took over CM tracking, the sysid it took over from (else None)."""
        mode = self.mode
        old_acting, old_hold = self.acting_leader, int(mode[fstep.MD_HOLD])
        fstep.update_mode(self.sysid - 1, t, state, neighbours.ids, neighbours.table, 0, neighbours.n, mode, fp)
        out: list[Event] = []
        took_over = None
        acting = self.acting_leader
        if acting != old_acting:
            if acting == self.leader_sysid:
                out.append((mav.MAV_SEVERITY_NOTICE, f"leader {acting} back: CM tracking by {acting}"))
            else:
                if acting == self.sysid:
                    took_over = old_acting
                out.append((mav.MAV_SEVERITY_WARNING,
                            f"leader {old_acting} lost: vehicle {acting} takes over CM tracking"))
        hold = int(mode[fstep.MD_HOLD])
        if hold != old_hold:
            if hold == fstep.HOLD_NONE:
                out.append((mav.MAV_SEVERITY_NOTICE, f"{self.hold_text(old_hold)} no more: formation resumed"))
            else:
                out.append((mav.MAV_SEVERITY_WARNING, f"{self.hold_text(hold)}: holding position"))
        return out, took_over

    # ------------------------------------------------------------ ground station
    def gcs_lost(self, silent_s: float, clock_s: float | None, land_s: float, flying: bool = True) -> list[Event]:
        """No GCS HEARTBEAT for ``silent_s`` wall seconds (after one): the caller holds the
        reference when this returns events. On the ground (``flying`` False) there is
        nothing to hold or land: the notice says so (a take-off later still lands after
        ``land_s`` of the loss, :meth:`gcs_land_due`)."""
        if self.gcs_lost_t is not None:
            return []
        self.gcs_lost_t = clock_s if clock_s is not None else 0.0
        self.gcs_lost_flying = flying
        if not flying:
            return [(mav.MAV_SEVERITY_WARNING, f"ground station lost ({silent_s:.1f} s): on the ground")]
        then = f"landing in {land_s:g} s" if land_s > 0 else "no landing (gcs_loss_land_s = 0)"
        return [(mav.MAV_SEVERITY_CRITICAL, f"ground station lost ({silent_s:.1f} s): holding, {then}")]

    def gcs_restored(self, landing: bool = False) -> list[Event]:
        """A GCS HEARTBEAT after the loss. A landing not begun yet is cancelled (the hold
        stays); one that has begun (``landing``: the vehicle is LANDING) goes on to the
        ground: the text says which."""
        if self.gcs_lost_t is None:
            return []
        self.gcs_lost_t = None
        began, self.gcs_landed = self.gcs_landed, False  # a later loss lands again
        if began and landing:
            return [(mav.MAV_SEVERITY_NOTICE, "ground station back: landing continues")]
        if began or not self.gcs_lost_flying:
            return [(mav.MAV_SEVERITY_NOTICE, "ground station back")]
        return [(mav.MAV_SEVERITY_NOTICE, "ground station back: holding until commanded, landing cancelled")]

    def gcs_land_due(self, t: float, land_s: float, flying: bool) -> list[Event]:
        """The landing after ``land_s`` of ground-station loss; events when it is due now
        (the caller lands)."""
        if self.gcs_lost_t is None or land_s <= 0 or not flying or self.gcs_landed:
            return []
        if t - self.gcs_lost_t < land_s:
            return []
        self.gcs_landed = True
        return [(mav.MAV_SEVERITY_CRITICAL, f"ground station lost {land_s:g} s: landing")]
