"""In-process batch simulation of a Mission: many runs x vehicles through the fused kernel.

:func:`simulate` returns a :class:`BatchResult` (samples of states and inputs, radio
counters) that the writers (:mod:`sim_bridge.output`) and plots consume;
:func:`simulate_variants` runs variants of one mission structure (different radio, noise,
wind or seed per run) in one kernel call. Each run draws its sensor noise and gusts from
its own seeded ``numpy.random.Generator`` and its radio from a counter-based generator
keyed by its seed (:mod:`sim_bridge.kernel`), so a run is reproducible from its seed
regardless of threading, chunking or the other runs in the call.

Every vehicle flies :func:`flightcore.step.vehicle_step` from its own neighbour table. The
link model (``sim.link``; see :class:`flightcore.scenario.SimConfig`) fills the tables:

* **ideal**: every tracked vehicle's measured state at every control period, age 0;
* **radio**: the companions' broadcasts (``[companion]`` rate, slots, timeout), each frame
  on air with its sender's channel-access probability (:mod:`sim_bridge.channel`), lost per
  link by the ``[radio]`` loss models, out of ``range_m`` not heard; receivers dead-reckon
  the last delivered state and drop it after the neighbour timeout, as the companion does.

Which vehicles each vehicle tracks: every other one up to :data:`DENSE_WATCH` vehicles
(as a companion does, which keeps whatever it hears); beyond that its graph row, the rows
of those (so one lost neighbour can be contracted out), and the leader, while the leader
tracks everyone (its CM estimate). Memory is O(N) for sparse graphs.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from flightcore import law, step
from flightcore._compile import threads
from flightcore.companion_settings import slot_offset_ms
from flightcore.errors import ConfigError
from flightcore.scenario import Mission

from . import channel, dynamics, kernel
from .radio import RadioConfig

DENSE_WATCH = 64  # fleets up to this size: every vehicle tracks every other one
PARALLEL_MIN_VEHICLES = 256  # below this (runs x vehicles) the kernel runs on one thread
BROADCAST_SETTINGS = ("broadcast_rate_hz", "broadcast_slots", "neighbour_timeout_s", "leader_failover",
                      "heartbeat_rate_hz", "target_rate_hz", "health_rate_hz", "global_rate_hz")


@dataclass(frozen=True)
class BatchResult:
    """Samples of a batch simulation.

    t : (S,) seconds; states : (S, R, N, 12) paper-frame states; inputs : (S, R, N, 4)
    (thrust weights, tau_roll, tau_pitch, tau_yaw rad/s^2) held at each sample;
    u1 : (S, R, 2) the leader's CM-tracking input of eq (58) in normalised units;
    wall_s : wall time of the integration; vehicle_steps : physics steps x vehicles x runs;
    link : 'ideal' or 'radio'; radio : (R, N, 4) counters per vehicle (frames offered,
    frames on air, frames addressed to it in range, frames it received; zeros on the ideal
    link); seeds : (R,) the runs' seeds.
    """

    mission: Mission
    t: np.ndarray
    states: np.ndarray
    inputs: np.ndarray
    u1: np.ndarray
    wall_s: float
    vehicle_steps: int
    link: str = "ideal"
    radio: np.ndarray | None = None
    seeds: tuple[int, ...] = ()

    def radio_summary(self, run: int = 0) -> dict:
        """Frames offered / on air / delivered of run ``run`` (the radio link)."""
        if self.radio is None or self.link != "radio":
            return {"link": self.link}
        c = self.radio[run].sum(axis=0)
        return {"link": self.link,
                "frames_offered": int(c[kernel.CNT_OFFERED]), "frames_on_air": int(c[kernel.CNT_ON_AIR]),
                "channel_access": float(c[kernel.CNT_ON_AIR] / c[kernel.CNT_OFFERED]) if c[kernel.CNT_OFFERED] else 1.0,
                "receptions_in_range": int(c[kernel.CNT_IN_RANGE]), "received": int(c[kernel.CNT_DELIVERED]),
                "delivered_fraction": (float(c[kernel.CNT_DELIVERED] / c[kernel.CNT_IN_RANGE])
                                       if c[kernel.CNT_IN_RANGE] else 1.0)}


def vehicle_vector(mission: Mission) -> np.ndarray:
    """Packed SI vehicle parameters (see :mod:`sim_bridge.dynamics`) of the scenario."""
    d = mission.scenario.dynamics
    vp = np.zeros(dynamics.N_VEHICLE)
    vp[dynamics.MASS] = d.mass_kg
    vp[dynamics.JX], vp[dynamics.JY], vp[dynamics.JZ] = d.inertia_kgm2
    vp[dynamics.GRAV] = d.gravity_mps2
    vp[dynamics.DRAG] = d.drag_n_per_mps
    vp[dynamics.ARM] = d.arm_m
    vp[dynamics.YAWC] = d.yaw_moment_coeff_m
    vp[dynamics.FMAX] = d.thrust_to_weight * d.mass_kg * d.gravity_mps2 / 4.0
    return vp


def model_id(mission: Mission) -> int:
    return dynamics.MODEL_SI if mission.scenario.dynamics.model == "si" else dynamics.MODEL_PAPER


def leader_u1(mission: Mission, states: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Eq (58) u1 = N k sigma(x_cm^d - x_cm) at each sample (S, R, N, 12) -> (S, R, 2), normalised."""
    cm = states[..., 0:2].mean(axis=2)  # (S, R, 2)
    k = np.searchsorted(mission.ref_t, t, side="right") - 1
    ref = np.stack([mission.ref_x[k], mission.ref_y[k]], axis=-1)[:, None, :]
    err = ref - cm
    p = mission.law.packed()
    g, lvl = p[law.G], p[law.CM_SAT]
    return mission.lead_scale * p[law.K_CM] * np.clip(err / g, -lvl, lvl)


# ------------------------------------------------------------------ structure

def link_model(mission: Mission) -> str:
    """'ideal' or 'radio' (``sim.link``, ``auto`` resolved; see SimConfig). ``auto`` also
    picks the radio when a broadcast setting of [companion] differs from its default;
    ``ideal`` with such a setting is refused by name (the ideal link has no broadcasts)."""
    sc = mission.scenario
    from flightcore.companion_settings import CompanionConfig

    changed = [k for k in BROADCAST_SETTINGS if getattr(sc.companion, k) != getattr(CompanionConfig(), k)
               and k != "leader_failover"]
    if sc.sim.link == "ideal" and (sc.radio or changed):
        what = f"radio.{next(iter(sc.radio))}" if sc.radio else f"companion.{changed[0]}"
        raise ConfigError(f"{what} is set but sim.link='ideal' has no radio: remove it or set sim.link='radio'")
    if sc.sim.link == "auto" and changed:
        return "radio"
    return sc.link


MAX_WATCH_ENTRIES = 8_000_000  # neighbour-table rows of one run (NB_LEN floats each: ~0.8 GB); more is refused


def _watch_everyone(mission: Mission, indptr: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """(N,) bool: the vehicles that track every other one (beyond DENSE_WATCH): the leader,
    a vehicle whose graph row is everyone, and one with such a neighbour (its two hops are
    everyone), so their rows need no two-hop expansion."""
    n = mission.n
    deg = np.diff(indptr)
    full = deg >= n - 1
    src = np.repeat(np.arange(n, dtype=np.int64), deg)
    every = full.copy()
    every[src[full[indices]]] = True
    every[mission.leader] = True
    return every


def watch_size(mission: Mission, dense_max: int = DENSE_WATCH) -> tuple[int, int]:
    """(entries bound, two-hop candidates): an upper bound on the neighbour-table rows of one
    run and the pairs :func:`watch_lists` expands to find them; refused (ConfigError, naming
    both and the limit) above :data:`MAX_WATCH_ENTRIES`, before anything is allocated."""
    n = mission.n
    if n <= dense_max:
        return n * (n - 1), 0
    indptr, indices, _ = mission.csr()
    deg = np.diff(indptr)
    every = _watch_everyone(mission, indptr, indices)
    src = np.repeat(np.arange(n, dtype=np.int64), deg)
    sparse = ~every[src]
    two = int(deg[indices[sparse]].sum())
    bound = int(every.sum()) * (n - 1) + int(sparse.sum()) + two + 2 * n
    if min(bound, n * (n - 1)) > MAX_WATCH_ENTRIES or two > MAX_WATCH_ENTRIES:
        raise ConfigError(
            f"vehicles.count={n} over topology.kind={mission.graph.kind!r}: the neighbour tables would hold up to "
            f"{min(bound, n * (n - 1)):,} entries per run ({int(every.sum()):,} vehicles tracking every other one; "
            f"{two:,} two-hop pairs to expand), more than the batch engine's limit of {MAX_WATCH_ENTRIES:,}: "
            "use a sparser topology (chain, cyclic, a sparse custom graph; a star's hub hears everyone) or fewer "
            "vehicles")
    return bound, two


MAX_RECORD_VALUES = 250_000_000  # floats of one run's samples (16 per vehicle and sample: 2 GB); more is refused


def n_samples(timing, duration_s: float) -> int:
    """Samples of a recorded run: every ``sample_steps``-th physics step from step 0, and the
    final state (its own sample when the duration is not a whole number of intervals)."""
    total_steps = timing.ticks(duration_s) * timing.steps_per_tick
    return total_steps // timing.sample_steps + 1 + (1 if total_steps % timing.sample_steps else 0)


def record_size(mission: Mission) -> int:
    """Floats of one run's record (states and inputs at every sample, trajectory.csv and
    inputs.csv); refused (ConfigError, naming the count, the duration and the rate) above
    :data:`MAX_RECORD_VALUES`, before anything is allocated: such a record, and the rows
    written from it, would not fit in memory at the end of the run."""
    sc = mission.scenario
    samples = n_samples(sc.timing, sc.duration)
    values = samples * mission.n * 16
    if values > MAX_RECORD_VALUES:
        raise ConfigError(
            f"vehicles.count={mission.n} for duration={sc.duration:g} s at output.rate_hz={sc.output.rate_hz:g}: "
            f"{samples:,} samples of every vehicle would hold {values:,} values per run, more than the batch "
            f"engine's limit of {MAX_RECORD_VALUES:,} (about {MAX_RECORD_VALUES * 8 / 1e9:.0f} GB): lower "
            "output.rate_hz, the duration or the count")
    return values


def check_run(mission: Mission) -> int:
    """What the batch engine refuses of a run before any work, by name (``sim-bridge batch``
    and each of a sweep's grid points, :func:`sim_bridge.sweep.check_scenario`): neighbour
    tables beyond its limit (:func:`watch_size`), a record beyond it (:func:`record_size`),
    a radio setting on ``sim.link='ideal'`` (:func:`link_model`) and, on the radio, the
    ``[radio]`` keys, values and settings the batch channel does not model
    (:func:`sim_bridge.channel.check_config`). Returns the values of one run's record."""
    watch_size(mission)
    values = record_size(mission)
    if link_model(mission) == "radio":
        channel.check_config(mission.scenario.radio)
    return values


def watch_lists(mission: Mission, dense_max: int = DENSE_WATCH) -> tuple[np.ndarray, np.ndarray]:
    """(wptr (N+1,), wids (E,)): the vehicles each vehicle tracks, ascending (module docstring).
    Memory is about the size of the result: the rows of vehicles that track everyone are not
    expanded through their neighbours' rows (:func:`watch_size` bounds and refuses it)."""
    n, leader = mission.n, mission.leader
    if n <= dense_max:
        ids = np.array([j for i in range(n) for j in range(n) if j != i], dtype=np.int64)
        return np.arange(n + 1, dtype=np.int64) * (n - 1), ids  # a lone vehicle: [0, 0]
    watch_size(mission, dense_max)
    indptr, indices, _ = mission.csr()
    every = _watch_everyone(mission, indptr, indices)
    deg = np.diff(indptr)
    src_all = np.repeat(np.arange(n, dtype=np.int64), deg)
    keep_e = ~every[src_all]
    src = src_all[keep_e]
    dst = indices[keep_e].astype(np.int64)
    lens = deg[dst]
    starts = indptr[dst]
    offs = np.repeat(starts - np.concatenate(([0], np.cumsum(lens)[:-1])), lens)
    two_k = indices[offs + np.arange(lens.sum())].astype(np.int64)
    two_i = np.repeat(src, lens)
    all_ids = np.arange(n, dtype=np.int64)
    rest = all_ids[~every]  # every one of these tracks the leader
    ev = all_ids[every]
    ev_i = np.repeat(ev, n)
    ev_k = np.tile(all_ids, ev.shape[0])
    i_all = np.concatenate([src, two_i, rest, ev_i])
    k_all = np.concatenate([dst, two_k, np.full(rest.shape[0], leader, dtype=np.int64), ev_k])
    keep = i_all != k_all
    key = np.unique(i_all[keep] * n + k_all[keep])
    wi, wk = key // n, key % n
    wptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(wi, minlength=n), out=wptr[1:])
    return wptr, wk.astype(np.int64)


def _row_cap(mission: Mission) -> int:
    n = mission.n
    if n <= DENSE_WATCH:
        return max(n, 1)
    d = int(np.diff(mission.csr()[0]).max(initial=0))
    return int(min(n, max(8, d + d * d + d * d * d)))


def fault_arrays(mission: Mission):
    """CSR of the scenario's [[faults]] by vehicle: (fptr (N+1,), t0, t1, kind bits)."""
    fl = sorted(mission.scenario.faults, key=lambda f: (f.vehicle, f.t))
    fptr = np.zeros(mission.n + 1, dtype=np.int64)
    for f in fl:
        fptr[f.vehicle] += 1
    np.cumsum(fptr, out=fptr)
    t0 = np.array([f.t for f in fl], dtype=float)
    t1 = np.array([math.inf if f.until is None else f.until for f in fl], dtype=float)
    kind = np.array([kernel.FAULT_KINDS[f.kind] for f in fl], dtype=np.int64)
    return fptr, t0, t1, kind


def structure_key(mission: Mission) -> tuple:
    """Missions with equal keys can share one kernel call (:func:`simulate_variants`):
    everything but the radio loss/range settings, the noise, the wind and the seed."""
    sc = mission.scenario
    return (mission.n, mission.leader, tuple(map(tuple, mission.graph.edges)), mission.slots.tobytes(),
            mission.initial_states.tobytes(), mission.law.packed().tobytes(), mission.lead_scale,
            mission.ref_t.tobytes(), mission.ref_x.tobytes(), mission.ref_y.tobytes(),
            mission.ref_z.tobytes(), mission.ref_yaw.tobytes(), sc.duration, sc.sim.dt,
            sc.sim.control_rate_hz, sc.output.rate_hz, sc.dynamics, sc.companion, sc.faults,
            sc.safety, mission.avoid_range_m, link_model(mission))


@dataclass(frozen=True)
class _RunRadio:
    rp: np.ndarray  # (RP_LEN,)
    cfg: RadioConfig
    budget: float


def _run_radio(mission: Mission) -> _RunRadio:
    sc = mission.scenario
    cfg = channel.check_config(sc.radio)
    rp = np.zeros(kernel.RP_LEN)
    rp[kernel.RP_LOSS] = cfg.loss
    if cfg.burst_p_good_to_bad > 0:
        rp[kernel.RP_PGB] = cfg.burst_p_good_to_bad
        rp[kernel.RP_PBG] = cfg.burst_p_bad_to_good
        rp[kernel.RP_LGOOD] = cfg.burst_loss_good
        rp[kernel.RP_LBAD] = cfg.burst_loss_bad
    rp[kernel.RP_RANGE] = cfg.range_m or 0.0
    c = sc.companion
    budget = channel.node_budget(cfg, c.broadcast_rate_hz, c.heartbeat_rate_hz, c.target_rate_hz, c.health_rate_hz,
                                 c.global_rate_hz, c.battery_rate_hz)
    return _RunRadio(rp, cfg, budget)


def _schedule(mission: Mission) -> tuple[np.ndarray, np.ndarray]:
    """The companion's broadcast periods (BC_LEN,) and first-slot offsets (N, BC_LEN), ms."""
    c = mission.scenario.companion
    per = {"bcast": c.broadcast_rate_hz, "hb": c.heartbeat_rate_hz, "target": c.target_rate_hz,
           "health": c.health_rate_hz, "global": c.global_rate_hz, "batt": c.battery_rate_hz}
    names = ("bcast", "hb", "target", "health", "global", "batt")  # kernel.BC_POS .. BC_BATT
    periods = np.array([max(1, int(round(1000.0 / per[k]))) for k in names], dtype=np.int64)
    offs = np.zeros((mission.n, kernel.BC_LEN), dtype=np.int64)
    if c.broadcast_slots:
        sysids = np.arange(1, mission.n + 1, dtype=np.int64)
        for k, name in enumerate(names):
            offs[:, k] = slot_offset_ms(name, sysids, mission.n, int(periods[0]))
    return periods, offs


# ------------------------------------------------------------------ running

def simulate(mission: Mission, duration: float | None = None, runs: int | None = None,
             initial_states: np.ndarray | None = None, seed: int | None = None,
             progress: Callable[[float, float], None] | None = None,
             chunk_s: float = 2.0, record: bool = True, seeds: Sequence[int] | None = None) -> BatchResult:
    """Simulate ``mission`` for ``duration`` s (default: the scenario's).

    Runs: ``seeds`` (one per run), else ``runs`` (default ``sim.runs``) with seeds
    ``seed, seed + 1, ...`` (default ``sim.seed``); run r with seed s is the same whatever
    else runs beside it. initial_states : (R, N, 12) to start runs from different states.
    ``progress(t, duration)`` is called after each chunk. With ``record=False`` only the
    final state is kept."""
    sc = mission.scenario
    seed = sc.sim.seed if seed is None else int(seed)
    if initial_states is not None:
        states = np.array(initial_states, dtype=float, copy=True)
        if states.ndim != 3 or states.shape[1:] != (mission.n, 12):
            raise ValueError(f"initial_states has shape {states.shape}; expected (runs, {mission.n}, 12)")
        n_runs = states.shape[0]
    else:
        n_runs = len(seeds) if seeds is not None else (sc.sim.runs if runs is None else int(runs))
        states = np.repeat(mission.initial_states[None], n_runs, axis=0).copy()
    if seeds is None:
        seeds = [seed + r for r in range(n_runs)]
    if len(seeds) != n_runs:
        raise ValueError(f"{len(seeds)} seeds for {n_runs} runs")
    return _simulate([mission] * n_runs, list(seeds), states, duration, progress, chunk_s, record)


def simulate_variants(missions: Sequence[Mission], seeds: Sequence[int], duration: float | None = None,
                      progress: Callable[[float, float], None] | None = None, chunk_s: float = 2.0,
                      record: bool = True) -> BatchResult:
    """One kernel call for runs of missions of one structure (:func:`structure_key`) that
    differ in radio, noise, wind or seed; run r flies ``missions[r]`` with ``seeds[r]``.
    The result's ``mission`` is ``missions[0]``."""
    if len(missions) != len(seeds) or not missions:
        raise ValueError(f"{len(missions)} missions for {len(seeds)} seeds")
    key = structure_key(missions[0])
    for k, m in enumerate(missions[1:], 1):
        if structure_key(m) != key:
            raise ValueError(f"missions[{k}] ({m.scenario.name}) differs from missions[0] in more than "
                             "radio, noise, wind or seed: it needs its own call")
    states = np.stack([m.initial_states for m in missions]).astype(float)
    return _simulate(list(missions), [int(s) for s in seeds], states, duration, progress, chunk_s, record)


class Disturbance:
    """One run's measurement noise and wind gusts, drawn from the run's own generator: what
    the batch engine and the SITL bridge (:class:`sim_bridge.fleet.FleetSim`) both draw.

    ``noise(shape)``: standard normals of ``shape`` (..., 12) times the scenario's noise
    vector; ``next_wind()``: the gusts advanced by one control period (first-order, time
    constant ``wind.gust_tau_s``) plus the mean wind, (N, 3) m/s."""

    def __init__(self, scenario, n: int, rng: np.random.Generator):
        self.rng = rng
        self.noise_std = scenario.noise.std_vector()
        self.has_noise = bool(np.any(self.noise_std > 0))
        self.has_wind = scenario.wind_acts
        self._wind = scenario.wind
        self._tick_s = scenario.timing.tick_s
        self._mean = np.asarray(self._wind.mean_mps)
        self.gust = np.zeros((n, 3))

    def noise(self, shape) -> np.ndarray:
        return self.rng.normal(size=shape) * self.noise_std

    def next_wind(self) -> np.ndarray:
        a, b = self._wind.gust_step(self._tick_s)
        self.gust = a * self.gust + b * self.rng.normal(size=self.gust.shape)
        return self._mean + self.gust


def _simulate(missions: list[Mission], seeds: list[int], states: np.ndarray, duration, progress,
              chunk_s: float, record: bool) -> BatchResult:
    mission = missions[0]
    sc = mission.scenario
    duration = sc.duration if duration is None else float(duration)
    n_runs, n = states.shape[0], mission.n
    timing = sc.timing
    dt, steps_per_tick, tick_s, out_every = timing.dt, timing.steps_per_tick, timing.tick_s, timing.sample_steps
    n_ticks = timing.ticks(duration)
    total_steps = n_ticks * steps_per_tick
    # samples at every out_every-th step from step 0, and the final state at total_steps
    # (its own row when the duration is not a whole number of output intervals)
    n_rec = n_samples(timing, duration) if record else 1
    out_states = np.zeros((n_rec if record else 0, n_runs, n, 12))
    out_inputs = np.zeros((n_rec if record else 0, n_runs, n, 4))
    inputs = np.zeros((n_runs, n, 4))
    meas = np.zeros_like(states)
    indptr, indices, _ = mission.csr()
    p = mission.law.packed()
    vp = vehicle_vector(mission)
    model = model_id(mission)
    c = sc.companion
    fp = step.fleet_params(mission, c.neighbour_timeout_s, c.leader_failover)
    link = link_model(mission)
    radio_on = 1 if link == "radio" else 0
    # neighbour tables
    wptr, wids = watch_lists(mission)
    n_e = wids.shape[0]
    table = np.repeat(step.new_table(n_e)[None], n_runs, axis=0)
    mode = np.repeat(step.new_mode(mission.leader)[None, None], n_runs, axis=0).repeat(n, axis=1)
    rowbuf = np.zeros(3 * _row_cap(mission), dtype=np.int64)  # a contracted row's scratch (per thread)
    # the radio, per run
    periods, offs = _schedule(mission)
    periods_r = np.repeat(periods[None], n_runs, axis=0)
    offs_r = np.repeat(offs[None], n_runs, axis=0)
    bc = np.full((n_runs, n, kernel.BC_LEN), kernel.BC_UNSET, dtype=np.int64)
    radios = [_run_radio(m) for m in missions] if radio_on else []
    rp = np.array([r.rp for r in radios]) if radio_on else np.zeros((n_runs, kernel.RP_LEN))
    pacc = np.ones((n_runs, n))
    ranged = radio_on and any(r.cfg.range_m is not None for r in radios)
    ge = np.zeros((n_runs, n_e), dtype=np.int8)
    counters = np.zeros((n_runs, n, kernel.CNT_LEN), dtype=np.int64)
    seeds_arr = np.array(seeds, dtype=np.int64)
    fptr, ft0, ft1, fkind = fault_arrays(mission)
    # noise and wind, per run (every run draws both if any run has them)
    dist = [Disturbance(m.scenario, n, np.random.default_rng(s)) for m, s in zip(missions, seeds)]
    have_noise = any(d.has_noise for d in dist)
    have_wind = any(d.has_wind for d in dist)
    ticks_per_chunk = max(1, int(round(chunk_s / tick_s)))
    empty_noise = np.zeros((0, n_runs, n, 12))
    empty_wind = np.zeros((0, n_runs, n, 3))

    def update_access():
        for r, rr in enumerate(radios):
            pacc[r] = channel.access_probability(states[r, :, 0:3], rr.cfg, rr.budget, c.broadcast_slots)

    if radio_on:
        update_access()
    wall0 = time.perf_counter()
    tick = 0
    with threads(1 if n_runs * n < PARALLEL_MIN_VEHICLES else None):
        while tick < n_ticks:
            m = min(ticks_per_chunk, n_ticks - tick)
            noise = empty_noise
            if have_noise:
                noise = np.empty((m, n_runs, n, 12))
            wind = np.empty((m, n_runs, n, 3)) if have_wind else empty_wind
            for r, d in enumerate(dist):
                if have_noise:
                    noise[:, r] = d.noise((m, n, 12))
                if have_wind:
                    for k in range(m):
                        wind[k, r] = d.next_wind()
            if ranged and tick > 0:
                update_access()
            kernel.advance(states, inputs, meas, noise, wind, tick, m, steps_per_tick, dt, model, vp,
                           mission.slots, indptr, indices, wptr, wids, table, mode, rowbuf, radio_on,
                           1 if c.broadcast_slots else 0, periods_r, offs_r, bc, rp, pacc, ge, seeds_arr,
                           counters, fptr, ft0, ft1, fkind,
                           mission.ref_t, mission.ref_x, mission.ref_y, mission.ref_z, mission.ref_yaw,
                           p, fp, out_every, 0, out_states, out_inputs)
            tick += m
            if progress is not None:
                progress(tick * tick_s, n_ticks * tick_s)
    wall = time.perf_counter() - wall0
    if record:
        # the kernel records before each step; the final state closes the record at the
        # time flown (t = duration), after the last whole output interval when it is not one
        out_states[-1] = states
        out_inputs[-1] = inputs
        t = np.arange(n_rec) * out_every * dt
        t[-1] = total_steps * dt
    else:
        out_states = states[None].copy()
        out_inputs = inputs[None].copy()
        t = np.array([n_ticks * tick_s])
    u1 = leader_u1(mission, out_states, t)
    return BatchResult(mission, t, out_states, out_inputs, u1, wall, total_steps * n * n_runs,
                       link, counters, tuple(seeds))
