"""The vehicle's flight state (HEARTBEAT.custom_mode) and its landing.

:class:`FlightControl` owns the state (DISARMED, ARMED, FLYING, LANDING; docs/companion.md)
and the landing's altitude ramp; ground-station commands and faults ask it for changes,
the companion reads whether a change is to be announced. Pure: no clock, no link.
"""

from __future__ import annotations

import logging
from typing import Callable

from .model import FlightState

log = logging.getLogger("companion")

LAND_FLOOR_M = -0.3  # the landing altitude reference ramps down to this (below the ground)
ON_GROUND_ALT_M = 0.05
ON_GROUND_SPEED_MPS = 0.1


class FlightControl:
    """Flight state of vehicle ``sysid`` (FLYING from the start with ``autostart``)."""

    def __init__(self, sysid: int, autostart: bool, on_take_off: Callable[[], None] | None = None):
        self.sysid = sysid
        self.on_take_off = on_take_off  # called when the vehicle leaves the ground (DISARMED/ARMED -> FLYING)
        self.state = FlightState.FLYING if autostart else FlightState.DISARMED
        self.land_alt = 0.0  # the landing altitude reference, m up
        self.changed = False  # a change the next HEARTBEAT should announce
        self.landed = False  # touched down and disarmed at the last step

    @property
    def armed(self) -> bool:
        return self.state != FlightState.DISARMED

    @property
    def airborne(self) -> bool:
        """FLYING or LANDING (what the control law flies)."""
        return self.state in (FlightState.FLYING, FlightState.LANDING)

    def set(self, new: FlightState) -> None:
        if new != self.state:
            log.info("vehicle %d: %s -> %s", self.sysid, self.state.name, new.name)
            took_off = new == FlightState.FLYING and not self.airborne
            self.state = new
            if took_off and self.on_take_off is not None:
                self.on_take_off()
            self.changed = True

    def begin_landing(self, from_alt_m: float) -> None:
        """Land from ``from_alt_m`` (the lower of the target and the current altitude)."""
        self.land_alt = from_alt_m
        self.set(FlightState.LANDING)

    def landing_reference(self, dt: float, descent_mps: float) -> float:
        """The landing's altitude reference after ``dt`` more seconds of descent, m."""
        self.land_alt = max(LAND_FLOOR_M, self.land_alt - descent_mps * dt)
        return self.land_alt

    def touched_down(self, z_m: float, vz_mps: float) -> bool:
        """A landing vehicle at rest on the ground disarms; True if it just did."""
        if (self.state == FlightState.LANDING and self.land_alt <= 0.0 and z_m < ON_GROUND_ALT_M
                and abs(vz_mps) < ON_GROUND_SPEED_MPS):
            self.set(FlightState.DISARMED)
            self.landed = True
            return True
        return False
