"""The vehicle's battery as its flight controller reports it, and what the companion does about it.

:class:`BatteryWatch` keeps the last SYS_STATUS and BATTERY_STATUS of the autopilot link
(the SITL bridge sends both at 1 Hz; docs/protocol.md), builds the SYS_STATUS the companion
relays on the radio and GCS links at ``companion.battery_rate_hz`` (its own broadcast slot),
and compares the remaining charge with the thresholds ``BATT_LOW_PCT`` / ``BATT_CRIT_PCT``
(``battery.low_pct`` / ``battery.critical_pct``) once per step:

* at or below low: STATUSTEXT WARNING ``battery low: 29% 11.0 V``, once;
* at or below critical: STATUSTEXT CRITICAL ``battery critical: 15% 10.5 V: landing``, once,
  and a FLYING vehicle lands (the companion calls ``FlightControl.begin_landing``); its
  HEARTBEAT then says LANDING and the others contract it out of the consensus as a vehicle
  that does not fly the formation (docs/companion.md, Faults). A take-off is refused while
  critical.

The level only rises: a pack's voltage recovers at rest, its charge does not. The remaining
percent is BATTERY_STATUS.battery_remaining (SYS_STATUS.battery_remaining when no
BATTERY_STATUS came); -1 (unknown) changes nothing. Pure: no clock, no link.
"""

from __future__ import annotations

from flightcore.battery import level
from mavio.link import mavlink2 as mav

Event = tuple[int, str]  # (MAV_SEVERITY, text)
LOW, CRITICAL = 1, 2
SENSOR_BATTERY = mav.MAV_SYS_STATUS_SENSOR_BATTERY
NO_ERROR_SENSORS = 0x7FFFFFFF  # every sensor's bit (bit 31 is EXTENSION_USED, not a sensor)


class BatteryWatch:
    """Vehicle ``sysid``'s battery as last reported by its flight controller."""

    def __init__(self, sysid: int):
        self.sysid = sysid
        self.heard = False  # a SYS_STATUS or BATTERY_STATUS came from the autopilot
        self.voltage_mv = 65535  # UINT16_MAX: unknown
        self.current_ca = -1  # -1: unknown
        self.remaining_pct = -1  # -1: unknown
        self.consumed_mah = -1
        self.charge_state = mav.MAV_BATTERY_CHARGE_STATE_UNDEFINED
        self.sensors = (0, 0, 0)  # present, enabled, health of the FC's SYS_STATUS
        self.level = 0  # 0 ok, LOW, CRITICAL: what was announced
        self._from_battery_status = False

    @property
    def critical(self) -> bool:
        return self.level >= CRITICAL

    @property
    def voltage_v(self) -> float | None:
        return None if self.voltage_mv >= 65535 else self.voltage_mv / 1000.0

    def on_sys_status(self, m) -> None:
        self.heard = True
        self.sensors = (int(m.onboard_control_sensors_present), int(m.onboard_control_sensors_enabled),
                        int(m.onboard_control_sensors_health))
        self.voltage_mv = int(m.voltage_battery)
        self.current_ca = int(m.current_battery)
        if not self._from_battery_status:
            self.remaining_pct = int(m.battery_remaining)

    def on_battery_status(self, m) -> None:
        if int(m.id) != 0:
            return  # the first battery only
        self.heard = True
        self._from_battery_status = True
        self.remaining_pct = int(m.battery_remaining)
        self.consumed_mah = int(m.current_consumed)
        self.charge_state = int(getattr(m, "charge_state", 0))

    def update(self, low_pct: float, critical_pct: float, flying: bool,
               airborne: bool | None = None) -> tuple[list[Event], bool]:
        """Once per step: the threshold events and whether the vehicle must land now (it is
        ``flying`` the formation; ``airborne``: flying or landing already, default ``flying``)."""
        if not self.heard or self.remaining_pct < 0:
            return [], False
        new = level(float(self.remaining_pct), low_pct, critical_pct)
        if new <= self.level:
            return [], False
        self.level = new
        v = self.voltage_v
        volts = "" if v is None else f" {v:.1f} V"
        if new == LOW:
            return [(mav.MAV_SEVERITY_WARNING, f"battery low: {self.remaining_pct}%{volts}")], False
        then = "landing" if (flying if airborne is None else airborne) else "take-off refused"
        return [(mav.MAV_SEVERITY_CRITICAL, f"battery critical: {self.remaining_pct}%{volts}: {then}")], flying

    def sys_status(self):
        """SYS_STATUS to relay on the radio: the FC's battery values and sensors; the battery
        healthy while the FC says so (or says nothing) and this vehicle has not declared it
        critical."""
        present, enabled, health = self.sensors
        fc_ok = not (present & SENSOR_BATTERY) or bool(health & SENSOR_BATTERY)
        present |= SENSOR_BATTERY
        enabled |= SENSOR_BATTERY
        health |= NO_ERROR_SENSORS & ~present  # a sensor not present has no error
        health = (health | SENSOR_BATTERY) if fc_ok and not self.critical else (health & ~SENSOR_BATTERY)
        return mav.MAVLink_sys_status_message(present, enabled, health, 0, self.voltage_mv, self.current_ca,
                                              self.remaining_pct, 0, 0, 0, 0, 0, 0, 0, 0, 0)
