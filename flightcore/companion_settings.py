"""The scenario's ``[companion]`` table: how each vehicle's companion flies and talks.

Typed here, in the pure layer, because the batch engine flies the same settings as the
companion process (broadcast rate, slots, neighbour timeout, failover): one definition
for both. Unknown keys are refused by name when the scenario loads.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ConfigError


@dataclass(frozen=True)
class CompanionConfig:
    """``[companion]`` settings of a scenario.

    Attributes
    ----------
    autostart : arm and take off on the first state (no ground station needed).
    lockstep : the state stream is lockstep SITL: set bit 0 of HIL_ACTUATOR_CONTROLS.flags.
    broadcast_rate_hz : rate of the LOCAL_POSITION_NED + ATTITUDE radio broadcasts, Hz.
    heartbeat_rate_hz : HEARTBEAT rate on every link, Hz.
    target_rate_hz : POSITION_TARGET_LOCAL_NED rate on the radio, Hz.
    neighbour_timeout_s : a vehicle unheard this long (companion clock, s) leaves the consensus.
    yaw_stick_rate_radps : leader heading rate at full yaw stick (r = 1000), rad/s.
    stick_timeout_s : a yaw stick input older than this (companion clock, s) counts as centred.
    land_descent_rate_mps : descent rate of the altitude reference when landing, m/s.
    state_pair_window_ms : an ATTITUDE at most this much older than a LOCAL_POSITION_NED
        completes a state with it, ms (0: same time_boot_ms, as the SITL bridge sends them).
    health_rate_hz : rate of the NAMED_VALUE_INT drop counters on the radio, Hz.
    global_rate_hz : rate of GLOBAL_POSITION_INT (for ground-station maps) on the radio, Hz.
    battery_rate_hz : rate of SYS_STATUS (the battery the flight controller reports) on the radio, Hz.
    gcs_timeout_s : wall seconds without a ground-station HEARTBEAT (after one was heard)
        before the ground station counts as lost and the vehicle holds.
    gcs_loss_land_s : seconds of hold (companion clock) after a ground-station loss before
        the vehicle lands; 0: hold, never land.
    leader_failover : when the leader is lost, the lowest live sysid tracks the CM (false:
        the followers hold their positions).
    broadcast_slots : stagger the radio broadcasts by sysid (vehicle i of N starts (i-1)/N
        of a broadcast period late, its 1 Hz messages in other periods;
        companion/ratecontrol.py), as unsynchronised real radios are: in SITL the
        companions share one clock, and unstaggered they would all contend for the channel
        at the same instant (docs/radio.md); transparent-mode modems would also interleave
        their packets (docs/hardware.md). false: every vehicle broadcasts from its first state.
    slot_sync : phase-lock the broadcast slots to the lowest sysid heard on the radio
        (companion/ratecontrol.py, ``SlotSync``): vehicles that boot at different times
        keep their slots relative to one another; false (the default): each vehicle's slots
        stay relative to its own first state. The lock takes the reference's arrival time
        for its send time less ``slot_sync_latency_ms`` (docs/radio.md, Slot synchronisation).
    slot_sync_latency_ms : the radio's one-way latency of a broadcast's first frame, ms, that
        the slot lock subtracts from each arrival; -1 (the default): estimated from the radio
        link the companion was started with, 0 over UDP and, on a serial radio, two
        transparent-mode 802.15.4 modems at its baud (``companion.ratecontrol.modem_latency_ms``:
        ~32 ms for a signed state burst at 57600 baud). Set it where a modem differs (a
        measured figure).
    """

    autostart: bool = True
    lockstep: bool = True
    broadcast_rate_hz: float = 10.0
    heartbeat_rate_hz: float = 1.0
    target_rate_hz: float = 1.0
    neighbour_timeout_s: float = 1.0
    yaw_stick_rate_radps: float = 0.5
    stick_timeout_s: float = 1.0
    land_descent_rate_mps: float = 0.3
    state_pair_window_ms: int = 0
    health_rate_hz: float = 1.0
    global_rate_hz: float = 1.0
    battery_rate_hz: float = 1.0
    gcs_timeout_s: float = 5.0
    gcs_loss_land_s: float = 30.0
    leader_failover: bool = False
    broadcast_slots: bool = True
    slot_sync: bool = False
    slot_sync_latency_ms: float = -1.0

    def __post_init__(self):
        for name, lo, hi in (("broadcast_rate_hz", 0.1, 200.0), ("heartbeat_rate_hz", 0.1, 50.0),
                             ("target_rate_hz", 0.1, 50.0), ("neighbour_timeout_s", 0.01, 600.0),
                             ("stick_timeout_s", 0.01, 60.0), ("land_descent_rate_mps", 0.01, 10.0),
                             ("health_rate_hz", 0.01, 50.0), ("global_rate_hz", 0.01, 50.0),
                             ("battery_rate_hz", 0.01, 50.0),
                             ("gcs_timeout_s", 0.1, 3600.0),
                             ("gcs_loss_land_s", 0.0, 36000.0)):
            v = getattr(self, name)
            if not (lo <= v <= hi):
                raise ConfigError(f"companion.{name}={v!r} must be in [{lo:g}, {hi:g}]")
        if not (0 <= self.state_pair_window_ms <= 1000):
            raise ConfigError(f"companion.state_pair_window_ms={self.state_pair_window_ms!r} must be in 0..1000")
        if not (self.slot_sync_latency_ms == -1.0 or 0.0 <= self.slot_sync_latency_ms <= 1000.0):
            raise ConfigError(f"companion.slot_sync_latency_ms={self.slot_sync_latency_ms!r} must be -1 (estimated "
                              "from the radio link) or in [0, 1000]")
        if not (0.0 <= self.yaw_stick_rate_radps <= 10.0):
            raise ConfigError(f"companion.yaw_stick_rate_radps={self.yaw_stick_rate_radps!r} must be in [0, 10]")


# name -> extra offset, broadcast periods; a whole number sends with the vehicle's own state
# burst ("cfg": CFG_VER at 1 P, CFG_ID with the burst after it, companion/vehicle.py; "batt": SYS_STATUS)
SLOTTED = {"bcast": 0.0, "hb": 0.0, "cfg": 1.0, "target": 3.0, "batt": 5.0, "health": 6.5, "global": 8.0}
CONFIG_REPORT_HZ = 1.0  # NAMED_VALUE_INT CFG_VER + CFG_ID, the fleet configuration id (companion/agreement.py)


def slot_offset_ms(name: str, sysid, n: int, bcast_period_ms: int):
    """Delay of the first ``name`` broadcast of vehicle ``sysid`` of ``n``, ms (0: not slotted).
    ``sysid`` an int (an int back), or an integer array (an int64 array back, the same values:
    the same float operations, and ``np.rint`` rounds half to even as ``round`` does)."""
    if name not in SLOTTED or n < 1:
        return 0 * sysid
    frac = ((sysid - 1) % n) / n + SLOTTED[name]
    if isinstance(frac, np.ndarray):
        return np.rint(frac * bcast_period_ms).astype(np.int64)
    return int(round(frac * bcast_period_ms))
