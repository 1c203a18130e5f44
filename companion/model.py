"""Small value types shared by the companion's modules: ports, flight states, outputs."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any


class Port(enum.IntEnum):
    """Where a message came from / goes to."""

    AUTOPILOT = 0
    RADIO = 1
    GCS = 2


GROUND_PORTS = (Port.RADIO, Port.GCS)


class FlightState(enum.IntEnum):
    """Flight state, also sent as HEARTBEAT.custom_mode (docs/companion.md)."""

    DISARMED = 0
    ARMED = 1  # on the ground, motors idle (thrust 0)
    FLYING = 2  # flying the formation
    LANDING = 3


@dataclass(frozen=True)
class Outgoing:
    """A message to send on ``port``."""

    port: Port
    msg: Any


@dataclass(frozen=True)
class Reference:
    """Formation reference: CM (x, y) m (NED = paper horizontally), altitude m (up), heading rad."""

    x: float
    y: float
    alt: float
    yaw: float


@dataclass
class Counters:
    """What the companion dropped or ignored, for logs and tests."""

    steps: int = 0
    nan_dropped: int = 0  # states, neighbour states or commands with NaN/inf in a used field
    fence_refused: int = 0  # CM references refused: they would take the formation out of the geofence
    unpaired_states: int = 0  # LOCAL_POSITION_NED without the ATTITUDE of the same time
    ignored: int = 0  # messages not for this vehicle or of no interest
    params_refused: int = 0
    commands: int = 0
    clock_resets: int = 0
    out_of_range: int = 0  # finite values outside what a vehicle can do (positions, speeds, targets)
    status_suppressed: int = 0  # refusal STATUSTEXTs held back by the one-a-second limit (status_limited)


@dataclass
class LinkHealth:
    """Frames the companion's links dropped, over every link (the runner fills it in).

    sig_drop : unsigned, badly signed, replayed or future-stamped frames;
    bad_frames : malformed frames (bad CRC, prefix, length, flags, unknown id, truncated);
    by_reason : NAMED_VALUE_INT name -> count for the per-reason signing counters."""

    sig_drop: int = 0
    bad_frames: int = 0
    by_reason: dict = field(default_factory=dict)
