"""Formation changes: the verdict before sending, and the PARAM_SETs that make the change.

A change is the six formation parameters of docs/parameters.md. :func:`check` applies them
to the console's scenario as ``--set`` overrides and resolves it with flightcore (shape
consistency, slot separation, topology stability: the linear-zone verdict, fast enough for
every edit); a :class:`~flightcore.errors.FormationError` becomes a refusing
:class:`Verdict` that names the reason. At Apply, :func:`plan` also runs the simulated check
(:func:`sim_bridge.verdict.simulated_check`) on the target from the fleet's live states
(:class:`LiveState`) over the scenario's duration: a formation that does not settle in it
is sent with a warning (``Verdict.warning``), as ``sim-bridge batch`` and ``up`` warn.
Each companion refuses any PARAM_SET after which its own formation would not resolve, and
the console sends one parameter at a time, so :func:`plan` also finds an order in which
every intermediate formation resolves (a search over the subsets of changed parameters).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from flightcore import graphs, scenario as scen, shapes
from flightcore.errors import (ConfigError, FormationError, InconsistentFormation, SeparationError,
                               UnstableTopology)

#: PARAM name -> scenario key, in the order the console tries them
PARAM_KEYS = {
    "FORM_SHAPE": "formation.shape",
    "FORM_RADIUS": "formation.radius",
    "FORM_SPACING": "formation.spacing",
    "TOPO_KIND": "topology.kind",
    "TOPO_NORM": "law.normalise_consensus",
    "CONS_GAIN": "law.consensus_gain",
}

_ERROR_LABELS = ((InconsistentFormation, "inconsistent formation"), (UnstableTopology, "unstable topology"),
                 (SeparationError, "slots too close"), (ConfigError, "invalid"))


@dataclass(frozen=True)
class FormationSettings:
    """The formation parameters the console can change (metres, unitless gain)."""

    shape: str = "triangle"
    radius_m: float = 1.0
    spacing_m: float = 1.0
    topology: str = "cyclic"
    normalise: bool = False
    consensus_gain: float = 1.0

    @classmethod
    def from_scenario(cls, sc: scen.Scenario) -> "FormationSettings":
        return cls(sc.formation.shape, sc.formation.radius, sc.formation.spacing, sc.topology.kind,
                   bool(sc.law.normalise_consensus), sc.law.consensus_gain)

    def param_values(self) -> dict[str, float]:
        """PARAM name -> the REAL32 value a companion expects (indices for the enumerations)."""
        return {"FORM_SHAPE": float(shapes.SHAPES.index(self.shape)), "FORM_RADIUS": float(self.radius_m),
                "FORM_SPACING": float(self.spacing_m), "TOPO_KIND": float(graphs.TOPOLOGY_KINDS.index(self.topology)),
                "TOPO_NORM": 1.0 if self.normalise else 0.0, "CONS_GAIN": float(self.consensus_gain)}

    def with_param(self, name: str, value: float) -> "FormationSettings":
        """These settings with one PARAM value (as echoed by a companion) applied."""
        if not math.isfinite(value):
            return self
        if name == "FORM_SHAPE" and 0 <= int(value) < len(shapes.SHAPES):
            return dataclasses.replace(self, shape=shapes.SHAPES[int(value)])
        if name == "TOPO_KIND" and 0 <= int(value) < len(graphs.TOPOLOGY_KINDS):
            return dataclasses.replace(self, topology=graphs.TOPOLOGY_KINDS[int(value)])
        if name == "FORM_RADIUS":
            return dataclasses.replace(self, radius_m=float(value))
        if name == "FORM_SPACING":
            return dataclasses.replace(self, spacing_m=float(value))
        if name == "TOPO_NORM":
            return dataclasses.replace(self, normalise=bool(value))
        if name == "CONS_GAIN":
            return dataclasses.replace(self, consensus_gain=float(value))
        return self

    def overrides(self) -> list[str]:
        return [f'formation.shape="{self.shape}"', f"formation.radius={self.radius_m!r}",
                f"formation.spacing={self.spacing_m!r}", f"topology.kind=\"{self.topology}\"",
                f"law.normalise_consensus={'true' if self.normalise else 'false'}",
                f"law.consensus_gain={self.consensus_gain!r}"]


@dataclass(frozen=True)
class Verdict:
    """Whether a formation resolves; ``text`` says why (stability reason or the error).

    ``settling_s`` is the linear-zone estimate; ``check`` the simulated check's line (at
    Apply only) and ``warning`` its warning when the formation does not settle in it;
    ``figures`` the preview's figures on one line (min separation, peak tilt, settling,
    fence) and ``confirm`` why the change needs a second confirmation ("" when it is safe)."""

    ok: bool
    text: str
    settling_s: float = math.inf
    check: str = ""
    warning: str = ""
    figures: str = ""
    confirm: str = ""


@dataclass(frozen=True)
class LiveState:
    """What the simulated check starts from at Apply: ``states`` (N, 12) paper frame (None:
    the scenario's initial states), the fleet's clock ``now_s`` and the CM reference the
    vehicles track (None: the scenario's at ``now_s``)."""

    states: np.ndarray | None = None
    now_s: float | None = None
    cm_reference: tuple[float, float] | None = None
    altitude_m: float | None = None  # a CM waypoint's altitude (None: the schedule's)


@dataclass(frozen=True)
class FormationContext:
    """What the verdict is computed against: the console's scenario and the fleet size."""

    scenario: str = "paper-cyclic"
    overrides: tuple[str, ...] = ()
    vehicles: int | None = None  # None: the scenario's count

    def all_overrides(self, settings: FormationSettings) -> list[str]:
        out = list(self.overrides)
        if self.vehicles is not None:
            out.append(f"vehicles.count={self.vehicles}")
        return out + settings.overrides()

    def base(self) -> FormationSettings:
        sc = scen.load(self.scenario, list(self.overrides))
        return FormationSettings.from_scenario(sc)


def _mission(ctx: FormationContext, settings: FormationSettings):
    return scen.load(ctx.scenario, ctx.all_overrides(settings)).resolve()


def simulate(ctx: FormationContext, settings: FormationSettings, live: LiveState | None = None):
    """The simulated check of ``settings`` (:class:`sim_bridge.verdict.SimulatedCheck`):
    from the live states when every vehicle has been heard, else from the scenario's
    initial states; the reference held as the fleet tracks it now. Raises FormationError
    if the settings do not resolve."""
    from sim_bridge import verdict as simcheck  # numba kernels: loaded at the first Apply only

    mission = _mission(ctx, settings)
    rate = simcheck.PREVIEW_OUTPUT_RATE_HZ
    if live is not None and live.states is not None and np.shape(live.states) == (mission.n, 12):
        held = simcheck.live_mission(mission, live.now_s, live.cm_reference, live.altitude_m)
        return simcheck.simulated_check(held, live.states, start="from the live states", output_rate_hz=rate)
    start = "from the scenario's initial states" + (" (not every vehicle heard yet)" if live is not None else "")
    return simcheck.simulated_check(mission, start=start, output_rate_hz=rate)


def confirm_reason(chk) -> str:
    """Why a preview (:class:`sim_bridge.verdict.SimulatedCheck`) needs a second
    confirmation before anything is sent; "" when it is safe."""
    return chk.unsafe_reason


def with_preview(verdict: Verdict, chk) -> Verdict:
    """``verdict`` with the simulated check's line, warning, figures and confirmation reason."""
    return dataclasses.replace(verdict, check=chk.brief, warning=chk.warning or "", figures=chk.figures_line,
                               confirm=confirm_reason(chk))


def check(ctx: FormationContext, settings: FormationSettings) -> Verdict:
    """Resolve the scenario with ``settings``; never raises for a user's bad choice."""
    try:
        mission = _mission(ctx, settings)
    except FormationError as exc:
        label = next((lab for cls, lab in _ERROR_LABELS if isinstance(exc, cls)), "refused")
        return Verdict(False, f"{label}: {exc}")
    n = mission.n
    shape = f"{settings.shape} of {n}"
    return Verdict(True, f"consistent {shape}; {mission.stability.reason}", mission.stability.settling_time_s)


@dataclass(frozen=True)
class Plan:
    """The verdict on the target settings and, if it is ok, the PARAM_SETs in a safe order."""

    verdict: Verdict
    sets: tuple[tuple[str, float], ...] = ()
    note: str = ""
    pending: bool = False  # the console waits for the second confirmation of an unsafe preview

    @property
    def ok(self) -> bool:
        return self.verdict.ok and bool(self.sets)


def plan(ctx: FormationContext, current: FormationSettings, target: FormationSettings,
         live: LiveState | None = None, simulated: bool = True) -> Plan:
    """PARAM_SETs taking every vehicle from ``current`` to ``target`` one parameter at a time,
    each intermediate formation resolving; nothing to send when the verdict refuses. With
    ``simulated``, a change that will be sent also gets the simulated check from ``live``
    (``Verdict.check``, ``Verdict.warning``): a warning, never a refusal."""
    verdict = check(ctx, target)
    if not verdict.ok:
        return Plan(verdict, (), "nothing sent")
    now, want = current.param_values(), target.param_values()
    changed = [k for k in PARAM_KEYS if now[k] != want[k]]
    if not changed:
        return Plan(verdict, (), "no parameter changes")
    order = _safe_order(ctx, current, target, changed)
    if order is None:
        return Plan(Verdict(False, f"{verdict.text}; but no order of single-parameter changes keeps every "
                                   f"intermediate formation valid: change {', '.join(changed)} in smaller steps"),
                    (), "nothing sent")
    if simulated:
        verdict = with_preview(verdict, simulate(ctx, target, live))
    return Plan(verdict, tuple((k, want[k]) for k in order), f"order {' > '.join(order)}")


def _apply(settings: FormationSettings, names, want: dict) -> FormationSettings:
    for k in names:
        settings = settings.with_param(k, want[k])
    return settings


def _safe_order(ctx, current, target, changed) -> list[str] | None:
    """Depth-first over subsets of ``changed``: each prefix must resolve. Memoised."""
    want = target.param_values()
    ok_cache: dict[frozenset, bool] = {frozenset(changed): True}

    def valid(done: frozenset) -> bool:
        if done not in ok_cache:
            ok_cache[done] = check(ctx, _apply(current, sorted(done, key=list(PARAM_KEYS).index), want)).ok
        return ok_cache[done]

    dead: set[frozenset] = set()

    def search(done: frozenset, path: list[str]) -> list[str] | None:
        if len(done) == len(changed):
            return path
        for k in changed:
            if k in done:
                continue
            nxt = done | {k}
            if nxt in dead or not valid(nxt):
                continue
            got = search(nxt, path + [k])
            if got is not None:
                return got
            dead.add(nxt)
        return None

    return search(frozenset(), [])


__all__ = ["PARAM_KEYS", "FormationSettings", "FormationContext", "LiveState", "Verdict", "Plan", "check",
           "confirm_reason", "plan", "simulate", "with_preview"]
