"""Last-heard states of the other vehicles, from their radio broadcasts.

Each vehicle broadcasts LOCAL_POSITION_NED + ATTITUDE (docs/protocol.md). The table keeps
the latest of each per sysid, stamped with the receive time on *this* vehicle's clock
(the companion clock, seconds), converted to the paper frame (z up), in the array layout
of :mod:`flightcore.step` (one row per vehicle of the fleet, row ``sysid - 1``), so the
per-vehicle law step reads it as it is. A vehicle is

* **fresh** while both its position and attitude are younger than the timeout;
* **participating** unless its last HEARTBEAT says it is disarmed or not flying the
  formation (custom_mode other than FLYING): a landing or parked vehicle must not pull
  the others' altitude or CM estimate; nor while the fleet agreement
  (:mod:`companion.agreement`) keeps it out, flying another formation configuration;
* **live** when fresh and participating: only live vehicles enter the consensus sum and
  the leader's CM estimate.

Poses are dead-reckoned to the query time: ``p + v * age`` and ``yaw + yaw_rate * age``.

Frames are stamped with the time of the last completed step (lockstep order). After a gap
in the state stream longer than the timeout during which the process itself was not run
(:meth:`NeighbourTable.restamp`), what it read since is stamped with the step that ends
the gap instead: it waited in the socket.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flightcore import frames, step


@dataclass(frozen=True)
class Heard:
    """A read-only view of what is known of one vehicle (times: companion clock, s; None: never)."""

    sysid: int
    pos: tuple[float, float, float]
    vel: tuple[float, float, float]
    t_pos: float | None
    yaw: float
    yaw_rate: float
    t_att: float | None
    participating: bool
    ever_fresh: bool


def _time(v: float) -> float | None:
    return None if math.isnan(v) else float(v)


class NeighbourTable:
    """Latest broadcast state per sysid (1..``n``) with freshness, participation and dead
    reckoning. ``ids`` / ``table`` are the :mod:`flightcore.step` arrays."""

    def __init__(self, own_sysid: int, timeout_s: float, n: int):
        self.own_sysid = own_sysid
        self.timeout_s = float(timeout_s)
        self.resize(n)

    def resize(self, n: int) -> None:
        """A fleet of ``n`` vehicles; what was heard of sysids 1..n is kept."""
        old = getattr(self, "table", None)
        self.n = int(n)
        self.ids = np.arange(self.n, dtype=np.int64)
        self.table = step.new_table(self.n)
        old_fresh = getattr(self, "_was_fresh", None)
        self._was_fresh = np.zeros(self.n, dtype=bool)
        self._events = np.zeros(self.n, dtype=np.int64)  # refresh's scratch
        if old_fresh is not None:  # a new Setup of the same fleet: no "restored" events
            self._was_fresh[:min(self.n, old_fresh.shape[0])] = old_fresh[:self.n]
        old_flying, old_agreed = getattr(self, "_flying", None), getattr(self, "_agreed", None)
        self._flying = np.ones(self.n, dtype=bool)  # the last HEARTBEAT said FLYING (or none yet)
        self._agreed = np.ones(self.n, dtype=bool)  # not kept out by the fleet agreement
        if old_flying is not None and old_agreed is not None:  # set together, by an earlier resize
            k = min(self.n, old_flying.shape[0])
            self._flying[:k], self._agreed[:k] = old_flying[:k], old_agreed[:k]
        if old is not None:
            k = min(self.n, old.shape[0])
            self.table[:k] = old[:k]

    def _row(self, sysid: int) -> np.ndarray | None:
        return self.table[sysid - 1] if 1 <= sysid <= self.n else None

    # -- updates (values already checked finite by the caller)
    def on_position(self, sysid: int, x: float, y: float, z_ned: float, vx: float, vy: float,
                    vz_ned: float, t: float) -> None:
        """LOCAL_POSITION_NED heard at companion time ``t`` (s)."""
        r = self._row(sysid)
        if r is None:
            return
        r[step.NB_X], r[step.NB_Y], r[step.NB_Z] = frames.position_ned_to_paper(x, y, z_ned)
        r[step.NB_VX], r[step.NB_VY], r[step.NB_VZ] = frames.velocity_ned_to_paper(vx, vy, vz_ned)
        r[step.NB_TPOS] = t

    def on_attitude(self, sysid: int, yaw: float, yaw_rate: float, t: float) -> None:
        """ATTITUDE heard at companion time ``t`` (s)."""
        r = self._row(sysid)
        if r is None:
            return
        r[step.NB_YAW] = yaw
        r[step.NB_YAWRATE] = yaw_rate
        r[step.NB_TATT] = t

    def restamp(self, since: float, t: float) -> None:
        """What was heard since the step at ``since`` (stamped with that step's time) is
        stamped ``t``: after a gap in the states while this process was not scheduled (the
        caller knows) it waited in the socket, so a vehicle that was talking all along is not
        declared lost and restored a step later. A vehicle silent through the gap was heard
        of nothing since and is judged as always."""
        for col in (step.NB_TPOS, step.NB_TATT):
            heard = self.table[:, col] == since
            self.table[heard, col] = t

    def on_heartbeat(self, sysid: int, participating: bool) -> None:
        if self._row(sysid) is not None:
            self._flying[sysid - 1] = participating
            self._set_part(sysid)

    def set_agreed(self, sysid: int, agreed: bool) -> None:
        """Keep ``sysid`` out of the consensus (False) or let it back (True): the fleet
        agreement's verdict on its formation configuration."""
        if self._row(sysid) is not None and self._agreed[sysid - 1] != agreed:
            self._agreed[sysid - 1] = agreed
            self._set_part(sysid)

    def agreed(self, sysid: int) -> bool:
        return not (1 <= sysid <= self.n) or bool(self._agreed[sysid - 1])

    def _set_part(self, sysid: int) -> None:
        k = sysid - 1
        self.table[k, step.NB_PART] = 1.0 if (self._flying[k] and self._agreed[k]) else 0.0

    # -- queries
    def entry(self, sysid: int) -> Heard | None:
        """What is known of ``sysid`` (None if never heard)."""
        r = self._row(sysid)
        if r is None or sysid not in self:
            return None
        return Heard(sysid, (r[step.NB_X], r[step.NB_Y], r[step.NB_Z]), (r[step.NB_VX], r[step.NB_VY], r[step.NB_VZ]),
                     _time(r[step.NB_TPOS]), float(r[step.NB_YAW]), float(r[step.NB_YAWRATE]),
                     _time(r[step.NB_TATT]), r[step.NB_PART] > 0.5, r[step.NB_EVER] > 0.5)

    def fresh(self, sysid: int, t: float) -> bool:
        return 1 <= sysid <= self.n and bool(step.entry_fresh(self.table, sysid - 1, t, self.timeout_s))

    def live(self, sysid: int, t: float) -> bool:
        return 1 <= sysid <= self.n and bool(step.entry_live(self.table, sysid - 1, t, self.timeout_s))

    def participating(self, sysid: int) -> bool:
        """False once the vehicle's HEARTBEAT said it is not flying the formation."""
        r = self._row(sysid)
        return r is None or r[step.NB_PART] > 0.5

    def live_sysids(self, t: float) -> list[int]:
        return [s for s in range(1, self.n + 1) if s != self.own_sysid and self.live(s, t)]

    def pose_at(self, sysid: int, t: float, out) -> None:
        """Dead-reckoned pose (x, y, z up, yaw) of ``sysid`` at time ``t`` into ``out`` (4,)."""
        step.dead_reckon(self.table, sysid - 1, t, out)

    def refresh(self, t: float, watched) -> list[tuple[int, bool, float]]:
        """Freshness transitions since the last call among ``watched`` sysids.

        Returns ``(sysid, fresh_now, age_s)`` for every vehicle that went from fresh to
        silent (lost) or back (restored); being heard for the first time is no event.
        """
        return self.refresh_rows(t, self.watch_rows(watched))

    def refresh_rows(self, t: float, rows: np.ndarray) -> list[tuple[int, bool, float]]:
        """:meth:`refresh` over 0-based rows (an int64 array: :meth:`watch_rows`), which a
        caller that watches the same vehicles every step keeps."""
        n_ev = step.fresh_transitions(self.table, self._was_fresh, rows, t, self.timeout_s, self._events)
        events = []
        for e in self._events[:n_ev]:
            r = self.table[e]
            age = max(t - np.nan_to_num(r[step.NB_TPOS], nan=-math.inf),
                      t - np.nan_to_num(r[step.NB_TATT], nan=-math.inf), 0.0)
            events.append((int(e) + 1, bool(self._was_fresh[e]), float(age)))
        return events

    @staticmethod
    def watch_rows(sysids) -> np.ndarray:
        """Sysids -> the int64 array of 0-based rows :meth:`refresh` reads."""
        return np.fromiter((int(s) - 1 for s in sysids), dtype=np.int64)

    def clear(self) -> None:
        self.table = step.new_table(self.n)
        self._was_fresh[:] = False
        self._flying[:] = True
        for k in np.flatnonzero(~self._agreed):
            self.table[k, step.NB_PART] = 0.0

    def __contains__(self, sysid: int) -> bool:
        return 1 <= sysid <= self.n and bool(step.entry_heard(self.table, sysid - 1))
