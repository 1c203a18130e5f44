"""Scenarios: TOML files with a documented schema (docs/scenarios.md), resolved to a Mission.

A scenario file is a TOML document with the sections below; every key is optional and
falls back to the defaults of the dataclasses here, or to the built-in scenario named by
``base = "NAME"``. Unknown keys are refused by name. :func:`load` returns the raw merged
table plus the typed :class:`Scenario`; :meth:`Scenario.resolve` checks the formation
(consistency, separation) and the topology (stability) and returns a :class:`Mission` of
numpy arrays that every runner (batch, companion, bridge) uses.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from . import graphs, shapes
from .battery import BatteryConfig
from .companion_settings import CompanionConfig
from .config import build, coerce, deep_merge, parse_value, set_dotted, toml_text
from .errors import ConfigError, GeofenceError, SeparationError
from .params import LawParams, SaturationLevels

BUILTIN_DIR = "scenarios"


@dataclass(frozen=True)
class VehiclesConfig:
    """[vehicles]: count, 1-based leader, initial positions [x, y, z] m (paper frame, z up)."""

    count: int = 3
    leader: int = 1
    initial_positions: tuple[tuple[float, ...], ...] = ()
    initial_yaw: tuple[float, ...] = ()
    grid_spacing: float = 1.5  # m, spacing of extra vehicles beyond initial_positions

    def __post_init__(self):
        if self.count < 1:
            raise ConfigError(f"vehicles.count={self.count} must be at least 1")
        if self.count > 100_000:
            raise ConfigError(f"vehicles.count={self.count} is more than 100000")
        if not 1 <= self.leader <= self.count:
            raise ConfigError(f"vehicles.leader={self.leader} must be in 1..{self.count}")
        for k, p in enumerate(self.initial_positions):
            if len(p) not in (2, 3):
                raise ConfigError(f"vehicles.initial_positions[{k}]={list(p)} must be [x, y] or [x, y, z]")
            if len(p) == 3 and p[2] < 0:
                raise ConfigError(f"vehicles.initial_positions[{k}]={list(p)} starts below the ground plane z = 0 "
                                  "(paper frame, z up)")
        if self.grid_spacing <= 0:
            raise ConfigError(f"vehicles.grid_spacing={self.grid_spacing} must be positive")


@dataclass(frozen=True)
class FormationConfig:
    """[formation]: shape and size; altitude (m) of the formation; minimum slot separation (m)."""

    shape: str = "triangle"
    radius: float = 1.0
    spacing: float = 1.0
    angle_deg: float = 35.0
    slots: tuple[tuple[float, ...], ...] | None = None
    offsets: tuple[Any, ...] | None = None
    altitude: float = 1.0
    min_separation: float = 0.3

    def __post_init__(self):
        if self.shape not in shapes.SHAPES:
            raise ConfigError(f"formation.shape={self.shape!r} is not one of {', '.join(shapes.SHAPES)}")
        if self.altitude <= 0:
            raise ConfigError(f"formation.altitude={self.altitude} must be positive (metres above ground)")
        if self.min_separation < 0:
            raise ConfigError(f"formation.min_separation={self.min_separation} must be >= 0")


@dataclass(frozen=True)
class SafetyConfig:
    """[safety]: collision avoidance inside the bounded law (docs/reproduction.md, Collision
    avoidance). Every vehicle is pushed away from every vehicle it hears (fresh neighbour
    table entries, dead-reckoned) whose distance (m, 3-D centre to centre), less what they
    close in ``lag`` s and while braking at ``decel`` g, is below the reach
    ``min_separation + margin``; the push (a length, m, normalised by g like the consensus
    error) reaches ``level`` and takes over the position term inside sigma_1 of (25)/(26)
    entirely at ``min_separation``; ``turn`` adds that share of it to the left of the line
    between the two, so a head-on pair passes instead of stopping nose to nose.
    ``authority`` (normalised, as the law's saturation levels) is the push's least bound
    once a breach is predicted: the push rises to ``authority`` g (m) when ``level`` is
    less, as on the SI model (g = 9.81: ``level`` m is 0.076 normalised against the
    formation's pull of up to M1); on the paper model ``level`` is the larger (it acts
    only where pushes from several sides cancel below ``authority``).
    ``min_separation = 0``: off, the law without it bit for bit."""

    min_separation: float = 0.6
    margin: float = 0.5
    level: float = 0.75
    turn: float = 1.0
    lag: float = 2.0
    decel: float = 0.3
    authority: float = 0.3

    def __post_init__(self):
        for name, lo_open, hi in (("min_separation", False, 100.0), ("margin", True, 100.0),
                                  ("level", True, 100.0), ("turn", False, 10.0),
                                  ("lag", False, 100.0), ("decel", True, 10.0),
                                  ("authority", False, 10.0)):
            v = getattr(self, name)
            ok = isinstance(v, (int, float)) and math.isfinite(v) and (v > 0 if lo_open else v >= 0) and v <= hi
            if not ok:
                raise ConfigError(f"safety.{name}={v!r} must be a finite number {'>' if lo_open else '>='} 0 "
                                  f"and <= {hi:g}" + (" (0: no collision avoidance)" if name == "min_separation"
                                                      else ""))

    @property
    def on(self) -> bool:
        return self.min_separation > 0


@dataclass(frozen=True)
class GeofenceConfig:
    """[geofence]: an inclusion fence (docs/scenarios.md). Off unless ``enable``; then
    ``polygon`` (vertices [x, y], local paper frame, x north y east, m) or the box
    ``x_min..x_max`` by ``y_min..y_max`` (m), a ceiling ``alt_max`` and a floor ``alt_min``
    (m, z up; a floor of 0 is the ground: none), and ``margin`` (m): references and slots
    must lie at least ``margin`` inside; within it a bounded term of the law (``level``, m,
    like the collision avoidance's, predicted over ``lag`` s and braking at ``decel`` g,
    rising to ``authority`` g once a breach is predicted when that is more: ``authority``
    is normalised, as :class:`SafetyConfig`'s) holds the vehicle inside. ``action``: what a
    companion does past a breach, ``hold`` (hold where it is, pushed back in) or ``land``
    (hold, then land)."""

    enable: bool = False
    polygon: tuple[tuple[float, float], ...] | None = None
    x_min: float | None = None
    x_max: float | None = None
    y_min: float | None = None
    y_max: float | None = None
    alt_max: float = 10.0
    alt_min: float = 0.0
    margin: float = 1.0
    level: float = 0.75
    lag: float = 2.0
    decel: float = 0.3
    authority: float = 0.75
    action: str = "land"

    def __post_init__(self):
        from . import geofence as gf

        for name, lo_open, hi in (("margin", True, 100.0), ("level", True, 100.0), ("lag", False, 100.0),
                                  ("decel", True, 10.0), ("alt_max", True, 10000.0), ("alt_min", False, 10000.0),
                                  ("authority", False, 10.0)):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and (v > 0 if lo_open else v >= 0) and v <= hi):
                raise ConfigError(f"geofence.{name}={v!r} must be a finite number {'>' if lo_open else '>='} 0 "
                                  f"and <= {hi:g}")
        if self.action not in GEOFENCE_ACTIONS:
            raise ConfigError(f"geofence.action={self.action!r} is not one of {', '.join(GEOFENCE_ACTIONS)}")
        if self.alt_max - self.alt_min <= 2 * self.margin:
            raise ConfigError(f"geofence.alt_max={self.alt_max:g} m and alt_min={self.alt_min:g} m leave no room "
                              f"inside the margin {self.margin:g} m")
        box = (self.x_min, self.x_max, self.y_min, self.y_max)
        if self.polygon is not None and any(b is not None for b in box):
            raise ConfigError("geofence: give either polygon or x_min/x_max/y_min/y_max, not both")
        if not self.enable:
            return
        if self.polygon is None:
            if any(b is None for b in box):
                raise ConfigError("geofence.enable=true needs a polygon or all four of x_min, x_max, y_min, y_max")
            if not (self.x_max - self.x_min > 2 * self.margin and self.y_max - self.y_min > 2 * self.margin):
                raise ConfigError(f"geofence box x {self.x_min:g}..{self.x_max:g}, y {self.y_min:g}..{self.y_max:g} "
                                  f"m leaves no room inside the margin {self.margin:g} m")
            return
        poly = self.polygon
        if not 3 <= len(poly) <= gf.MAX_VERTICES or any(len(v) != 2 for v in poly):
            raise ConfigError(f"geofence.polygon must be 3..{gf.MAX_VERTICES} vertices [x, y], got {len(poly)}")
        if not all(math.isfinite(c) for v in poly for c in v):
            raise ConfigError("geofence.polygon has a vertex that is not a finite number")
        if abs(gf.area(poly)) < 1e-6 or not gf.simple(poly):
            raise ConfigError("geofence.polygon must be a simple polygon (its edges may not cross) with an area")

    def vertices(self) -> list[tuple[float, float]]:
        """The inclusion polygon (m): ``polygon``, or the box's corners (counter-clockwise)."""
        if self.polygon is not None:
            return [(float(x), float(y)) for x, y in self.polygon]
        if self.x_min is None or self.x_max is None or self.y_min is None or self.y_max is None:
            return []
        return [(self.x_min, self.y_min), (self.x_max, self.y_min), (self.x_max, self.y_max),
                (self.x_min, self.y_max)]

    @property
    def on(self) -> bool:
        return bool(self.enable)


@dataclass(frozen=True)
class TopologyConfig:
    """[topology]: kind, custom edges [[i, j], ...] (1-based, i hears j), force flying an unstable one."""

    kind: str = "cyclic"
    edges: tuple[tuple[int, int], ...] | None = None
    undirected: bool = False
    force: bool = False

    def __post_init__(self):
        if self.kind not in graphs.TOPOLOGY_KINDS:
            raise ConfigError(f"topology.kind={self.kind!r} is not one of {', '.join(graphs.TOPOLOGY_KINDS)}")


@dataclass(frozen=True)
class Waypoint:
    """One entry of [[reference.waypoints]]: from time t (s) the CM reference is (x, y) m;
    z is the formation altitude (m) and yaw the leader's heading (rad). Omitted values
    carry over from the previous entry."""

    t: float = 0.0
    x: float | None = None
    y: float | None = None
    z: float | None = None
    yaw: float | None = None


@dataclass(frozen=True)
class YawSteps:
    """[reference.yaw_steps]: R/C-like heading profile, +amplitude/-amplitude rad held hold_s seconds."""

    amplitude: float = 0.5
    hold_s: float = 20.0
    start_s: float = 0.0

    def __post_init__(self):
        if not self.hold_s > 0:
            raise ConfigError(f"reference.yaw_steps.hold_s={self.hold_s} must be positive")
        if self.start_s < 0:
            raise ConfigError(f"reference.yaw_steps.start_s={self.start_s} must be >= 0 seconds")


@dataclass(frozen=True)
class ReferenceConfig:
    waypoints: tuple[Waypoint, ...] = (Waypoint(0.0, 0.0, 0.0),)
    yaw_steps: YawSteps | None = None


@dataclass(frozen=True)
class DynamicsConfig:
    """[dynamics]: model 'paper' (normalised eqs (1)-(6)) or 'si' (physical quadrotor)."""

    model: str = "paper"
    mass_kg: float = 0.5
    inertia_kgm2: tuple[float, float, float] = (2.3e-3, 2.3e-3, 4.0e-3)
    gravity_mps2: float = 9.80665
    arm_m: float = 0.17
    yaw_moment_coeff_m: float = 0.016
    thrust_to_weight: float = 2.0
    drag_n_per_mps: float = 0.05

    def __post_init__(self):
        if self.model not in ("paper", "si"):
            raise ConfigError(f"dynamics.model={self.model!r} must be 'paper' or 'si'")
        for name in ("mass_kg", "gravity_mps2", "arm_m", "yaw_moment_coeff_m"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"dynamics.{name}={getattr(self, name)} must be positive")
        if any(j <= 0 for j in self.inertia_kgm2):
            raise ConfigError(f"dynamics.inertia_kgm2={list(self.inertia_kgm2)} must be positive")
        if self.thrust_to_weight <= 1.0:
            raise ConfigError(f"dynamics.thrust_to_weight={self.thrust_to_weight} must exceed 1 to fly")
        if self.drag_n_per_mps < 0:
            raise ConfigError(f"dynamics.drag_n_per_mps={self.drag_n_per_mps} must be >= 0")


LINK_MODELS = ("auto", "ideal", "radio")
GEOFENCE_ACTIONS = ("hold", "land")


@dataclass(frozen=True)
class SimConfig:
    """[sim]: physics step dt (s), controller rate (Hz), seed, number of independent runs,
    and the batch engine's link model: ``ideal`` (every vehicle knows the measured state of
    every vehicle it tracks at every control period, the paper's assumption), ``radio``
    (the companions' broadcasts over the emulated 802.15.4 channel, as in SITL), or
    ``auto``: radio when the scenario has a ``[radio]`` table or ``[[faults]]``, else ideal."""

    dt: float = 0.001
    control_rate_hz: float = 100.0
    seed: int = 0
    runs: int = 1
    link: str = "auto"

    def __post_init__(self):
        if not (0 < self.dt <= 0.05):
            raise ConfigError(f"sim.dt={self.dt} must be in (0, 0.05] seconds")
        if self.control_rate_hz <= 0:
            raise ConfigError(f"sim.control_rate_hz={self.control_rate_hz} must be positive")
        ratio = 1.0 / (self.control_rate_hz * self.dt)
        if ratio < 1 - 1e-9 or abs(ratio - round(ratio)) > 1e-6:
            raise ConfigError(
                f"sim.control_rate_hz={self.control_rate_hz} must divide the physics rate 1/sim.dt="
                f"{1 / self.dt:g} Hz into a whole number of steps")
        if self.runs < 1:
            raise ConfigError(f"sim.runs={self.runs} must be at least 1")
        if not 0 <= self.seed < 2**63:
            raise ConfigError(f"sim.seed={self.seed} must be a whole number in 0 .. 2**63 - 1")
        if self.link not in LINK_MODELS:
            raise ConfigError(f"sim.link={self.link!r} is not one of {', '.join(LINK_MODELS)}")


@dataclass(frozen=True)
class OutputConfig:
    """[output]: sample rate of trajectory.csv and inputs.csv (Hz)."""

    rate_hz: float = 20.0

    def __post_init__(self):
        if self.rate_hz <= 0:
            raise ConfigError(f"output.rate_hz={self.rate_hz} must be positive")


@dataclass(frozen=True)
class Timing:
    """The clocks every runner derives from [sim] and [output] (:attr:`Scenario.timing`): the
    batch engine and the SITL bridge step, tick and sample on these, so they cannot drift."""

    dt: float  # physics step, s
    steps_per_tick: int  # physics steps per control period
    tick_s: float  # control period, s (steps_per_tick * dt)
    sample_steps: int  # physics steps per output sample (trajectory.csv, inputs.csv), from step 0

    def ticks(self, duration_s: float) -> int:
        """Control periods in ``duration_s`` seconds, rounded."""
        return int(round(duration_s / self.tick_s))


@dataclass(frozen=True)
class NoiseConfig:
    """[noise]: white measurement noise on what the controller sees (standard deviations)."""

    position_m: float = 0.0
    velocity_mps: float = 0.0
    attitude_rad: float = 0.0
    rate_radps: float = 0.0

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if v < 0:
                raise ConfigError(f"noise.{f.name}={v} must be >= 0 (a standard deviation)")

    def std_vector(self) -> np.ndarray:
        """Standard deviations (12,) in the state layout: position, attitude, velocity, rates."""
        return np.array([self.position_m] * 3 + [self.attitude_rad] * 3 + [self.velocity_mps] * 3
                        + [self.rate_radps] * 3)


@dataclass(frozen=True)
class WindConfig:
    """[wind]: mean wind (m/s, paper frame) plus first-order (Ornstein-Uhlenbeck) gusts.

    Wind acts through the SI model's drag; the paper model has no drag and ignores it."""

    mean_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_std_mps: float = 0.0
    gust_tau_s: float = 2.0

    def __post_init__(self):
        if self.gust_std_mps < 0:
            raise ConfigError(f"wind.gust_std_mps={self.gust_std_mps} must be >= 0 (a standard deviation)")
        if self.gust_tau_s < 0 or (self.gust_std_mps > 0 and not self.gust_tau_s > 0):
            raise ConfigError(f"wind.gust_tau_s={self.gust_tau_s} must be positive (the gusts' time constant, s)"
                              + (f" with wind.gust_std_mps={self.gust_std_mps}" if self.gust_std_mps > 0
                                 else "; 0 stands for none when there are no gusts"))

    @property
    def blows(self) -> bool:
        """A mean wind or gusts (either needs the SI model to act: :attr:`Scenario.wind_acts`)."""
        return self.gust_std_mps > 0 or any(self.mean_mps)

    def gust_step(self, tick_s: float) -> tuple[float, float]:
        """(a, b) of the gust update held for one control period: g <- a g + b N(0, 1)."""
        a = math.exp(-tick_s / self.gust_tau_s)
        return a, self.gust_std_mps * math.sqrt(1 - a * a)


@dataclass(frozen=True)
class OriginConfig:
    """[origin]: geodetic position of the local frame's origin (WGS-84): where the formation
    flies on a ground station's map (GLOBAL_POSITION_INT). The default is ArduPilot SITL's
    home, Canberra Model Aircraft Club, so ground stations show something sensible."""

    lat_deg: float = -35.363261
    lon_deg: float = 149.165230
    alt_m: float = 584.0

    def __post_init__(self):
        if not -90.0 <= self.lat_deg <= 90.0:
            raise ConfigError(f"origin.lat_deg={self.lat_deg} must be in [-90, 90] degrees")
        if not -180.0 <= self.lon_deg <= 180.0:
            raise ConfigError(f"origin.lon_deg={self.lon_deg} must be in [-180, 180] degrees")
        if not -500.0 <= self.alt_m <= 9000.0:
            raise ConfigError(f"origin.alt_m={self.alt_m} must be in [-500, 9000] m")


FAULT_KINDS = ("companion-lost", "radio-silent", "motor-off")


@dataclass(frozen=True)
class FaultConfig:
    """One entry of [[faults]]: from time ``t`` (s) until ``until`` (s; none: the end of the
    run), vehicle ``vehicle`` (1-based) suffers ``kind``:

    * ``companion-lost``: its companion is gone; the flight controller flies the bridge's
      failsafe (level, sink slowly) and nothing is broadcast for it;
    * ``radio-silent``: it flies its law and hears the others, nobody hears it;
    * ``motor-off``: zero thrust and torques; its companion runs on and broadcasts.

    ``t = 0`` with ``companion-lost`` is a vehicle never heard."""

    vehicle: int = 1
    t: float = 0.0
    kind: str = "companion-lost"
    until: float | None = None

    def __post_init__(self):
        if self.kind not in FAULT_KINDS:
            raise ConfigError(f"faults.kind={self.kind!r} is not one of {', '.join(FAULT_KINDS)}")
        if self.t < 0:
            raise ConfigError(f"faults.t={self.t} must be >= 0 seconds")
        if self.until is not None and not self.until > self.t:
            raise ConfigError(f"faults.until={self.until} must be later than faults.t={self.t}")


MAX_STEPS = 2**53  # physics steps of a run, or of an output interval: counted exactly in floats and 64-bit ints


@dataclass(frozen=True)
class Scenario:
    name: str = "custom"
    description: str = ""
    duration: float = 60.0
    vehicles: VehiclesConfig = field(default_factory=VehiclesConfig)
    formation: FormationConfig = field(default_factory=FormationConfig)
    topology: TopologyConfig = field(default_factory=TopologyConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    geofence: GeofenceConfig = field(default_factory=GeofenceConfig)
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    law: LawParams = field(default_factory=LawParams)
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    wind: WindConfig = field(default_factory=WindConfig)
    radio: dict = field(default_factory=dict)
    companion: CompanionConfig = field(default_factory=CompanionConfig)
    faults: tuple[FaultConfig, ...] = ()
    origin: OriginConfig = field(default_factory=OriginConfig)
    battery: BatteryConfig = field(default_factory=BatteryConfig)

    def __post_init__(self):
        if not (self.duration > 0 and math.isfinite(self.duration)):
            raise ConfigError(f"duration={self.duration} must be a positive number of seconds")
        tick_s = 1.0 / self.sim.control_rate_hz
        if self.duration < tick_s * (1 - 1e-9):
            raise ConfigError(f"duration={self.duration:g} s is shorter than one control period "
                              f"(1/sim.control_rate_hz = {tick_s:g} s)")
        for k, f in enumerate(self.faults):
            if not 1 <= f.vehicle <= self.vehicles.count:
                raise ConfigError(f"faults[{k}].vehicle={f.vehicle} must be in 1..{self.vehicles.count} "
                                  "(vehicles.count)")
        physics_hz = 1.0 / self.sim.dt
        if self.output.rate_hz > physics_hz * (1 + 1e-9):
            raise ConfigError(f"output.rate_hz={self.output.rate_hz:g} is faster than the physics rate 1/sim.dt="
                              f"{physics_hz:g} Hz: there is no state between two physics steps to sample")
        if self.duration / self.sim.dt > MAX_STEPS:  # (the runners count steps in 64-bit integers)
            raise ConfigError(f"duration={self.duration:g} s is {self.duration / self.sim.dt:.3g} physics steps of "
                              f"sim.dt={self.sim.dt:g} s, more than a run can count ({MAX_STEPS:.3g})")
        if 1.0 / (self.output.rate_hz * self.sim.dt) > MAX_STEPS:
            raise ConfigError(f"output.rate_hz={self.output.rate_hz:g} is a sample every "
                              f"{1.0 / (self.output.rate_hz * self.sim.dt):.3g} physics steps, more than a run can "
                              f"count ({MAX_STEPS:.3g}); a rate below 1/duration samples t = 0 and the end")
        steps = self.reference.yaw_steps
        if steps is not None and steps.hold_s < tick_s * (1 - 1e-9):
            raise ConfigError(f"reference.yaw_steps.hold_s={steps.hold_s:g} s is shorter than one control period "
                              f"(1/sim.control_rate_hz = {tick_s:g} s): the controller could not fly its steps")
        self._refuse_ineffective()
        if len(self.battery.vehicle_initial_pct) > self.vehicles.count:
            raise ConfigError(f"battery.vehicle_initial_pct has {len(self.battery.vehicle_initial_pct)} entries "
                              f"for {self.vehicles.count} vehicles (vehicles.count)")

    def _refuse_ineffective(self) -> None:
        """Refuse two waypoints at one time (exit 2: only one could apply); the settings that
        a resolved scenario ignores are :func:`refuse_ignored`'s."""
        times = sorted(w.t for w in self.reference.waypoints)
        for a, b in zip(times, times[1:]):
            if a == b:
                raise ConfigError(f"reference.waypoints has two waypoints at t={a:g} s (only one could apply)")

    @property
    def timing(self) -> Timing:
        """Physics steps per control period and per output sample (see :class:`Timing`)."""
        dt = self.sim.dt
        steps = int(round(1.0 / (self.sim.control_rate_hz * dt)))
        sample = max(1, int(round(1.0 / (self.output.rate_hz * dt))))
        return Timing(dt, steps, steps * dt, sample)

    @property
    def wind_acts(self) -> bool:
        """Wind is drawn and acts: the SI model (the paper model has no drag) and a wind."""
        return self.dynamics.model == "si" and self.wind.blows

    @property
    def link(self) -> str:
        """The batch engine's link model after ``auto`` (see SimConfig): 'ideal' or 'radio'."""
        if self.sim.link != "auto":
            return self.sim.link
        return "radio" if (self.radio or self.faults) else "ideal"

    def resolve(self) -> "Mission":
        return resolve(self)

    def check_one_run(self, command: str) -> None:
        """Refuse ``sim.runs`` > 1 for ``command``, which writes one run (``sim-bridge batch``
        and the SITL fly one): the seeds of many runs are a sweep's ``seeds`` (docs/sweeps.md)."""
        if self.sim.runs != 1:
            raise ConfigError(f"sim.runs={self.sim.runs}: {command} flies and writes one run; for runs over "
                              f"several seeds use `sim-bridge sweep` with seeds = {self.sim.runs} (docs/sweeps.md)")


# ------------------------------------------------------------------ loading

def builtin_names() -> list[str]:
    d = resources.files("flightcore") / BUILTIN_DIR
    return sorted(p.name[:-5] for p in d.iterdir() if p.name.endswith(".toml"))


def read_text(path: Path, origin: str) -> str:
    """The text of ``path`` (``origin`` names it in the error): a file that is not UTF-8
    text or cannot be read is a ConfigError naming it, not a traceback."""
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{origin} is not UTF-8 text (byte {exc.start}: {exc.reason}); "
                          "a TOML file is expected") from None
    except OSError as exc:
        raise ConfigError(f"{origin}: cannot read it ({exc.strerror or exc})") from None


def _read_toml(text: str, origin: str) -> dict:
    try:
        return tomllib.loads(text)
    except ValueError as exc:  # TOMLDecodeError, or an integer beyond Python's 4300-digit conversion limit
        raise ConfigError(f"{origin} is not valid TOML: {exc}") from exc


def _raw_builtin(name: str) -> dict:
    if name not in builtin_names():
        raise ConfigError(f"scenario {name!r} is neither a file nor a built-in; "
                          f"built-ins: {', '.join(builtin_names())}")
    text = (resources.files("flightcore") / BUILTIN_DIR / f"{name}.toml").read_text()
    return _read_toml(text, f"built-in scenario {name}")


def raw_table(name_or_path: str, _depth: int = 0, _beside: Path | None = None, _builtin: bool = False) -> dict:
    """The merged raw table of a built-in name or a file path, following ``base``.

    A name ending ``.toml`` or naming a regular file is a file (a directory of that name
    does not hide a built-in); a relative ``base`` of a scenario file is looked up in that
    file's directory (``_beside``), not the current one."""
    if _depth > 8:
        raise ConfigError(f"scenario base chain is too deep at {name_or_path!r} (a cycle?)")
    p = Path(name_or_path)
    if _beside is not None and not p.is_absolute():
        p = _beside / p
    if not _builtin and (p.suffix == ".toml" or p.is_file()):
        if not p.is_file():
            raise ConfigError(f"scenario file {str(p)!r} " + ("is a directory" if p.is_dir() else "does not exist")
                              + (f" (base of a scenario file in {str(_beside)!r})" if _beside is not None else ""))
        table = _read_toml(read_text(p, f"scenario file {p}"), f"scenario file {p}")
        table.setdefault("name", p.stem)
        beside: Path | None = p.parent
    else:
        table = _raw_builtin(name_or_path)
        beside = None  # a built-in's base is a built-in (not a file of that name in the working directory)
    base = table.pop("base", None)
    if base is not None:
        if not isinstance(base, str):
            raise ConfigError(f"base={base!r} must be the name of a built-in scenario or a file")
        table = deep_merge(raw_table(base, _depth + 1, beside, _builtin=beside is None), table)
    return table


def builtin(name: str) -> Scenario:
    """The built-in scenario ``name`` (and its base), whatever the working directory holds."""
    return from_table(raw_table(name, _builtin=True))


def _law_from_table(t: dict) -> LawParams:
    t = dict(t)
    if "gravity_mps2" in t:  # (a LawParams field, set from the dynamics by effective_law)
        raise ConfigError(f"law.gravity_mps2={toml_text(t['gravity_mps2'])} is not a setting: the law's g is the "
                          "model's (1 on the paper model, dynamics.gravity_mps2 on the SI model)")
    profile = t.pop("saturation_profile", "uniform")
    if profile not in ("uniform", "halved"):
        raise ConfigError(f"law.saturation_profile={profile!r} must be 'uniform' or 'halved'")
    levels = {}
    for axis, default in (("longitudinal", 0.75), ("lateral", 0.5)):
        v = t.pop(axis, default)
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            v = coerce(v, float, f"law.{axis}")  # (finite: an integer too large for a float is named)
            if v <= 0:
                raise ConfigError(f"law.{axis}={v!r} must be positive")
            levels[axis] = (SaturationLevels.uniform(float(v)) if profile == "uniform"
                            else SaturationLevels.halved(float(v)))
        elif isinstance(v, (list, tuple)) and len(v) == 4:
            levels[axis] = build(SaturationLevels, dict(zip(("m1", "m2", "m3", "m4"), v)), f"law.{axis}")
        else:
            raise ConfigError(f"law.{axis}={v!r} must be one level or a list [M1, M2, M3, M4]")
    base = build(LawParams, t, "law")
    return dataclasses.replace(base, **levels)


def from_table(table: dict) -> Scenario:
    """Typed scenario from a raw (merged) table."""
    t = dict(table)
    law_t = t.pop("law", {})
    if not isinstance(law_t, dict):
        raise ConfigError(f"law must be a table, got {law_t!r}")
    if "radio" in t and not isinstance(t["radio"], dict):
        raise ConfigError(f"radio must be a table, got {t['radio']!r}")
    if "faults" in t and not isinstance(t["faults"], list):
        raise ConfigError(f"faults must be an array of tables ([[faults]]), got {t['faults']!r}")
    ref = t.get("reference")
    if isinstance(ref, dict) and "waypoints" in ref:
        wps = ref["waypoints"]
        if not isinstance(wps, list) or not wps:
            raise ConfigError("reference.waypoints must be a non-empty list of {t, x, y} tables")
    sc = build(Scenario, t, "")
    return dataclasses.replace(sc, law=_law_from_table(law_t))


def apply_overrides(table: dict, overrides: list[str]) -> dict:
    """Apply ``KEY=VALUE`` strings (``--set``) to a raw table, in order."""
    out = deep_merge(table, {})
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set {item!r} must look like KEY=VALUE, e.g. formation.radius=2")
        key, value = item.split("=", 1)
        key = key.strip()
        set_dotted(out, key, parse_value(value.strip(), key))
    return out


@dataclass(frozen=True)
class GivenKeys:
    """The dotted keys the user gave, by layer: ``set_keys`` on the command line (``--set``,
    with their parents and the keys of an inline table), ``file_keys`` in a scenario file's
    own table (not its base's)."""

    set_keys: frozenset = frozenset()
    file_keys: frozenset = frozenset()
    varied: frozenset = frozenset()  # the FEATURE_SWITCHES a sweep's [grid] turns on and off

    def given(self, key: str, decided_by: str) -> bool:
        """``key`` was given where the key ``decided_by`` (the shape, the graph kind, the
        count that makes it useless) could not have overruled it: on the command line, or in
        the file when ``decided_by`` was not changed on the command line (a file's radius under
        a ``--set formation.shape=line-y`` is the file's, as a base's would be). Never when a
        sweep turns ``decided_by`` on and off (:data:`FEATURE_SWITCHES`): a margin for the
        points where the avoidance is on is not ignored because another point turns it off."""
        if decided_by in self.varied:
            return False
        return key in self.set_keys or (key in self.file_keys and decided_by not in self.set_keys)


def _walk_keys(t: dict, prefix: str, keys: set) -> None:
    for k, v in t.items():
        keys.add(prefix + k)
        if isinstance(v, dict):
            _walk_keys(v, prefix + k + ".", keys)


def own_keys(name_or_path: str, overrides: list[str]) -> GivenKeys:
    """The keys the user gave (:class:`GivenKeys`): the ``--set`` keys, their parents and the
    keys inside an inline-table value, and for a scenario file its own table's."""
    pairs = []
    for item in overrides:
        if "=" not in item:
            continue
        key, value = (x.strip() for x in item.split("=", 1))
        try:
            parsed = parse_value(value)
        except ConfigError:
            parsed = None
        pairs.append((key, parsed))
    return given_keys(name_or_path, pairs)


def _setting_keys(settings) -> set[str]:
    """The dotted keys of (key, value) pairs, their parents and the keys inside a table value."""
    keys: set[str] = set()
    for key, value in settings:
        parts = key.split(".")
        keys.update(".".join(parts[:i]) for i in range(1, len(parts) + 1))
        if isinstance(value, dict):  # --set formation={shape="v", radius=2}: its keys given
            _walk_keys(value, key + ".", keys)
    return keys


# keys whose one value turns a feature off, with every setting of it moot there (not a model
# that would fly a setting otherwise, as dynamics.model=paper does wind): a sweep may turn them
# on and off with the feature's settings in [set] (GivenKeys.varied)
FEATURE_SWITCHES = ("safety.min_separation", "geofence.enable", "law.integral_level")
FEATURE_OFF = {"safety.min_separation": 0.0, "geofence.enable": False, "law.integral_level": 0.0}  # each one's off


def _switched(pairs) -> frozenset:
    """The :data:`FEATURE_SWITCHES` that (key, value) pairs (a sweep's [grid] values) set both
    off and on: a grid of only the off value (or only on ones) turns nothing on and off."""
    seen: dict[str, set] = {}
    for key, value in pairs:
        for switch in FEATURE_SWITCHES:
            v = value
            if key != switch:  # the switch inside a table value: [grid] law = [{integral_level = 0, ...}]
                if not (switch.startswith(key + ".") and isinstance(value, dict)):
                    continue
                for part in switch[len(key) + 1:].split("."):
                    v = v.get(part) if isinstance(v, dict) else None
                if v is None:
                    continue
            seen.setdefault(switch, set()).add(v == FEATURE_OFF[switch] and not isinstance(v, str))
    return frozenset(k for k, offs in seen.items() if offs == {True, False})
INTEGRAL_KEYS = ("integral_gain", "observer_rate", "observer_drag")  # the law's, moot at law.integral_level = 0


def given_keys(name_or_path: str, settings, varied=()) -> GivenKeys:
    """:func:`own_keys` of settings given as (dotted key, value) pairs (a sweep spec's
    ``[set]`` and ``[grid]``): each key, its parents and the keys inside a table value;
    ``varied``: a sweep's ``[grid]`` pairs (the :data:`FEATURE_SWITCHES` they set both off and
    on are :attr:`GivenKeys.varied`)."""
    file_keys: set[str] = set()
    p = Path(name_or_path)
    if name_or_path and (p.suffix == ".toml" or p.is_file()):
        origin = f"scenario file {name_or_path}"
        _walk_keys(_read_toml(read_text(p, origin), origin), "", file_keys)
    return GivenKeys(frozenset(_setting_keys(settings)), frozenset(file_keys), _switched(varied))


SPACED_SHAPES = ("line-x", "line-y", "v", "grid")  # the shapes formation.spacing sizes (flightcore.shapes)
SI_ONLY_KEYS = ("wind.mean_mps", "wind.gust_std_mps", "wind.gust_tau_s", "dynamics.mass_kg", "dynamics.inertia_kgm2",
                "dynamics.gravity_mps2", "dynamics.arm_m", "dynamics.yaw_moment_coeff_m", "dynamics.drag_n_per_mps")


def refuse_ignored(sc: Scenario, own: GivenKeys) -> None:
    """Refuse, by name, a setting the user gave (``own``: the ``--set`` keys and a scenario
    file's own table, :func:`own_keys`) that ``sc`` cannot honour: ``sim-bridge batch`` and
    the SITL call it. Values inherited from a base or a built-in are not refused (a base's
    ``formation.radius`` under a shape switched by ``--set`` is the base's), nor are the
    ground station's and the companion's parameter changes (they always carry every
    formation setting)."""
    f, t, v = sc.formation, sc.topology, sc.vehicles
    given = own.given

    if t.kind != "custom":
        if t.edges is not None and given("topology.edges", "topology.kind"):
            raise ConfigError(f"topology.edges is only used with topology.kind='custom' (got {t.kind!r})")
        if t.undirected and given("topology.undirected", "topology.kind"):
            raise ConfigError(f"topology.undirected=true is only used with topology.kind='custom' "
                              f"(got {t.kind!r}: its graph is fixed)")
    if f.slots is not None and f.shape != "custom" and given("formation.slots", "formation.shape"):
        raise ConfigError(f"formation.slots is only used with formation.shape='custom' (got {f.shape!r})")
    if f.offsets is not None and f.shape != "pairwise" and given("formation.offsets", "formation.shape"):
        raise ConfigError(f"formation.offsets is only used with formation.shape='pairwise' (got {f.shape!r})")
    if f.shape not in ("triangle", "polygon") and given("formation.radius", "formation.shape"):
        raise ConfigError(f"formation.radius={f.radius:g} is only used with formation.shape='triangle' or "
                          f"'polygon' (got {f.shape!r})")
    if f.shape not in SPACED_SHAPES and given("formation.spacing", "formation.shape"):
        raise ConfigError(f"formation.spacing={f.spacing:g} is only used with formation.shape="
                          f"{', '.join(repr(x) for x in SPACED_SHAPES)} (got {f.shape!r})")
    if f.shape != "v" and given("formation.angle_deg", "formation.shape"):
        raise ConfigError(f"formation.angle_deg={f.angle_deg:g} is only used with formation.shape='v' "
                          f"(got {f.shape!r})")
    if not sc.safety.on:  # safety.min_separation = 0: the law without the avoidance, its shape unused
        for fld in dataclasses.fields(SafetyConfig):
            if fld.name != "min_separation" and given(f"safety.{fld.name}", "safety.min_separation"):
                raise ConfigError(f"safety.{fld.name} is only used with the collision avoidance on "
                                  "(safety.min_separation > 0; 0 turns it off)")
    if not sc.law.integral_on:  # law.integral_level = 0: the paper's law, no integral term to shape
        for key in INTEGRAL_KEYS:
            if given(f"law.{key}", "law.integral_level"):
                raise ConfigError(f"law.{key} is only used with the integral action on (law.integral_level > 0; "
                                  "0 is the paper's law, without it)")
    if not sc.geofence.enable:  # a fence drawn but not switched on is no fence: not refused, not flown
        for fld in dataclasses.fields(GeofenceConfig):
            if fld.name != "enable" and given(f"geofence.{fld.name}", "geofence.enable"):
                raise ConfigError(f"geofence.{fld.name} is only used with geofence.enable=true (the fence is off: "
                                  "its references are not checked and the law has no fence term)")
    if sc.dynamics.model == "paper":
        for key in SI_ONLY_KEYS:
            if given(key, "dynamics.model"):
                raise ConfigError(f"{key} is only used with dynamics.model='si' (the paper model is normalised, "
                                  "without mass, drag or wind)")
    if given("faults", "duration"):  # (a built-in's faults under a shorter --set duration are the built-in's)
        for k, fault in enumerate(sc.faults):
            if fault.t >= sc.duration:
                raise ConfigError(f"faults[{k}].t={fault.t:g} starts at or after the end of the run "
                                  f"(duration={sc.duration:g} s)")
    if given("reference.waypoints", "duration"):  # (as faults: a built-in's second leg under a shorter run is its own)
        for k, w in enumerate(sc.reference.waypoints):
            if w.t >= sc.duration:
                raise ConfigError(f"reference.waypoints[{k}].t={w.t:g} starts at or after the end of the run "
                                  f"(duration={sc.duration:g} s): it would never apply")
    steps = sc.reference.yaw_steps
    if steps is not None and steps.start_s >= sc.duration and given("reference.yaw_steps", "duration"):
        raise ConfigError(f"reference.yaw_steps.start_s={steps.start_s:g} starts at or after the end of the run "
                          f"(duration={sc.duration:g} s): no step would be flown")
    for key, entries in (("initial_positions", v.initial_positions), ("initial_yaw", v.initial_yaw)):
        if len(entries) > v.count and given(f"vehicles.{key}", "vehicles.count"):
            raise ConfigError(f"vehicles.{key} has {len(entries)} entries for {v.count} vehicles (vehicles.count)")


def load_checked(name_or_path: str, overrides: list[str] | None = None) -> Scenario:
    """:func:`load`, then :func:`refuse_ignored` on the keys the user gave."""
    sc = load(name_or_path, overrides)
    refuse_ignored(sc, own_keys(name_or_path, overrides or []))
    return sc


def load(name_or_path: str, overrides: list[str] | None = None) -> Scenario:
    """Load a built-in scenario or a file, apply ``--set`` overrides, return the typed Scenario."""
    table = apply_overrides(raw_table(name_or_path), overrides or [])
    return from_table(table)


# ------------------------------------------------------------------ resolution

@dataclass(frozen=True)
class Mission:
    """A resolved, checked scenario: everything a runner needs as arrays.

    slots : (N, 4) absolute formation slots (x, y, z offset m, yaw offset rad), CM at 0.
    initial_states : (N, 12) paper-frame states at t = 0.
    ref_t, ref_x, ref_y, ref_z, ref_yaw : piecewise-constant reference schedule.
    """

    scenario: Scenario
    n: int
    leader: int  # 0-based
    graph: graphs.Graph
    stability: graphs.StabilityReport
    slots: np.ndarray
    initial_states: np.ndarray
    ref_t: np.ndarray
    ref_x: np.ndarray
    ref_y: np.ndarray
    ref_z: np.ndarray
    ref_yaw: np.ndarray
    law: LawParams
    lead_scale: float  # N of eq (58), generalised (graphs.leader_scale)
    avoid_range_m: float = 0.0  # distance the avoidance term starts at (m; 0: off): see avoid_range


    def csr(self):
        return self.graph.csr(self.law.consensus_gain, self.law.normalise_consensus)


def _initial_positions(v: VehiclesConfig) -> np.ndarray:
    n = v.count
    given = [tuple(p) + (0.0,) * (3 - len(p)) for p in v.initial_positions[:n]]
    pos = np.zeros((n, 3))
    if given:
        pos[:len(given)] = given
    extra = n - len(given)
    if extra > 0:
        cols = int(math.ceil(math.sqrt(extra)))
        if given:
            g = np.array(given)
            x0, y0 = g[:, 0].min() - v.grid_spacing, g[:, 1].min()
        else:
            x0 = (int(math.ceil(extra / cols)) - 1) * v.grid_spacing / 2
            y0 = -(cols - 1) * v.grid_spacing / 2
        k = np.arange(extra)
        pos[len(given):, 0] = x0 - (k // cols) * v.grid_spacing
        pos[len(given):, 1] = y0 + (k % cols) * v.grid_spacing
    return pos


def _schedule(ref: ReferenceConfig, altitude: float, duration: float):
    times, xs, ys, zs, yaws = [], [], [], [], []
    x = y = 0.0
    z = altitude
    yaw = 0.0
    for k, w in enumerate(sorted(ref.waypoints, key=lambda w: w.t)):
        if w.t < 0:
            raise ConfigError(f"reference.waypoints[{k}].t={w.t} must be >= 0")
        x = w.x if w.x is not None else x
        y = w.y if w.y is not None else y
        z = w.z if w.z is not None else z
        yaw = w.yaw if w.yaw is not None else yaw
        times.append(w.t)
        xs.append(x)
        ys.append(y)
        zs.append(z)
        yaws.append(yaw)
    if ref.yaw_steps is not None:
        s = ref.yaw_steps
        # merge the step profile into the schedule (positions carry over)
        step_times = []
        k = 0
        t = s.start_s
        while t < duration - 1e-9:  # (k hold_s, not a running sum: no step at the end from rounding)
            step_times.append((t, (1.0 if k % 2 == 0 else -1.0) * s.amplitude))
            k += 1
            t = s.start_s + k * s.hold_s
        merged = sorted(set(times) | {st for st, _ in step_times})
        step_t = [st for st, _ in step_times]
        out = []
        for tm in merged:  # the last waypoint and the last step at or before tm (bisect: O(n log n))
            k = max(0, bisect.bisect_right(times, tm) - 1)
            j = bisect.bisect_right(step_t, tm) - 1
            out.append((tm, xs[k], ys[k], zs[k], step_times[j][1] if j >= 0 else yaws[k]))
        times, xs, ys, zs, yaws = map(list, zip(*out))
    if min(zs) <= 0:
        raise ConfigError(f"reference altitude z={min(zs)} must be positive")
    return tuple(np.asarray(a, dtype=float) for a in (times, xs, ys, zs, yaws))


def effective_law(sc: Scenario) -> LawParams:
    """The law a vehicle flies with ``sc``: the SI model's gravity, and the observer's drag
    from the dynamics when ``law.observer_drag`` is not set (the paper model has none)."""
    law = sc.law
    own_drag = 0.0  # the paper model has no drag
    if sc.dynamics.model == "si":
        law = dataclasses.replace(law, gravity_mps2=sc.dynamics.gravity_mps2)
        own_drag = sc.dynamics.drag_n_per_mps / sc.dynamics.mass_kg
    if law.observer_drag is None:
        law = dataclasses.replace(law, observer_drag=own_drag)
    return law


def avoid_range_m(slots: np.ndarray, safety: SafetyConfig) -> float:
    """The distance (m, 3-D) below which the avoidance term acts: ``min_separation +
    margin``, or less when two slots are closer than that, so that a formation at its
    slots never feels the term (it starts a tenth of their clearance inside the closest
    pair of slots). Slots closer than ``safety.min_separation`` cannot be flown with it and
    are refused, naming the pair. 0 with the avoidance off. O(N) to O(N log N) (nearest
    neighbours, :func:`flightcore.metrics.min_separation`, beyond
    :data:`flightcore.metrics.ALL_PAIRS_MAX_N` vehicles)."""
    if not safety.on:
        return 0.0
    reach = safety.min_separation + safety.margin
    if slots.shape[0] < 2:
        return reach
    from .metrics import min_separation

    d, a, b = min_separation(np.asarray(slots, dtype=float)[None, :, :3])
    d_slot = float(d[0])
    if d_slot < safety.min_separation:
        raise SeparationError(
            f"formation slots of vehicles {int(a[0]) + 1} and {int(b[0]) + 1} are {d_slot:.3f} m apart (3-D), "
            f"closer than safety.min_separation={safety.min_separation:g} m: the collision avoidance would "
            "keep them apart (set safety.min_separation=0 to fly without it)")
    return min(reach, safety.min_separation + 0.9 * (d_slot - safety.min_separation))


def resolve(sc: Scenario) -> Mission:
    """Check formation and topology and build arrays. Raises FormationError subclasses."""
    n = sc.vehicles.count
    f = sc.formation
    slots = shapes.make_shape(
        f.shape, n, radius_m=f.radius, spacing_m=f.spacing,
        slots=[list(s) for s in f.slots] if f.slots is not None else None,
        offsets=list(f.offsets) if f.offsets is not None else None, angle_deg=f.angle_deg)
    shapes.check_separation(slots, f.min_separation)
    avoid_range = avoid_range_m(slots, sc.safety)
    leader = sc.vehicles.leader - 1
    t = sc.topology
    graph = graphs.make_topology(t.kind, n, edges=[list(e) for e in t.edges] if t.edges else None,
                                 undirected=t.undirected, leader=leader)
    rep = graphs.check_stable(graph, leader, sc.law.consensus_gain, sc.law.normalise_consensus,
                              sc.law.cm_gain_k, force=t.force,
                              integral_gain=sc.law.integral_gain if sc.law.integral_on else 0.0,
                              altitude_gains=(sc.law.altitude_kd, sc.law.altitude_kp))
    law = effective_law(sc)
    states = np.zeros((n, 12))
    states[:, 0:3] = _initial_positions(sc.vehicles)
    if sc.vehicles.initial_yaw:
        yaw = np.zeros(n)
        k = min(n, len(sc.vehicles.initial_yaw))
        yaw[:k] = sc.vehicles.initial_yaw[:k]
        states[:, 5] = yaw
    ref_t, ref_x, ref_y, ref_z, ref_yaw = _schedule(sc.reference, f.altitude, sc.duration)
    check_geofence(sc.geofence, slots, ref_t, ref_x, ref_y, ref_z, states[:, 0:3])
    scale = graphs.leader_scale(graph, leader, sc.law.consensus_gain, sc.law.normalise_consensus)
    return Mission(sc, n, leader, graph, rep, slots, states, ref_t, ref_x, ref_y, ref_z, ref_yaw,
                   law=law, lead_scale=scale, avoid_range_m=avoid_range)


def check_geofence(fence: GeofenceConfig, slots: np.ndarray, ref_t, ref_x, ref_y, ref_z,
                   initial=None) -> None:
    """Refuse (:class:`GeofenceError`, naming the fence) a reference schedule whose CM
    references, or whose slots about them (reference + slot offset, altitude + slot z),
    are not ``margin`` inside ``fence``, and initial positions outside it. Nothing when
    the fence is off."""
    if not fence.on:
        return
    from . import geofence as gf

    for k in range(len(ref_t)):
        x, y, z = float(ref_x[k]), float(ref_y[k]), float(ref_z[k])
        why = gf.violation(fence, x, y, z)
        if why is not None:
            raise GeofenceError(f"reference at t={float(ref_t[k]):g} s: CM {why}")
        for i in range(slots.shape[0]):
            why = gf.violation(fence, x + float(slots[i, 0]), y + float(slots[i, 1]), z + float(slots[i, 2]))
            if why is not None:
                raise GeofenceError(f"reference at t={float(ref_t[k]):g} s: the slot of vehicle {i + 1} {why}")
    if initial is not None:
        poly = fence.vertices()
        for i in range(initial.shape[0]):
            if gf.signed_distance(poly, float(initial[i, 0]), float(initial[i, 1])) < 0:
                raise GeofenceError(f"vehicle {i + 1} starts at ({initial[i, 0]:g}, {initial[i, 1]:g}) m, "
                                    "outside the geofence")
