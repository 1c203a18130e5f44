"""The narrow view of a companion that its message handlers get (:class:`Vehicle`).

``companion/ground.py`` and ``companion/gcs_protocol.py`` handle radio and ground-station
messages for a :class:`companion.vehicle.Companion`, but see only what this protocol lists:
the states the companion owns (each with its own methods) and a few queries. Nothing else
of the companion is read or written, and neither module imports it.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from flightcore.geodesy import Origin

from .agreement import FleetAgreement
from .battery import BatteryWatch
from .config import Setup
from .duplicates import DuplicateWatch
from .faults import FaultMonitor
from .flight import FlightControl
from .model import Counters, Outgoing, Reference
from .neighbours import NeighbourTable
from .params import ParamStream
from .ratecontrol import BroadcastSchedule
from .reference import ReferenceState


class Vehicle(Protocol):
    """What the handlers here use of a companion (``companion.vehicle.Companion``): its
    owned states and a few queries; nothing else of it is read or written."""

    sysid: int
    counters: Counters
    neighbours: NeighbourTable
    ref: ReferenceState
    flight: FlightControl
    faults: FaultMonitor
    agreement: FleetAgreement
    battery: BatteryWatch  # the FC's battery and the thresholds' state
    duplicates: DuplicateWatch
    setup: Setup
    param_stream: ParamStream
    schedule: BroadcastSchedule  # its broadcast slots (the slot sync hears other vehicles' broadcasts)
    leader_sysid: int
    origin: Origin  # for maps
    home: np.ndarray  # where the vehicle started, paper frame, m

    @property
    def clock_s(self) -> float | None: ...
    @property
    def state(self) -> np.ndarray: ...
    @property
    def is_leader(self) -> bool: ...
    @property
    def acting_leader(self) -> int: ...
    def reference(self) -> Reference: ...
    def own_target(self) -> tuple[float, float, float, float]: ...
    def install(self, setup: Setup) -> None: ...
    def status(self, severity: int, text: str) -> list[Outgoing]: ...
    def status_limited(self, reason: str, severity: int, text: str) -> list[Outgoing]: ...
    def count_implausible(self, values) -> None: ...
    def target_messages(self) -> list[Outgoing]: ...
    def heartbeats(self) -> list[Outgoing]: ...
    def heartbeat_message(self, vehicle_side: bool = True): ...
