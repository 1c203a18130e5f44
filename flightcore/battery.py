"""The vehicle's battery: a LiPo pack drained by the thrust the vehicle flies (pure, numpy).

``[battery]`` of a scenario (:class:`BatteryConfig`, docs/scenarios.md) describes one pack
per vehicle; :class:`BatteryState` holds the fleet's packs as arrays (N,) and
:meth:`BatteryState.drain` advances them by one control period from the thrust each vehicle
flew over it. The SITL bridge drives it (``sim_bridge/fleet.py``) and reports it as the
flight controller's SYS_STATUS and BATTERY_STATUS (docs/protocol.md).

The model, for a ~0.5 kg quadrotor on a 3S pack:

* **current** ``I = idle_current_a + hover_current_a * T^1.5``, T the collective thrust in
  units of the vehicle's weight (1 = hover), clipped at 0 below. Momentum theory gives the
  rotors' induced power as ``P ~ T^1.5 / sqrt(2 rho A)``; at a nearly constant pack voltage
  the motors' current follows the same power law. ``idle_current_a`` is what flows with the
  motors stopped (flight controller, companion computer, radio). The defaults, 0.6 A +
  5.0 A at hover, are 62 W at hover from 11.1 V: about 125 W/kg, what 5-inch 0.5 kg
  quadrotors measure;
* **charge** by coulomb counting: ``consumed_mah += I dt / 3.6``; remaining percent
  ``initial - 100 consumed / capacity`` (not below 0);
* **voltage** ``V = cells * (cell_empty_v + (cell_full_v - cell_empty_v) * soc) - R I``: a
  linear open-circuit curve over the state of charge ``soc`` (the remaining fraction) with
  the sag of the pack's internal resistance R under load.

With the defaults (1500 mAh) a hovering vehicle draws 5.6 A: 16.1 min from full to empty,
13.7 min to the default critical threshold (15 %) (tests/test_battery.py measures it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import ConfigError

MAH_PER_AS = 1.0 / 3.6  # 1 A for 1 s is 1/3.6 mAh


@dataclass(frozen=True)
class BatteryConfig:
    """``[battery]``: one pack per vehicle (see the module docstring for the model).

    capacity_mah : pack capacity, mAh.
    cells : cells in series (3S: 3).
    cell_full_v, cell_empty_v : open-circuit cell voltage at 100 % and 0 % remaining, V.
    internal_resistance_ohm : the pack's internal resistance (voltage sag under load), ohm.
    idle_current_a : current with the motors stopped (electronics), A.
    hover_current_a : motor current at a thrust of one weight (hover), A; it grows as T^1.5.
    initial_pct : charge at the start, percent of the capacity.
    vehicle_initial_pct : per-vehicle charge at the start, in sysid order (vehicle 1 first);
        vehicles beyond the list start at ``initial_pct``.
    low_pct : the companion's low threshold (parameter BATT_LOW_PCT): STATUSTEXT WARNING once.
    critical_pct : the critical threshold (BATT_CRIT_PCT): STATUSTEXT CRITICAL and the
        vehicle lands; the flight controller's BATTERY_STATUS.charge_state uses both too.
    """

    capacity_mah: float = 1500.0
    cells: int = 3
    cell_full_v: float = 4.2
    cell_empty_v: float = 3.3
    internal_resistance_ohm: float = 0.05
    idle_current_a: float = 0.6
    hover_current_a: float = 5.0
    initial_pct: float = 100.0
    vehicle_initial_pct: tuple[float, ...] = ()
    low_pct: float = 30.0
    critical_pct: float = 15.0

    def __post_init__(self):
        if not self.capacity_mah > 0:
            raise ConfigError(f"battery.capacity_mah={self.capacity_mah} must be positive")
        if not 1 <= self.cells <= 14:
            raise ConfigError(f"battery.cells={self.cells} must be in 1..14")
        if not 0 < self.cell_empty_v < self.cell_full_v <= 5.0:
            raise ConfigError(f"battery.cell_empty_v={self.cell_empty_v} and cell_full_v={self.cell_full_v} "
                              "must satisfy 0 < empty < full <= 5 V")
        for name in ("internal_resistance_ohm", "idle_current_a", "hover_current_a"):
            if getattr(self, name) < 0:
                raise ConfigError(f"battery.{name}={getattr(self, name)} must be >= 0")
        for k, p in enumerate((self.initial_pct, *self.vehicle_initial_pct)):
            if not 0.0 <= p <= 100.0:
                key = "initial_pct" if k == 0 else f"vehicle_initial_pct[{k - 1}]"
                raise ConfigError(f"battery.{key}={p} must be in [0, 100] percent")
        for name in ("low_pct", "critical_pct"):
            if not 0.0 <= getattr(self, name) <= 100.0:
                raise ConfigError(f"battery.{name}={getattr(self, name)} must be in [0, 100] percent")
        if self.critical_pct > self.low_pct:
            raise ConfigError(f"battery.critical_pct={self.critical_pct} must not exceed "
                              f"battery.low_pct={self.low_pct}")

    def initial(self, n: int) -> np.ndarray:
        """Initial charge of vehicles 1..n, percent (n,)."""
        pct = np.full(n, float(self.initial_pct))
        k = min(n, len(self.vehicle_initial_pct))
        pct[:k] = self.vehicle_initial_pct[:k]
        return pct

    def current_a(self, thrust) -> np.ndarray:
        """Pack current, A, at collective thrust ``thrust`` (weights; array or float)."""
        t = np.maximum(np.asarray(thrust, dtype=float), 0.0)
        return self.idle_current_a + self.hover_current_a * t ** 1.5

    def voltage_v(self, remaining_pct, current_a) -> np.ndarray:
        """Pack voltage under load, V."""
        soc = np.clip(np.asarray(remaining_pct, dtype=float) / 100.0, 0.0, 1.0)
        ocv = self.cells * (self.cell_empty_v + (self.cell_full_v - self.cell_empty_v) * soc)
        return np.maximum(ocv - self.internal_resistance_ohm * np.asarray(current_a, dtype=float), 0.0)

    def hover_minutes(self, from_pct: float = 100.0, to_pct: float = 0.0) -> float:
        """Minutes of hover (thrust 1 weight) from ``from_pct`` down to ``to_pct``."""
        i = float(self.current_a(1.0))
        return (from_pct - to_pct) / 100.0 * self.capacity_mah / (i * 1000.0) * 60.0


CHARGE_OK, CHARGE_LOW, CHARGE_CRITICAL, CHARGE_EMERGENCY = 1, 2, 3, 4  # MAV_BATTERY_CHARGE_STATE


class BatteryState:
    """The packs of ``n`` vehicles (arrays (n,)), advanced by :meth:`drain`."""

    def __init__(self, cfg: BatteryConfig, n: int):
        self.cfg = cfg
        self.n = n
        self.initial_pct = cfg.initial(n)
        self.consumed_mah = np.zeros(n)
        self.energy_j = np.zeros(n)
        self.current_a = np.full(n, cfg.idle_current_a)
        self.voltage_v = cfg.voltage_v(self.initial_pct, self.current_a)

    @property
    def remaining_pct(self) -> np.ndarray:
        """Charge left, percent of the capacity (n,), not below 0."""
        return self._remaining(self.consumed_mah)

    def _remaining(self, consumed_mah: np.ndarray) -> np.ndarray:
        """:attr:`remaining_pct` after ``consumed_mah`` (n,) or rows of it (K, n)."""
        return np.maximum(self.initial_pct - 100.0 * consumed_mah / self.cfg.capacity_mah, 0.0)

    def drain(self, thrust, dt_s: float) -> None:
        """One period of ``dt_s`` seconds flown at ``thrust`` (n,) weights, held."""
        self.drain_periods(np.asarray(thrust, dtype=float)[None, :], dt_s)

    def drain_periods(self, thrust, dt_s: float) -> None:
        """Periods of ``dt_s`` seconds flown at each row of ``thrust`` (K, n) weights in turn,
        in one pass: the current at each period's thrust, the charge it takes (coulomb
        counting), the energy at the voltage under that load from the charge left before it,
        and the voltage after the last. Bit for bit what K calls of one period give (the
        running sums are numpy's sequential ``cumsum``, the rest elementwise)."""
        thrust = np.asarray(thrust, dtype=float)
        k = thrust.shape[0]
        if k == 0:
            return
        cfg = self.cfg
        i = cfg.current_a(thrust)
        steps = np.empty((k + 1, self.n))
        steps[0] = self.consumed_mah
        steps[1:] = i * dt_s * MAH_PER_AS
        consumed = np.cumsum(steps, axis=0)  # row j: after j periods
        remaining = self._remaining(consumed)
        v = cfg.voltage_v(remaining[:-1], i)
        steps[0] = self.energy_j
        steps[1:] = v * i * dt_s
        energy = np.cumsum(steps, axis=0)
        self.current_a = i[-1].copy()
        self.consumed_mah = consumed[-1].copy()
        self.energy_j = energy[-1].copy()
        self.voltage_v = cfg.voltage_v(remaining[-1], i[-1])

    def time_remaining_s(self) -> np.ndarray:
        """Seconds to empty at the present current (n,)."""
        left_mah = self.remaining_pct / 100.0 * self.cfg.capacity_mah
        return left_mah / np.maximum(self.current_a, 1e-6) * 3.6

    def charge_state(self) -> np.ndarray:
        """MAV_BATTERY_CHARGE_STATE per vehicle against the scenario's thresholds (n,)."""
        pct = self.remaining_pct
        cfg = self.cfg
        out = np.full(self.n, CHARGE_OK, dtype=np.int64)
        out[pct <= cfg.low_pct] = CHARGE_LOW
        out[pct <= cfg.critical_pct] = CHARGE_CRITICAL
        out[pct <= 0.0] = CHARGE_EMERGENCY
        return out


def level(pct: float, low_pct: float, critical_pct: float) -> int:
    """0 ok, 1 low, 2 critical: where ``pct`` stands against the thresholds (NaN: 0)."""
    if not math.isfinite(pct):
        return 0
    if pct <= critical_pct:
        return 2
    if pct <= low_pct:
        return 1
    return 0
