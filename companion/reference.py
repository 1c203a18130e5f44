"""Who says where the formation goes: the schedule, the ground station, the yaw stick, the leader.

:class:`ReferenceState` owns every override of the scenario's reference schedule, so they
change in one place: the ground station's targets (SET_POSITION_TARGET_LOCAL_NED, a
take-off altitude, a hold on ground-station loss, a stand-in leader keeping the reference
it followed), the R/C yaw stick integrated into the heading, and, for followers, the
leader's broadcast target. Pure: times are the companion clock (s), passed in.
"""

from __future__ import annotations

from dataclasses import dataclass

from flightcore import frames

from .model import Reference


@dataclass
class ReferenceState:
    """Overrides of the reference (None: follow the schedule), the yaw stick, the leader's target.

    x, y : CM reference, m (NED = paper horizontally); alt : formation altitude, m up;
    yaw : leader heading, rad; stick : yaw stick in [-1, 1]; stick_t : companion time of
    the last stick input, s; leader_target : (sysid, NED x, y, z, yaw) of the last
    POSITION_TARGET_LOCAL_NED of the acting leader."""

    x: float | None = None
    y: float | None = None
    alt: float | None = None
    yaw: float | None = None
    stick: float = 0.0
    stick_t: float | None = None
    leader_target: tuple[int, float, float, float, float] | None = None

    def resolve(self, schedule: Reference, follow: int | None = None, leader_slot=None) -> Reference:
        """The reference now. ``follow``: the acting leader's sysid for a follower (its
        broadcast target, less its slot ``leader_slot`` (4,), wins), None for the leader."""
        lt = self.leader_target
        if follow is not None and lt is not None and lt[0] == follow:
            lx, ly, lz = frames.position_ned_to_paper(lt[1], lt[2], lt[3])
            s = leader_slot
            return Reference(lx - s[0], ly - s[1], lz - s[2], lt[4] - s[3])
        return Reference(schedule.x if self.x is None else self.x, schedule.y if self.y is None else self.y,
                         schedule.alt if self.alt is None else self.alt,
                         schedule.yaw if self.yaw is None else self.yaw)

    def hold(self, ref: Reference) -> None:
        """Hold ``ref``: the schedule no longer moves the formation."""
        self.x, self.y, self.alt, self.yaw = ref.x, ref.y, ref.alt, ref.yaw

    def set_target(self, current: Reference, x=None, y=None, alt=None, yaw=None) -> None:
        """A ground-station target; a horizontal one pins both axes (the other at ``current``)."""
        if x is not None or y is not None:
            self.x = float(x) if x is not None else current.x
            self.y = float(y) if y is not None else current.y
        if alt is not None:
            self.alt = float(alt)
        if yaw is not None:
            self.yaw = float(yaw)

    def set_alt(self, alt: float | None) -> None:
        """A take-off altitude, or None: the scenario's (or a new FORM_ALT) takes effect."""
        self.alt = None if alt is None else float(alt)

    def stick_input(self, r: float, t: float) -> None:
        """Yaw stick ``r`` in -1000..1000 at companion time ``t``."""
        self.stick = max(-1.0, min(1.0, r / 1000.0))
        self.stick_t = t

    def integrate_stick(self, t: float, dt: float, timeout_s: float, rate_radps: float,
                        schedule_yaw: float) -> None:
        """Turn the heading reference by the stick over ``dt``; a stick silent for
        ``timeout_s`` counts as centred."""
        if self.stick_t is None or self.stick == 0.0:
            return
        if t - self.stick_t > timeout_s:
            self.stick = 0.0
            return
        if self.yaw is None:
            self.yaw = schedule_yaw
        self.yaw += self.stick * rate_radps * dt

    def forget_stick(self) -> None:
        """The clock went back (an autopilot restart): the last stick time means nothing."""
        self.stick_t = None

    def leader_broadcast(self, sysid: int, x: float, y: float, z: float, yaw: float) -> None:
        """The acting leader's own target (NED), the formation reference for followers."""
        self.leader_target = (sysid, x, y, z, yaw)
