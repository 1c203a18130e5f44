"""Parameter sweeps: a grid of scenario keys x seeds, one row of metrics per run.

A sweep spec is a TOML file (docs/sweeps.md)::

    scenario = "paper-cyclic"        # built-in name or scenario file (relative to the spec)
    seeds = 8                        # seeds 0..7 (or a list of seeds)
    [set]                            # fixed overrides, any --set key
    duration = 60.0
    [grid]                           # dotted keys -> lists; every combination is run
    "radio.loss" = [0, 0.1, 0.3]
    "topology.kind" = ["chain", "cyclic"]

:func:`load_spec` checks the spec, :func:`plan` expands and validates every grid point's
scenario (before anything runs) and groups the runs into tasks, :func:`run_task` runs one
task (locally or on a Dask worker, :mod:`sim_bridge.sweep_exec`), and
:mod:`sim_bridge.sweep_io` writes runs.csv and sweep.json.

**Groups.** Runs whose resolved Missions differ only in their seed, ``[radio]``,
``[noise]`` and ``[wind]`` settings (:func:`group_key`) share a mission structure: the same
fleet, slots, graph, law, dynamics, time steps, duration and references. A task holds runs
of one group, and :func:`simulate_group` simulates them together: one
``batch.simulate_variants`` call per kernel structure, under the contract that each run's
randomness depends only on its own seed (so rows do not depend on how runs are split into
tasks or which worker runs them).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flightcore.config import deep_merge, finite, set_dotted, toml_text
from flightcore.errors import ConfigError, FormationError

SPEC_KEYS = ("scenario", "seeds", "set", "grid")
RESERVED_KEYS = {"sim.seed": "each run's seed comes from the spec's seeds",
                 "sim.runs": "a sweep run is one run; use seeds for repeats"}
MAX_SEEDS = 100_000
MAX_SEED = 2**63 - 1  # sim.seed's largest (flightcore.scenario.SimConfig): the runs keep 64-bit seeds
MAX_RUNS = 1_000_000
MAX_TASK_RUNS = 64  # runs of one group per task (a batched kernel may want more)


class SpecError(ConfigError):
    """A bad sweep spec; the message names the key. The CLI exits 2."""


@dataclass(frozen=True)
class SweepSpec:
    """A checked sweep spec. ``fixed`` and ``grid`` keep the file's key order."""

    scenario: str
    seeds: tuple[int, ...]
    fixed: tuple[tuple[str, Any], ...] = ()
    grid: tuple[tuple[str, tuple], ...] = ()

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(k for k, _ in self.grid)

    def points(self) -> list[tuple]:
        """Every combination of grid values, the first key varying slowest."""
        return list(itertools.product(*(v for _, v in self.grid)))

    def as_dict(self) -> dict:
        return {"scenario": self.scenario, "seeds": list(self.seeds), "set": dict(self.fixed),
                "grid": {k: list(v) for k, v in self.grid}}


def _flatten(table: dict, prefix: str = "") -> list[tuple[str, Any]]:
    """Nested tables -> dotted keys ("radio.loss" quoted or radio.loss as a sub-table)."""
    out = []
    for k, v in table.items():
        key = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict):
            out.extend(_flatten(v, key))
        else:
            out.append((key, v))
    return out


def _same_number(value: Any) -> Any:
    """``value`` with every whole number as a float (not booleans), so that a grid's 0 and
    0.0, the same setting, compare equal."""
    if isinstance(value, int) and not isinstance(value, bool):
        return float(value) if finite(value) else value  # (an integer no float holds: itself, refused at its point)
    if isinstance(value, list):
        return [_same_number(x) for x in value]
    if isinstance(value, dict):
        return {k: _same_number(x) for k, x in value.items()}
    return value


def _check_key(section: str, key: str) -> None:
    if key in RESERVED_KEYS:
        raise SpecError(f"[{section}] {key}: not allowed in a sweep ({RESERVED_KEYS[key]})")
    if not all(key.split(".")):
        raise SpecError(f"[{section}] key {key!r} is not a dotted name like formation.radius")


def spec_from_table(table: dict, base_dir: Path | None = None) -> SweepSpec:
    """Check a parsed spec; raise :class:`SpecError` naming the bad key or value."""
    unknown = [k for k in table if k not in SPEC_KEYS]
    if unknown:
        raise SpecError(f"unknown sweep spec key(s) {', '.join(unknown)}; accepted: {', '.join(SPEC_KEYS)}")
    scen = table.get("scenario")
    if not isinstance(scen, str) or not scen:
        raise SpecError("the spec has no scenario (scenario = \"paper-cyclic\" or a file)" if scen is None else
                        f"scenario={toml_text(scen)} must name a built-in scenario or a scenario file")
    if base_dir is not None and (base_dir / scen).is_file():
        scen = str(base_dir / scen)
    seeds = table.get("seeds", 1)
    if isinstance(seeds, bool) or not isinstance(seeds, (int, list)):
        raise SpecError(f"seeds={toml_text(seeds)} must be a number of seeds or a list of seeds")
    if isinstance(seeds, int):
        if not 1 <= seeds <= MAX_SEEDS:
            raise SpecError(f"seeds={seeds} must be in 1..{MAX_SEEDS}")
        seeds = list(range(seeds))
    if not seeds or any(isinstance(s, bool) or not isinstance(s, int) or not 0 <= s <= MAX_SEED for s in seeds) \
            or len(set(seeds)) != len(seeds):
        raise SpecError(f"seeds={toml_text(seeds)} must be a non-empty list of distinct whole numbers "
                        "in 0 .. 2**63 - 1 (sim.seed's range)")
    for section in ("set", "grid"):
        if not isinstance(table.get(section, {}), dict):
            raise SpecError(f"[{section}] must be a table of dotted keys, got {toml_text(table[section])}")
    fixed = _flatten(table.get("set", {}))
    grid = _flatten(table.get("grid", {}))
    for k, _ in fixed:
        _check_key("set", k)
    for k, v in grid:
        _check_key("grid", k)
        if not isinstance(v, list):
            raise SpecError(f"[grid] {k} = {toml_text(v)} must be a list of values, e.g. {k} = [{toml_text(v)}]")
        if not v:
            raise SpecError(f"[grid] {k} is an empty list; give at least one value")
        if len({json.dumps(_same_number(x), sort_keys=True, default=toml_text) for x in v}) != len(v):
            raise SpecError(f"[grid] {k} = {toml_text(v)} lists a value twice")
    both = sorted({k for k, _ in fixed} & {k for k, _ in grid})
    if both:
        raise SpecError(f"key(s) {', '.join(both)} are both in [set] and in [grid]")
    # a key inside a [grid] key's table that is set before it: the table replaces it at every point
    grid_keys = [k for k, _ in grid]
    for section, inner, later in ([("set", k, grid_keys) for k, _ in fixed]
                                  + [("grid", k, grid_keys[i + 1:]) for i, k in enumerate(grid_keys)]):
        outer = next((g for g in later if inner.startswith(g + ".")), None)
        if outer is not None:
            raise SpecError(f"[{section}] {inner} is inside [grid] {outer}, which replaces it at every point: "
                            f"give {inner} in the {outer} values or after it in [grid]")
    n_runs = len(seeds) * math.prod(len(v) for _, v in grid)
    if n_runs > MAX_RUNS:
        raise SpecError(f"the grid x seeds is {n_runs} runs, more than {MAX_RUNS}")
    return SweepSpec(scen, tuple(seeds), tuple(fixed), tuple((k, tuple(v)) for k, v in grid))


def load_spec(path: str | Path) -> SweepSpec:
    from flightcore.scenario import read_text

    path = Path(path)
    if not path.is_file():
        raise SpecError(f"sweep spec {str(path)!r} " + ("is a directory" if path.is_dir() else "does not exist"))
    try:
        table = tomllib.loads(read_text(path, f"sweep spec {str(path)!r}"))
    except ConfigError as exc:
        raise SpecError(str(exc)) from None
    except ValueError as exc:  # TOMLDecodeError, or an integer beyond Python's 4300-digit conversion limit
        raise SpecError(f"sweep spec {path} is not valid TOML: {exc}") from exc
    return spec_from_table(table, path.parent)


# ------------------------------------------------------------------ scenarios of a point

def point_table(raw: dict, spec: SweepSpec, values: tuple) -> dict:
    """The raw scenario table of one grid point: base, then [set], then the grid values."""
    table = deep_merge(raw, {})
    for key, value in list(spec.fixed) + list(zip(spec.keys, values)):
        set_dotted(table, key, value)
    return table


def point_scenario(raw: dict, spec: SweepSpec, values: tuple):
    from flightcore import scenario as scen

    return scen.from_table(point_table(raw, spec, values))


def check_scenario(sc) -> int:
    """A grid point's checks before anything runs: what the batch engine refuses of one run
    (:func:`sim_bridge.batch.check_run`: a point that would fail once its run started is
    refused while the sweep is planned), as a ConfigError. Returns the values of one run's
    record (:func:`sim_bridge.batch.record_size`)."""
    from . import batch
    from .radio import RadioError

    mission = sc.resolve()
    try:
        return batch.check_run(mission)
    except (RadioError, TypeError) as exc:
        raise ConfigError(str(exc)) from exc


def group_key(sc) -> str:
    """Canonical text of a scenario without the settings a batched kernel varies per run
    (seed, radio, noise, wind, and the name): equal keys share a mission structure."""
    from flightcore.scenario import NoiseConfig, WindConfig

    base = dataclasses.replace(sc, name="", description="", radio={}, noise=NoiseConfig(),
                               wind=WindConfig(), sim=dataclasses.replace(sc.sim, seed=0))
    return json.dumps(dataclasses.asdict(base), sort_keys=True, default=repr)


def _label(keys, values) -> str:
    return ", ".join(f"{k}={json.dumps(v, default=toml_text)}" for k, v in zip(keys, values)) or "(no grid)"


@dataclass(frozen=True)
class Task:
    """Runs of one group: ``runs`` are (row index, grid point index, seed)."""

    group: int
    runs: tuple[tuple[int, int, int], ...]


@dataclass(frozen=True)
class Plan:
    spec: SweepSpec
    raw: dict                  # the scenario's raw table (sent to workers: no file access there)
    points: list[tuple]        # grid values per point
    rows: list[tuple[int, int]]  # (point index, seed) per row, in output order
    groups: list[list[int]]    # point indices per group
    tasks: list[Task]
    validate_s: float


def plan(spec: SweepSpec, workers: int = 1) -> Plan:
    """Expand the grid, check every point's scenario (raising :class:`SpecError` naming the
    point and the key), group the points and split the runs into tasks: at most
    ``MAX_TASK_RUNS`` runs of one group each, and at least about two tasks per worker."""
    from flightcore import scenario as scen

    t0 = time.perf_counter()
    try:
        raw = scen.raw_table(spec.scenario)
    except ConfigError as exc:
        raise SpecError(f"scenario: {exc}") from exc
    points = spec.points()
    # what sim-bridge batch refuses too: a setting given ([set], [grid], the scenario file's
    # own table) that a point's scenario cannot honour (wind on the paper model, ...)
    grid = [(k, v) for k, vs in spec.grid for v in vs]
    given = scen.given_keys(spec.scenario, list(spec.fixed) + grid, varied=grid)
    for key, why in RESERVED_KEYS.items():  # the scenario file's own: a sweep would fly each run without it
        if key in given.file_keys:
            raise SpecError(f"scenario: {spec.scenario} sets {key}, which a sweep cannot honour ({why}): "
                            "remove it from the file")
    from . import batch

    keys: dict[str, int] = {}
    point_group = []
    record: dict[int, int] = {}  # values of one run's record, per group (the same for every run of one structure)
    for p, values in enumerate(points):
        try:
            sc = point_scenario(raw, spec, values)
            scen.refuse_ignored(sc, given)
            run_values = check_scenario(sc)
        except (ConfigError, FormationError) as exc:
            raise SpecError(f"grid point {_label(spec.keys, values)}: {exc}") from exc
        point_group.append(keys.setdefault(group_key(sc), len(keys)))
        record[point_group[-1]] = max(run_values, record.get(point_group[-1], 0))
    groups = [[p for p, g in enumerate(point_group) if g == k] for k in range(len(keys))]
    rows = [(p, s) for p in range(len(points)) for s in spec.seeds]
    per_group: list[list[tuple[int, int, int]]] = [[] for _ in groups]
    for r, (p, s) in enumerate(rows):
        per_group[point_group[p]].append((r, p, s))
    size = max(1, min(MAX_TASK_RUNS, math.ceil(len(rows) / max(1, 2 * workers))))
    # a task's runs share one kernel call and its record: at most batch.MAX_RECORD_VALUES of them
    sizes = [max(1, min(size, batch.MAX_RECORD_VALUES // max(1, record[g]))) for g in range(len(groups))]
    tasks = [Task(g, tuple(runs[a:a + sizes[g]])) for g, runs in enumerate(per_group)
             for a in range(0, len(runs), sizes[g])]
    return Plan(spec, raw, points, rows, groups, tasks, time.perf_counter() - t0)


# ------------------------------------------------------------------ running

def simulate_group(missions: list, seeds: list[int]) -> list[dict]:
    """Simulate runs that share a mission structure (see the module docstring) and return
    each run's metrics (:data:`sim_bridge.runmetrics.DEFINITIONS`), in order.

    missions[k] is run k's resolved Mission, seeds[k] its seed. Runs of one kernel
    structure (:func:`sim_bridge.batch.structure_key`: the group key also has to agree on
    the link model, which an empty ``[radio]`` can change) go through one
    :func:`sim_bridge.batch.simulate_variants` call; each run's randomness depends only on
    its own seed, so a row is the same whichever task or worker computes it."""
    from . import batch, runmetrics

    by_key: dict = {}
    for k, m in enumerate(missions):
        by_key.setdefault(batch.structure_key(m), []).append(k)
    out: list = [None] * len(missions)
    for idx in by_key.values():
        r = batch.simulate_variants([missions[k] for k in idx], [seeds[k] for k in idx])
        for col, k in enumerate(idx):
            out[k] = runmetrics.evaluate(missions[k], r.t, r.states[:, col], r.inputs[:, col])["scalars"]
    return out


def run_task(raw: dict, spec: SweepSpec, points: list[tuple], task: Task,
             numba_threads: int | None = None) -> tuple[list[tuple[int, dict]], float]:
    """Run one task: ([(row index, metrics), ...], wall seconds). Picklable for Dask."""
    from flightcore._compile import threads

    t0 = time.perf_counter()
    missions = {}
    for _, p, _ in task.runs:
        if p not in missions:
            missions[p] = point_scenario(raw, spec, points[p]).resolve()
    with threads(numba_threads):
        res = simulate_group([missions[p] for _, p, _ in task.runs], [s for _, _, s in task.runs])
    return [(r, m) for (r, _, _), m in zip(task.runs, res)], time.perf_counter() - t0
