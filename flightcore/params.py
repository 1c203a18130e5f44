"""Gains and saturation levels of the law, as a frozen dataclass with units.

Defaults reproduce the paper's simulation (Section 4.1): k = 1.5, every separated
saturation level 0.75 on the longitudinal and 0.5 on the lateral subsystem (the levels
the paper quotes for u1x/tau_x and u1y/tau_y). ``SaturationLevels.halved`` gives the
variant that satisfies Theorem 1's M_(n-1) < M_n / 2 literally (see docs/reproduction.md
for why it is not the default).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from . import law
from .errors import ConfigError


@dataclass(frozen=True)
class SaturationLevels:
    """Levels (M1, M2, M3, M4) of one subsystem's separated saturations, normalised units.

    M1 bounds the position term (innermost), M4 the angular-rate term. |tau| <= M1+M2+M3+M4.
    """

    m1: float
    m2: float
    m3: float
    m4: float

    @classmethod
    def uniform(cls, level: float) -> "SaturationLevels":
        return cls(level, level, level, level)

    @classmethod
    def halved(cls, total: float) -> "SaturationLevels":
        """Levels with M_(n-1) = M_n / 2 summing to ``total`` (Theorem 1 taken literally)."""
        m1 = total / 15.0
        return cls(m1, 2 * m1, 4 * m1, 8 * m1)

    def as_tuple(self) -> tuple[float, float, float, float]:
        return (self.m1, self.m2, self.m3, self.m4)

    @property
    def torque_bound(self) -> float:
        """Largest |tau| this law can command, rad/s^2 (normalised)."""
        return self.m1 + self.m2 + self.m3 + self.m4

    def __post_init__(self):
        for name, v in zip(("m1", "m2", "m3", "m4"), self.as_tuple()):
            if not (v > 0 and np.isfinite(v)):
                raise ConfigError(f"saturation level {name}={v!r} must be a positive finite number")


@dataclass(frozen=True)
class LawParams:
    """Every gain of the vehicle law. Lengths are in the model's units (metres).

    Attributes
    ----------
    longitudinal, lateral : separated-saturation levels of (26) and (25).
    cm_gain_k : k of eq (58), 1/s. The paper uses 1.5.
    cm_saturation : level of sigma in eq (58), normalised length units (m / g).
    altitude_kd, altitude_kp : a1 (1/s) and a2 (1/s^2) of eq (7).
    yaw_kd, yaw_kp : a3 (1/s) and a4 (1/s^2) of eq (8).
    thrust_min, thrust_max : bounds on F_T, units of weight.
    altitude_error_saturation : bound on a2 (z - z_d), units of weight.
    yaw_torque_max : bound on |tau_psi|, rad/s^2.
    consensus_gain : gain on every graph edge (the paper's unit gains: 1.0).
    normalise_consensus : divide each vehicle's consensus sum by its in-degree.
    gravity_mps2 : g of the model flown; 1.0 is the paper's normalised model.
    integral_level : bound L on each loop's integral term (x, y, altitude), normalised like
        the position term it joins inside sigma_1 (length / g) and the altitude error term
        (weights); 0 is the paper's law (no integral action). Below the position levels M1
        of both subsystems and ``altitude_error_saturation``.
    integral_gain : k_I of the position-error integrators in the terms, 1/s
        (xi' = k_I q; :func:`flightcore.law.integrate`); 0: none.
    observer_rate : rate w of the disturbance observer in the terms, rad/s
        (:func:`flightcore.law.observe`); 0: none.
    observer_drag : the observer's model of the vehicle's own linear drag, 1/s (it expects
        an acceleration -k v besides eqs (1)-(3), so that only the wind's part of the drag
        counts as a disturbance); None: from the scenario's dynamics (the SI model's
        ``drag_n_per_mps / mass_kg``, 0 for the paper model), set by ``Scenario.resolve``.
    """

    longitudinal: SaturationLevels = field(default_factory=lambda: SaturationLevels.uniform(0.75))
    lateral: SaturationLevels = field(default_factory=lambda: SaturationLevels.uniform(0.5))
    cm_gain_k: float = 1.5
    cm_saturation: float = 0.8
    altitude_kd: float = 2.0
    altitude_kp: float = 1.0
    yaw_kd: float = 2.0
    yaw_kp: float = 1.0
    thrust_min: float = 0.0
    thrust_max: float = 2.0
    altitude_error_saturation: float = 0.6
    yaw_torque_max: float = 2.0
    consensus_gain: float = 1.0
    normalise_consensus: bool = False
    gravity_mps2: float = 1.0
    integral_level: float = 0.45
    integral_gain: float = 0.0
    observer_rate: float = 8.0
    observer_drag: float | None = None

    def __post_init__(self):
        positive = ("cm_gain_k", "cm_saturation", "altitude_kd", "altitude_kp", "yaw_kd",
                    "yaw_kp", "thrust_max", "altitude_error_saturation", "yaw_torque_max",
                    "consensus_gain", "gravity_mps2")
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ConfigError(f"law.{name}={v!r} must be a positive finite number")
        if not (0 <= self.thrust_min < self.thrust_max):
            raise ConfigError(
                f"law.thrust_min={self.thrust_min!r} must satisfy 0 <= thrust_min < thrust_max={self.thrust_max!r}")
        for name, hi in (("integral_level", None), ("integral_gain", None), ("observer_rate", 1000.0)):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0 and (hi is None or v <= hi)):
                raise ConfigError(f"law.{name}={v!r} must be a finite number >= 0"
                                  + (f" and <= {hi:g}" if hi is not None else "") + " (0: none)")
        v = self.observer_drag
        if v is not None and not (isinstance(v, (int, float)) and np.isfinite(v) and 0 <= v <= 100.0):
            raise ConfigError(f"law.observer_drag={v!r} must be a finite number in [0, 100] 1/s "
                              "(or unset: the dynamics' drag)")
        room = (("law.longitudinal M1", self.longitudinal.m1), ("law.lateral M1", self.lateral.m1),
                ("law.altitude_error_saturation", self.altitude_error_saturation))
        for what, level in room:
            if self.integral_level >= level:
                raise ConfigError(
                    f"law.integral_level={self.integral_level!r} must be below {what}={level:g}: the integral "
                    "term shares that saturation with the position error (0: the paper's law, no integral)")
        if self.thrust_max <= 1.0:
            raise ConfigError(f"law.thrust_max={self.thrust_max!r} must exceed 1 (one weight) to hover and climb")

    def packed(self) -> np.ndarray:
        """Flat float64 vector in the layout :func:`flightcore.law.vehicle_law` reads."""
        p = np.zeros(law.N_PACKED)
        p[law.LON0:law.LON0 + 4] = self.longitudinal.as_tuple()
        p[law.LAT0:law.LAT0 + 4] = self.lateral.as_tuple()
        p[law.K_CM] = self.cm_gain_k
        p[law.CM_SAT] = self.cm_saturation
        p[law.A1], p[law.A2] = self.altitude_kd, self.altitude_kp
        p[law.A3], p[law.A4] = self.yaw_kd, self.yaw_kp
        p[law.THRUST_MIN], p[law.THRUST_MAX] = self.thrust_min, self.thrust_max
        p[law.ALT_SAT] = self.altitude_error_saturation
        p[law.YAW_TAU_MAX] = self.yaw_torque_max
        p[law.G] = self.gravity_mps2
        p[law.INT_LEVEL] = self.integral_level
        p[law.INT_GAIN] = self.integral_gain
        p[law.OBS_RATE] = self.observer_rate
        p[law.OBS_DRAG] = self.observer_drag or 0.0
        return p

    @property
    def integral_on(self) -> bool:
        """True when the law has integral action (``integral_level`` > 0)."""
        return self.integral_level > 0

    def replace(self, **changes) -> "LawParams":
        return dataclasses.replace(self, **changes)
