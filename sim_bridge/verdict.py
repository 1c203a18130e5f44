"""The verdict checked against the nonlinear flight (docs/reproduction.md, "The stability verdict").

:func:`flightcore.scenario.resolve` gives the **linear** verdict: the closed-loop roots of
the consensus modes, pure maths, with a settling figure 4 / |Re| that only holds once no
saturation is active. :func:`simulated_check` flies the scenario with the batch engine
(:func:`sim_bridge.batch.simulate`, the same law and dynamics as every flight) before the
flight and measures when it really settles:

* the **nominal** scenario: the ideal link (every vehicle knows the others' measured states
  at every control period), no sensor noise, no wind, no ``[[faults]]``, one run; the
  scenario's own control rate (the law is sampled as in the flight: the n = 7 case of
  issue 17 ends 0.49 m off at 100 Hz and 0.10 m off at 25 Hz), one RK4 step per control
  period of at most :data:`CHECK_MAX_STEP_S` (instead of 1 ms; the law, not the physics,
  is most of the cost), samples kept at :data:`CHECK_OUTPUT_RATE_HZ`;
* from the scenario's initial states (batch, ``sim-bridge serve`` / ``up``), or from the
  live states the console has heard (its Apply; :func:`live_mission` holds the reference);
* over a window of the scenario's duration.

**Settled** (:func:`settling`): from some time T to the end of the window, at every sample,
the distance error (:func:`flightcore.metrics.distance_error` over the run's metric pairs,
:func:`sim_bridge.runmetrics.mission_pairs`) is below :data:`SETTLE_DISTANCE_TOL_M` and the
centre of mass is within :data:`SETTLE_CM_TOL_M` of its reference. T is searched from the
last change of the horizontal CM reference inside the window (0 without one), and the
settling time is T minus that change. A formation that is not settled at the end of the
window "does not settle within the run".

**The preview** (the console's Apply and Go, ``sim-bridge preview``; docs/groundstation.md):
the same run from the live states, sampled at :data:`PREVIEW_OUTPUT_RATE_HZ`, also gives the
closest approach of two vehicles (3-D), the peak tilt and, with a ``[geofence]``,
``fence_ok``: every sample of every vehicle inside the polygon and under its ceiling
(:func:`fence_holds`; None without a fence). A closest approach below ``safety.min_separation``
(:data:`PREVIEW_SEPARATION_OFF_M` with the avoidance off) makes it unsafe
(:attr:`SimulatedCheck.safe`): the console asks a second confirmation, the CLI exits 1.

Policy (:data:`POLICY`): a scenario that does not settle within its duration is **warned
about**, not refused: both numbers are printed, written to summary.json and shown by the
console, and the flight goes ahead. Refusal (a :class:`~flightcore.errors.FormationError`
subclass, exit status 2, ``topology.force`` to override) stays reserved for what no
duration fixes: a linear-zone unstable or marginal topology, a vehicle that never hears
the leader, inconsistent or too-close slots.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from flightcore import graphs, metrics
from flightcore.companion_settings import CompanionConfig
from flightcore.scenario import Mission, NoiseConfig, SafetyConfig, WindConfig

from . import batch, runmetrics

SETTLE_DISTANCE_TOL_M = runmetrics.SETTLING_TOL_M  # 0.05 m, the same as summary.json's settling_s
SETTLE_CM_TOL_M = 0.05  # m, CM distance from its reference
CHECK_OUTPUT_RATE_HZ = 2.0  # samples per simulated second kept by the check
CHECK_MAX_STEP_S = 0.01  # s, longest RK4 step of the check (one per 100 Hz control period)
CHECK_SAMPLE_BUDGET = 500_000  # vehicle-samples the check keeps (64 MB); fewer samples above it
CHECK_MAX_WINDOW_S = 600.0  # s past the last CM reference change that the check flies by default
CHECK_MAX_VEHICLES = 1000  # larger fleets are not simulated by the check (the verdict says so)
PREVIEW_OUTPUT_RATE_HZ = 20.0  # samples per simulated second of the preview (min separation, tilt)
#: the separation a preview is held to when the collision avoidance is off (safety.min_separation = 0):
#: the avoidance's default, so turning it off does not turn the preview's warning off
PREVIEW_SEPARATION_OFF_M = SafetyConfig().min_separation
POLICY = "warn"  # not settling within the run is a warning, never a refusal (module docstring)
_loaded = False  # a check in this process has loaded the compiled kernels


def horizontal_change_times(mission: Mission, until_s: float | None = None) -> list[float]:
    """Times (s, ascending) at which the CM reference (x, y) changes, before ``until_s``."""
    out = []
    for k in range(1, len(mission.ref_t)):
        if mission.ref_x[k] != mission.ref_x[k - 1] or mission.ref_y[k] != mission.ref_y[k - 1]:
            t = float(mission.ref_t[k])
            if until_s is None or t < until_s:
                out.append(t)
    return out


@dataclass(frozen=True)
class Settling:
    """When a sampled run settles (module docstring): ``settled_at_s`` (nan: not settled at
    the end), ``from_s`` (the last horizontal reference change, 0 without one), and the
    errors at every sample (m)."""

    t: np.ndarray
    distance_error_m: np.ndarray
    cm_error_m: np.ndarray
    settled_at_s: float
    from_s: float
    distance_tol_m: float
    cm_tol_m: float

    @property
    def settled(self) -> bool:
        return math.isfinite(self.settled_at_s)

    @property
    def settling_s(self) -> float:
        """Seconds after ``from_s`` (nan when not settled)."""
        return self.settled_at_s - self.from_s if self.settled else math.nan


def settling(mission: Mission, t: np.ndarray, states: np.ndarray, distance_tol_m: float = SETTLE_DISTANCE_TOL_M,
             cm_tol_m: float = SETTLE_CM_TOL_M, pairs: metrics.PairSet | None = None) -> Settling:
    """Settling of one sampled run: t (S,), states (S, N, 12). Non-finite samples are unsettled."""
    pairs = runmetrics.mission_pairs(mission) if pairs is None else pairs
    pos = states[..., 0:2]
    derr = metrics.distance_error(pos, mission.slots[:, :2], pairs)
    k = np.clip(np.searchsorted(mission.ref_t, t, side="right") - 1, 0, len(mission.ref_t) - 1)
    ref = np.stack([mission.ref_x[k], mission.ref_y[k]], axis=-1)
    cmerr = np.hypot(*(metrics.centre_of_mass(pos) - ref).T)
    changes = horizontal_change_times(mission, float(t[-1]))
    t_from = changes[-1] if changes else 0.0
    worst = np.maximum(derr / distance_tol_m, cmerr / cm_tol_m)  # below 1: both inside their tolerance
    at = metrics.settling_time(t, worst, 1.0, t_from)
    return Settling(t, derr, cmerr, at, t_from, distance_tol_m, cm_tol_m)


def check_mission(mission: Mission, window_s: float, n_samples_max: int | None = None,
                  output_rate_hz: float = CHECK_OUTPUT_RATE_HZ) -> Mission:
    """The nominal copy of ``mission`` the check flies (module docstring), sampled at
    ``output_rate_hz`` (fewer samples above the budget)."""
    sc = mission.scenario
    period = 1.0 / sc.sim.control_rate_hz
    dt = max(sc.sim.dt, period / math.ceil(period / CHECK_MAX_STEP_S - 1e-9))
    budget = CHECK_SAMPLE_BUDGET if n_samples_max is None else n_samples_max
    rate = min(float(output_rate_hz), budget / max(1.0, mission.n * window_s))
    default = CompanionConfig()
    companion = dataclasses.replace(sc.companion, **{k: getattr(default, k) for k in batch.BROADCAST_SETTINGS
                                                     if k != "leader_failover"})
    sim = dataclasses.replace(sc.sim, dt=dt, link="ideal", runs=1)
    sc2 = dataclasses.replace(sc, sim=sim, output=dataclasses.replace(sc.output, rate_hz=rate), radio={},
                              faults=(), noise=NoiseConfig(), wind=WindConfig(), companion=companion)
    return dataclasses.replace(mission, scenario=sc2)


def live_mission(mission: Mission, now_s: float | None, cm_reference: tuple[float, float] | None,
                 altitude_m: float | None = None) -> Mission:
    """``mission`` with its reference held from now on: the CM reference ``cm_reference``
    (x, y m; None: the schedule's at ``now_s``), altitude ``altitude_m`` (m up; None: the
    schedule's) and heading the schedule's at ``now_s`` (None: t = 0). The console's check
    (and a CM waypoint's preview) starts from the live states with it."""
    t = 0.0 if now_s is None or not math.isfinite(now_s) else float(now_s)
    k = max(0, int(np.searchsorted(mission.ref_t, t, side="right")) - 1)
    x, y = (float(mission.ref_x[k]), float(mission.ref_y[k])) if cm_reference is None else map(float, cm_reference)
    one = lambda v: np.array([float(v)])  # noqa: E731
    z = mission.ref_z[k] if altitude_m is None else altitude_m
    return dataclasses.replace(mission, ref_t=one(0.0), ref_x=one(x), ref_y=one(y), ref_z=one(z),
                               ref_yaw=one(mission.ref_yaw[k]))


@dataclass(frozen=True)
class SimulatedCheck:
    """The simulated check of a scenario beside its linear verdict (all times in s, errors m).

    ``simulated`` is False when the check did not run (``text`` says why); ``settled``,
    ``settling_s`` (after ``from_s``; nan when not settled) and ``settled_at_s`` follow
    :func:`settling` over ``window_s``; ``linear_settling_s`` is the linear-zone estimate
    4 / |Re| (inf when the linear verdict is not stable); ``wall_s`` the wall time of the
    check and ``load_s`` that of loading (or compiling) the kernels before it, which only
    the first check in a process pays (a one-tick simulation, timed on its own)."""

    simulated: bool
    settled: bool
    settling_s: float
    settled_at_s: float
    from_s: float
    window_s: float
    distance_error_end_m: float
    cm_error_end_m: float
    finite: bool
    linear_stable: bool
    linear_settling_s: float
    start: str
    dt_s: float
    control_rate_hz: float
    output_rate_hz: float
    wall_s: float
    text: str
    load_s: float = 0.0
    #: the preview's figures (docs/groundstation.md, "Preview before Apply"): the closest
    #: approach of two vehicles over the run (m, 3-D centre to centre, on the samples), when
    #: and which pair (1-based vehicle numbers), the largest tilt of any vehicle (deg), and
    #: the separation the run is held to (safety.min_separation, PREVIEW_SEPARATION_OFF_M
    #: when the avoidance is off)
    min_separation_m: float = math.inf
    min_separation_at_s: float = math.nan
    min_separation_pair: tuple[int, int] | None = None
    peak_tilt_deg: float = math.nan
    separation_limit_m: float = PREVIEW_SEPARATION_OFF_M
    #: whether every vehicle stays inside the geofence over the run: None while no fence is
    #: configured (there is no [geofence] yet; the fence check goes here, see fence_text)
    fence_ok: bool | None = None
    #: the run's duration when the check flew less of it (check_window_s); nan: all of it
    run_s: float = math.nan

    @property
    def separation_ok(self) -> bool | None:
        """Whether the prediction keeps every pair at least ``separation_limit_m`` apart
        (None: not simulated; False for a run that diverges)."""
        if not self.simulated:
            return None
        return bool(self.finite and self.min_separation_m >= self.separation_limit_m)

    @property
    def safe(self) -> bool:
        """Nothing the preview predicts needs a second confirmation: the separation holds
        (or was not simulated) and the fence holds (or there is none)."""
        return self.separation_ok is not False and self.fence_ok is not False

    @property
    def unsafe_reason(self) -> str:
        """Why the prediction needs a second confirmation before the change is sent ("":
        it is :attr:`safe`)."""
        why = []
        if self.separation_ok is False:
            if not self.finite:
                why.append("the formation diverges in the preview")
            else:
                a, b = self.min_separation_pair or (0, 0)
                why.append(f"vehicles {a} and {b} are predicted {self.min_separation_m:.2f} m apart at "
                           f"t = {self.min_separation_at_s:.1f} s, closer than {self.separation_limit_m:g} m")
        if self.fence_ok is False:
            why.append("a vehicle is predicted outside the geofence")
        return "; ".join(why)

    @property
    def fence_text(self) -> str:
        return {None: "no fence", True: "holds", False: "BROKEN"}[self.fence_ok]

    def figures(self) -> list[tuple[str, str]]:
        """The preview's figures as (label, value) lines, for the console and the CLI."""
        if not self.simulated:
            return [("simulated", self.text)]
        if self.min_separation_pair is None:
            sep = "n/a (fewer than two vehicles)"
        else:
            a, b = self.min_separation_pair
            sep = (f"{self.min_separation_m:.2f} m (vehicles {a} and {b} at t = {self.min_separation_at_s:.1f} s; "
                   f"limit {self.separation_limit_m:g} m{'' if self.separation_ok else ': BROKEN'})")
        settle = (f"{self.settling_s:.1f} s" if self.settled else
                  "diverges" if not self.finite else f"does not settle within {self.window_s:g} s")
        return [("min separation", sep), ("peak tilt", f"{self.peak_tilt_deg:.1f} deg"),
                ("settling", settle), ("fence", self.fence_text)]

    @property
    def figures_line(self) -> str:
        """The figures on one line (the console's panel and event log)."""
        return "; ".join(f"{k} {v}" for k, v in self.figures())

    @property
    def warning(self) -> str | None:
        """The warning the apps print when the formation does not settle within the run."""
        if not self.simulated or self.settled:
            return None
        lin = (f"linear-zone estimate ~{graphs.seconds_text(self.linear_settling_s)} s" if self.linear_stable
               else "linear verdict: refused, flown with topology.force")
        if not self.finite:
            return f"the formation diverges in the simulated check ({lin})"
        span = (f"the first {self.window_s:g} s of the {self.run_s:g} s run" if self.run_s > self.window_s
                else f"the {self.window_s:g} s run")
        return (f"the formation does not settle within {span} in the simulated check "
                f"(at the end: distance error {self.distance_error_end_m:.3f} m, CM error "
                f"{self.cm_error_end_m:.3f} m; {lin})")

    @property
    def brief(self) -> str:
        """One short line for the console: the outcome without the tolerances."""
        head = f"simulated check ({self.window_s:g} s, {self.start})"
        if not self.simulated:
            return self.text
        if not self.finite:
            return f"{head}: diverges"
        if not self.settled:
            return (f"{head}: does NOT settle (at the end: distance error {self.distance_error_end_m:.2f} m, "
                    f"CM error {self.cm_error_end_m:.2f} m; tolerance {SETTLE_DISTANCE_TOL_M:g} m)")
        origin = "the start" if self.from_s == 0 else f"the reference change at t = {self.from_s:g} s"
        return f"{head}: settles {self.settling_s:.1f} s after {origin}"

    def as_dict(self) -> dict:
        """summary.json's ``simulated_check`` (nan and inf as null)."""

        def f(x):
            return float(x) if math.isfinite(x) else None

        return {"simulated": self.simulated, "settled": self.settled, "settling_s": f(self.settling_s),
                "settled_at_s": f(self.settled_at_s), "from_s": self.from_s, "window_s": self.window_s,
                "distance_error_end_m": f(self.distance_error_end_m), "cm_error_end_m": f(self.cm_error_end_m),
                "finite": self.finite, "linear_stable": self.linear_stable,
                "linear_settling_s": f(self.linear_settling_s),
                "tolerance_distance_m": SETTLE_DISTANCE_TOL_M, "tolerance_cm_m": SETTLE_CM_TOL_M,
                "start": self.start, "link": "ideal", "dt_s": self.dt_s, "control_rate_hz": self.control_rate_hz,
                "output_rate_hz": self.output_rate_hz, "policy": POLICY, "wall_s": self.wall_s,
                "kernel_load_s": self.load_s,
                "min_separation_m": f(self.min_separation_m), "min_separation_at_s": f(self.min_separation_at_s),
                "min_separation_pair": (list(self.min_separation_pair) if self.min_separation_pair else None),
                "separation_limit_m": self.separation_limit_m, "separation_ok": self.separation_ok,
                "peak_tilt_deg": f(self.peak_tilt_deg), "fence_ok": self.fence_ok, "safe": self.safe,
                "unsafe_reason": self.unsafe_reason,
                "text": self.text, "warning": self.warning}


def _linear_text(rep: graphs.StabilityReport) -> str:
    if not rep.stable:
        return "the linear verdict refuses this topology (flown with topology.force)"
    return f"linear-zone estimate ~{graphs.seconds_text(rep.settling_time_s)} s (4/|Re|, saturation not counted)"


def separation_limit_m(mission: Mission) -> float:
    """The separation a preview holds the run to: ``safety.min_separation``, or
    :data:`PREVIEW_SEPARATION_OFF_M` when the collision avoidance is off."""
    sf = mission.scenario.safety
    return float(sf.min_separation) if sf.on else PREVIEW_SEPARATION_OFF_M


def fence_holds(fence, states: np.ndarray) -> bool | None:
    """Every sample of every vehicle (``states`` (S, N, 12), paper frame) inside ``fence``'s
    polygon (:func:`flightcore.geofence.inside`'s crossing rule, vectorised over the
    samples) and under its ceiling; None
    when the fence is off. The margin is the law's business: this asks whether the fence
    itself holds."""
    if not fence.on:
        return None
    poly = np.asarray(fence.vertices(), dtype=float)
    x, y, z = states[..., 0].ravel(), states[..., 1].ravel(), states[..., 2].ravel()
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y)) and np.all(np.isfinite(z))):
        return False
    inside = np.zeros(x.shape, dtype=bool)
    for (x1, y1), (x2, y2) in zip(poly, np.roll(poly, -1, axis=0)):
        crosses = (y1 > y) != (y2 > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            xc = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
        inside ^= crosses & (x < xc)
    return bool(np.all(inside) and np.all(z <= fence.alt_max))


def _closest_and_tilt(t: np.ndarray, states: np.ndarray):
    """(min separation m, at s, (i, j) 1-based or None, peak tilt deg) over samples (S, N, 12)."""
    d, i, j = metrics.min_separation(states[..., 0:3])
    fin = np.where(np.isfinite(d), d, np.inf)
    k = int(np.argmin(fin))
    pair = None if i[k] < 0 else (int(i[k]) + 1, int(j[k]) + 1)
    cos_tilt = np.cos(states[..., 3]) * np.cos(states[..., 4])
    tilt = np.degrees(np.arccos(np.clip(cos_tilt, -1.0, 1.0)))
    peak = float(np.nanmax(tilt)) if np.any(np.isfinite(tilt)) else math.nan
    return float(fin[k]), float(t[k]), pair, peak


def check_window_s(mission: Mission) -> float:
    """How much of the run the simulated check flies by default: all of it, up to
    :data:`CHECK_MAX_WINDOW_S` past the last change of the CM reference (a day-long console
    session, ``--duration 86400``, is checked over its first 600 s, not flown for a day
    before its clock starts)."""
    last_change = float(np.max(mission.ref_t)) if len(mission.ref_t) else 0.0
    return min(float(mission.scenario.duration), max(last_change, 0.0) + CHECK_MAX_WINDOW_S)


def simulated_check(mission: Mission, initial_states: np.ndarray | None = None, window_s: float | None = None,
                    start: str = "from the initial states",
                    output_rate_hz: float = CHECK_OUTPUT_RATE_HZ) -> SimulatedCheck:
    """Fly the nominal ``mission`` for ``window_s`` (default: its duration) from
    ``initial_states`` ((N, 12), default the mission's) and compare with its linear verdict;
    the preview's figures (closest approach, peak tilt) on samples at ``output_rate_hz``
    (the console and ``sim-bridge preview``: :data:`PREVIEW_OUTPUT_RATE_HZ`).
    Never raises for a scenario that resolved; ValueError for states of the wrong shape."""
    rep = mission.stability
    run_s = float(mission.scenario.duration)
    window = float(check_window_s(mission) if window_s is None else window_s)
    if not (window > 0 and math.isfinite(window)):
        raise ValueError(f"window_s={window_s!r} must be a positive number of seconds")
    lin_s = rep.settling_time_s if rep.stable else math.inf
    cm = check_mission(mission, window, output_rate_hz=output_rate_hz)
    csc = cm.scenario
    common: dict[str, Any] = dict(
        separation_limit_m=separation_limit_m(mission),
        from_s=0.0, window_s=window, run_s=run_s if run_s > window else math.nan, linear_stable=rep.stable,
        linear_settling_s=lin_s, start=start,
        dt_s=csc.sim.dt, control_rate_hz=csc.sim.control_rate_hz, output_rate_hz=csc.output.rate_hz)
    if mission.n > CHECK_MAX_VEHICLES:
        return SimulatedCheck(False, False, math.nan, math.nan, distance_error_end_m=math.nan,
                              cm_error_end_m=math.nan, finite=True, wall_s=0.0,
                              text=(f"simulated check skipped: {mission.n} vehicles is more than "
                                    f"{CHECK_MAX_VEHICLES}; {_linear_text(rep)}"), **common)
    states0 = None
    if initial_states is not None:
        states0 = np.asarray(initial_states, dtype=float)
        if states0.shape != (mission.n, 12):
            raise ValueError(f"initial_states has shape {states0.shape}; expected ({mission.n}, 12)")
        states0 = states0[None]
    global _loaded
    load = 0.0
    if not _loaded:
        t0 = time.perf_counter()
        batch.simulate(cm, duration=1.0 / csc.sim.control_rate_hz, initial_states=states0, runs=1, record=False)
        load, _loaded = time.perf_counter() - t0, True
    wall0 = time.perf_counter()
    with np.errstate(all="ignore"):  # a forced unstable topology may diverge: reported, not raised
        res = batch.simulate(cm, duration=window, initial_states=states0, runs=1)
        st = settling(cm, res.t, res.states[:, 0])
        sep, sep_t, pair, tilt = _closest_and_tilt(res.t, res.states[:, 0])
    wall = time.perf_counter() - wall0
    finite = bool(np.all(np.isfinite(res.states)))
    d_end, c_end = float(st.distance_error_m[-1]), float(st.cm_error_m[-1])
    span = f"{window:g} s" if window >= run_s else f"the first {window:g} s of the {run_s:g} s run"
    head = f"simulated check (nonlinear, ideal link, {start}, {span})"
    origin = "the start" if st.from_s == 0 else f"the reference change at t = {st.from_s:g} s"
    tols = f"distance error < {SETTLE_DISTANCE_TOL_M:g} m and CM error < {SETTLE_CM_TOL_M:g} m"
    if st.settled and st.settling_s == 0:
        text = f"{head}: settled from {origin} to the end ({tols}); {_linear_text(rep)}"
    elif st.settled:
        text = (f"{head}: settles {st.settling_s:.1f} s after {origin} ({tols} from t = {st.settled_at_s:.1f} s "
                f"to the end); {_linear_text(rep)}")
    elif not finite:
        bad = np.nonzero(~np.isfinite(res.states[:, 0]).all(axis=(1, 2)))[0]
        text = (f"{head}: diverges (non-finite states by t = {res.t[bad[0]]:.1f} s); {_linear_text(rep)}")
    else:
        text = (f"{head}: does not settle within the run: at t = {window:g} s the distance error is "
                f"{d_end:.3f} m and the CM error {c_end:.3f} m (tolerances {SETTLE_DISTANCE_TOL_M:g} m, "
                f"{SETTLE_CM_TOL_M:g} m); {_linear_text(rep)}")
    common["from_s"] = st.from_s
    return SimulatedCheck(True, st.settled, st.settling_s, st.settled_at_s, distance_error_end_m=d_end,
                          cm_error_end_m=c_end, finite=finite, wall_s=wall, text=text, load_s=load,
                          min_separation_m=sep, min_separation_at_s=sep_t, min_separation_pair=pair,
                          peak_tilt_deg=tilt, fence_ok=fence_holds(mission.scenario.geofence, res.states[:, 0]),
                          **common)


__all__ = ["SETTLE_DISTANCE_TOL_M", "SETTLE_CM_TOL_M", "CHECK_OUTPUT_RATE_HZ", "CHECK_MAX_STEP_S",
           "CHECK_SAMPLE_BUDGET", "CHECK_MAX_VEHICLES", "POLICY",
           "PREVIEW_OUTPUT_RATE_HZ", "PREVIEW_SEPARATION_OFF_M", "Settling", "SimulatedCheck",
           "check_mission", "horizontal_change_times", "live_mission", "separation_limit_m", "settling",
           "simulated_check"]
