"""The companion's MAVLink parameters, each mapped to one scenario key.

Every parameter is a ``MAV_PARAM_TYPE_REAL32`` value with a name of at most 16 characters.
Reading one reads the current :class:`~companion.config.Setup`; setting one edits the
scenario table at the parameter's key and rebuilds the whole Setup (scenario load and
Mission resolve), so a value that makes the formation inconsistent, unstable or too tight
is refused with the reason ``resolve`` gives. docs/parameters.md lists them all.
"""

from __future__ import annotations

import copy
import math
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from flightcore import graphs, shapes
from flightcore.config import set_dotted
from flightcore.scenario import GEOFENCE_ACTIONS

from . import messages
from .config import Setup
from .model import Port


class ParamRefused(ValueError):
    """A PARAM_SET that cannot be applied; the message says why."""


@dataclass(frozen=True)
class Param:
    """One parameter.

    name : MAVLink param_id (<= 16 characters); key : dotted scenario key it sets;
    kind : 'real', 'int', 'bool' (0/1) or 'enum' (index into ``choices``);
    lo, hi : accepted range (``lo_open``: lo itself excluded); get : current value from a Setup;
    put : (setup, value) -> the value to store at ``key`` (default: by kind);
    fleet : part of the fleet configuration (flightcore/fleetconfig.py): changed for the
    whole fleet at once (companion/agreement.py), never on one vehicle alone.
    """

    name: str
    key: str
    meaning: str
    units: str
    lo: float
    hi: float
    get: Callable[[Setup], float]
    kind: str = "real"
    lo_open: bool = False
    choices: tuple[str, ...] = ()
    put: Callable[[Setup, float], Any] | None = None
    fleet: bool = True

    def range_text(self) -> str:
        if self.kind == "enum":
            return f"0..{len(self.choices) - 1} ({', '.join(f'{k}={c}' for k, c in enumerate(self.choices))})"
        if self.kind == "bool":
            return "0 or 1"
        if self.kind == "int":
            return f"{self.lo:g}..{self.hi:g}"
        return f"{'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}]"

    def check(self, value: float) -> float:
        """The accepted value (ints rounded) or :class:`ParamRefused` naming the range."""
        if not math.isfinite(value):
            raise ParamRefused(f"{self.name}={value} is not a finite number")
        if self.kind in ("int", "enum", "bool"):
            if abs(value - round(value)) > 1e-3:
                raise ParamRefused(f"{self.name}={value:g} must be a whole number: {self.range_text()}")
            value = float(round(value))
        lo, hi = self.lo, self.hi
        if self.kind == "enum":
            lo, hi = 0, len(self.choices) - 1
        elif self.kind == "bool":
            lo, hi = 0, 1
        below = value <= lo if self.lo_open else value < lo
        if below or value > hi:
            unit = f" {self.units}" if self.units and self.units != "-" else ""
            raise ParamRefused(f"{self.name}={value:g} is out of range {self.range_text()}{unit}")
        return value

    def table_value(self, setup: Setup, value: float):
        if self.put is not None:
            return self.put(setup, value)
        if self.kind == "enum":
            return self.choices[int(value)]
        if self.kind == "bool":
            return bool(value)
        if self.kind == "int":
            return int(value)
        return float(value)


SAT_AXES = ("longitudinal", "lateral")


def _sat_param(axis: str, k: int) -> Param:
    short = "LON" if axis == "longitudinal" else "LAT"
    eq = "(26)" if axis == "longitudinal" else "(25)"

    def get(s: Setup) -> float:
        return getattr(s.scenario.law, axis).as_tuple()[k]

    def put(s: Setup, v: float):
        levels = list(getattr(s.scenario.law, axis).as_tuple())
        levels[k] = float(v)
        return levels

    which = ("position term", "velocity term", "angle term", "rate term")[k]
    return Param(f"SAT_{short}_M{k + 1}", f"law.{axis}", f"{axis} saturation level M{k + 1} of eq {eq} ({which})",
                 "normalised", 0.0, 100.0, get, lo_open=True, put=put)


PARAMS: tuple[Param, ...] = (
    Param("FORM_SHAPE", "formation.shape", "formation shape", "-", 0, len(shapes.SHAPES) - 1,
          lambda s: float(shapes.SHAPES.index(s.scenario.formation.shape)), kind="enum", choices=shapes.SHAPES),
    Param("FORM_RADIUS", "formation.radius", "circumradius of triangle / polygon shapes", "m", 0.0, 1000.0,
          lambda s: s.scenario.formation.radius, lo_open=True),
    Param("FORM_SPACING", "formation.spacing", "spacing of line / v / grid shapes", "m", 0.0, 1000.0,
          lambda s: s.scenario.formation.spacing, lo_open=True),
    Param("FORM_ALT", "formation.altitude", "formation altitude above ground (reference z)", "m", 0.0, 1000.0,
          lambda s: s.scenario.formation.altitude, lo_open=True),
    Param("TOPO_KIND", "topology.kind", "information graph", "-", 0, len(graphs.TOPOLOGY_KINDS) - 1,
          lambda s: float(graphs.TOPOLOGY_KINDS.index(s.scenario.topology.kind)), kind="enum",
          choices=graphs.TOPOLOGY_KINDS),
    Param("TOPO_NORM", "law.normalise_consensus", "divide each consensus sum by the number of neighbours",
          "-", 0, 1, lambda s: float(s.scenario.law.normalise_consensus), kind="bool"),
    Param("CONS_GAIN", "law.consensus_gain", "gain on every graph edge", "-", 0.0, 100.0,
          lambda s: s.scenario.law.consensus_gain, lo_open=True),
    Param("CM_K", "law.cm_gain_k", "leader CM gain k of eq (58)", "1/s", 0.0, 100.0,
          lambda s: s.scenario.law.cm_gain_k, lo_open=True),
    Param("CM_SAT", "law.cm_saturation", "saturation level of sigma in eq (58)", "normalised", 0.0, 100.0,
          lambda s: s.scenario.law.cm_saturation, lo_open=True),
    *(_sat_param("longitudinal", k) for k in range(4)),
    *(_sat_param("lateral", k) for k in range(4)),
    Param("ALT_KD", "law.altitude_kd", "altitude damping a1 of eq (7)", "1/s", 0.0, 100.0,
          lambda s: s.scenario.law.altitude_kd, lo_open=True),
    Param("ALT_KP", "law.altitude_kp", "altitude stiffness a2 of eq (7)", "1/s^2", 0.0, 100.0,
          lambda s: s.scenario.law.altitude_kp, lo_open=True),
    Param("YAW_KD", "law.yaw_kd", "heading damping a3 of eq (8)", "1/s", 0.0, 100.0,
          lambda s: s.scenario.law.yaw_kd, lo_open=True),
    Param("YAW_KP", "law.yaw_kp", "heading stiffness a4 of eq (8)", "1/s^2", 0.0, 100.0,
          lambda s: s.scenario.law.yaw_kp, lo_open=True),
    Param("BCAST_RATE", "companion.broadcast_rate_hz", "rate of the state broadcasts on the radio", "Hz",
          0.1, 200.0, lambda s: s.config.broadcast_rate_hz, fleet=False),
    Param("NBR_TIMEOUT", "companion.neighbour_timeout_s", "a vehicle unheard this long leaves the consensus",
          "s", 0.01, 600.0, lambda s: s.config.neighbour_timeout_s, fleet=False),
    Param("YAW_STICK_RATE", "companion.yaw_stick_rate_radps", "leader heading rate at full yaw stick",
          "rad/s", 0.0, 10.0, lambda s: s.config.yaw_stick_rate_radps, fleet=False),
    Param("LEADER_SYSID", "vehicles.leader", "sysid of the leader (1..vehicles.count)", "-", 1, 255,
          lambda s: float(s.scenario.vehicles.leader), kind="int"),
    Param("ORIGIN_LAT", "origin.lat_deg", "latitude of the local frame's origin (WGS-84; float32: ~0.4 m)",
          "deg", -90.0, 90.0, lambda s: s.scenario.origin.lat_deg, fleet=False),
    Param("ORIGIN_LON", "origin.lon_deg", "longitude of the local frame's origin (WGS-84; float32: ~1.5 m)",
          "deg", -180.0, 180.0, lambda s: s.scenario.origin.lon_deg, fleet=False),
    Param("ORIGIN_ALT", "origin.alt_m", "altitude of the local frame's origin above the WGS-84 ellipsoid",
          "m", -500.0, 9000.0, lambda s: s.scenario.origin.alt_m, fleet=False),
    Param("INT_LEVEL", "law.integral_level", "bound on each loop's integral term (0: the paper's law)",
          "normalised", 0.0, 100.0, lambda s: s.scenario.law.integral_level),
    Param("INT_GAIN", "law.integral_gain", "gain k_I of the position-error integrators (0: none)", "1/s",
          0.0, 100.0, lambda s: s.scenario.law.integral_gain),
    Param("INT_OBS_RATE", "law.observer_rate", "rate of the disturbance observer of the integral term (0: none)",
          "rad/s", 0.0, 1000.0, lambda s: s.scenario.law.observer_rate),
    Param("INT_OBS_DRAG", "law.observer_drag", "the observer's model of the vehicle's own drag (acceleration -k v)",
          "1/s", 0.0, 100.0, lambda s: float(s.mission.law.observer_drag or 0.0)),  # resolved by the Mission
    Param("SAFE_MIN_SEP", "safety.min_separation",
          "collision avoidance: separation (3-D) it keeps between vehicles (0: off)", "m", 0.0, 100.0,
          lambda s: s.scenario.safety.min_separation),
    Param("BATT_LOW_PCT", "battery.low_pct", "battery low threshold: STATUSTEXT WARNING once", "%",
          0.0, 100.0, lambda s: s.scenario.battery.low_pct, fleet=False),
    Param("BATT_CRIT_PCT", "battery.critical_pct", "battery critical threshold: STATUSTEXT CRITICAL, the vehicle lands",
          "%", 0.0, 100.0, lambda s: s.scenario.battery.critical_pct, fleet=False),
    Param("FENCE_ENABLE", "geofence.enable", "geofence on (needs [geofence] polygon or box in the scenario)", "-",
          0, 1, lambda s: float(s.scenario.geofence.enable), kind="bool"),
    Param("FENCE_ALT_MAX", "geofence.alt_max", "geofence ceiling (z up)", "m", 0.0, 10000.0,
          lambda s: s.scenario.geofence.alt_max, lo_open=True),
    Param("FENCE_ALT_MIN", "geofence.alt_min", "geofence floor (z up; 0: the ground, none)", "m", 0.0, 10000.0,
          lambda s: s.scenario.geofence.alt_min),
    Param("FENCE_MARGIN", "geofence.margin", "geofence margin: references kept inside by it, the push acts within it",
          "m", 0.0, 100.0, lambda s: s.scenario.geofence.margin, lo_open=True),
    Param("FENCE_ACTION", "geofence.action", "what a vehicle does past a geofence breach", "-",
          0, len(GEOFENCE_ACTIONS) - 1, lambda s: float(GEOFENCE_ACTIONS.index(s.scenario.geofence.action)),
          kind="enum", choices=GEOFENCE_ACTIONS),
)

BY_NAME: dict[str, int] = {p.name: k for k, p in enumerate(PARAMS)}
FLEET: tuple[int, ...] = tuple(k for k, p in enumerate(PARAMS) if p.fleet)  # the fleet-wide ones


def count() -> int:
    return len(PARAMS)


def find(name: str) -> int | None:
    """Index of the parameter called ``name`` (case-sensitive, as MAVLink names are), or None."""
    return BY_NAME.get(name)


def value(setup: Setup, index: int) -> float:
    """Current value of parameter ``index`` as the float32 the wire carries."""
    return float(np.float32(PARAMS[index].get(setup)))


def value_message(setup: Setup, index: int):
    """PARAM_VALUE of parameter ``index`` in ``setup``."""
    return messages.param_value(PARAMS[index].name, value(setup, index), count(), index)


def real32(v: float) -> float:
    """The shortest decimal that a float32 ``v`` stands for (1.2000000476837158 -> 1.2)."""
    return float(str(np.float32(v)))


def checked(index: int, raw_value: float) -> float:
    """The value parameter ``index`` stores for ``raw_value`` (float32, range); raises ParamRefused."""
    return PARAMS[index].check(real32(raw_value) if math.isfinite(raw_value) else raw_value)


def apply(setup: Setup, index: int, raw_value: float) -> Setup:
    """The Setup after setting parameter ``index``; raises ParamRefused or a FormationError."""
    p = PARAMS[index]
    return setup.with_value(p.key, p.table_value(setup, checked(index, raw_value)))


class ParamStream:
    """The PARAM_VALUEs of a PARAM_REQUEST_LIST that go out over the shared radio, paced:
    ``per_step`` each control step (a burst of every parameter would overflow the radio's
    transmit queue and be lost; docs/parameters.md). Other links get the list at once."""

    def __init__(self, per_step: int = 1):
        self.per_step = per_step
        self._todo: deque = deque()

    def request_all(self, port) -> None:
        """Queue every parameter for ``port`` (a new request restarts the list there)."""
        self._todo = deque(item for item in self._todo if item[0] != port)
        self._todo.extend((port, k) for k in range(count()))

    def due(self) -> list[tuple[Port, int]]:
        """(port, parameter index) to send at this step."""
        return [self._todo.popleft() for _ in range(min(self.per_step, len(self._todo)))]

    def __len__(self) -> int:
        return len(self._todo)



def apply_all(setup: Setup, values: dict[int, float]) -> Setup:
    """The Setup with every parameter of ``values`` (index -> value) set and resolved once
    (values may be valid together and not one at a time); raises like :func:`apply`."""
    table = copy.deepcopy(setup.table)
    levels = {axis: list(getattr(setup.scenario.law, axis).as_tuple()) for axis in SAT_AXES}
    for index in sorted(values):
        p = PARAMS[index]
        v = checked(index, values[index])
        axis = p.key.split(".", 1)[1] if p.key.split(".", 1)[1] in SAT_AXES else None
        if axis is not None:  # SAT_*_Mk: one level of a list of four
            levels[axis][int(p.name[-1]) - 1] = float(v)
            stored = list(levels[axis])
        else:
            stored = p.table_value(setup, v)
        set_dotted(table, p.key, stored)
    return Setup.from_table(table)
