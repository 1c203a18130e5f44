"""In-process batch simulation of a Mission: many runs x vehicles through the fused kernel.

:func:`simulate` returns a :class:`BatchResult` (samples of states and inputs) that the
writers (:mod:`sim_bridge.output`) and plots consume. Sensor noise and wind gusts are
drawn from a seeded ``numpy.random.Generator`` per chunk, so a run is reproducible from
its seed regardless of threading.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from flightcore import law
from flightcore._compile import threads
from flightcore.scenario import Mission

from . import dynamics, kernel


@dataclass(frozen=True)
class BatchResult:
    """Samples of a batch simulation.

    t : (S,) seconds; states : (S, R, N, 12) paper-frame states; inputs : (S, R, N, 4)
    (thrust weights, tau_roll, tau_pitch, tau_yaw rad/s^2) held at each sample;
    u1 : (S, R, 2) the leader's CM-tracking input of eq (58) in normalised units;
    wall_s : wall time of the integration; vehicle_steps : physics steps x vehicles x runs.
    """

    mission: Mission
    t: np.ndarray
    states: np.ndarray
    inputs: np.ndarray
    u1: np.ndarray
    wall_s: float
    vehicle_steps: int


PARALLEL_MIN_VEHICLES = 256  # below this (runs x vehicles) the kernel runs on one thread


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
    out = np.empty_like(err)
    for idx in np.ndindex(err.shape):
        out[idx] = law.leader_input(mission.lead_scale, float(err[idx]), p)
    return out


def simulate(mission: Mission, duration: float | None = None, runs: int | None = None,
             initial_states: np.ndarray | None = None, seed: int | None = None,
             progress: Callable[[float, float], None] | None = None,
             chunk_s: float = 2.0, record: bool = True) -> BatchResult:
    """Simulate ``mission`` for ``duration`` s (default: the scenario's).

    initial_states : (R, N, 12) to start independent runs from different states; default
    repeats the scenario's initial states ``runs`` times. ``progress(t, duration)`` is
    called after each chunk. With ``record=False`` only the final state is kept.
    """
    sc = mission.scenario
    duration = sc.duration if duration is None else float(duration)
    seed = sc.sim.seed if seed is None else seed
    if initial_states is None:
        runs = sc.sim.runs if runs is None else runs
        states = np.repeat(mission.initial_states[None], runs, axis=0).copy()
    else:
        states = np.array(initial_states, dtype=float, copy=True)
        if states.ndim != 3 or states.shape[1:] != (mission.n, 12):
            raise ValueError(f"initial_states has shape {states.shape}; expected (runs, {mission.n}, 12)")
    n_runs, n = states.shape[0], mission.n
    dt = sc.sim.dt
    steps_per_tick = int(round(1.0 / (sc.sim.control_rate_hz * dt)))
    tick_s = steps_per_tick * dt
    n_ticks = int(round(duration / tick_s))
    out_every = max(1, int(round(1.0 / (sc.output.rate_hz * dt))))
    total_steps = n_ticks * steps_per_tick
    n_samples = total_steps // out_every + 1 if record else 1
    out_states = np.zeros((n_samples if record else 0, n_runs, n, 12))
    out_inputs = np.zeros((n_samples if record else 0, n_runs, n, 4))
    inputs = np.zeros((n_runs, n, 4))
    meas = np.zeros_like(states)
    active = np.ones((n_runs, n), dtype=np.int64)
    indptr, indices, weights = mission.csr()
    p = mission.law.packed()
    vp = vehicle_vector(mission)
    model = model_id(mission)
    rng = np.random.default_rng(seed)
    nz = sc.noise
    noise_std = np.array([nz.position_m] * 3 + [nz.attitude_rad] * 3 + [nz.velocity_mps] * 3
                         + [nz.rate_radps] * 3)
    have_noise = bool(np.any(noise_std > 0))
    w = sc.wind
    have_wind = model == dynamics.MODEL_SI and (w.gust_std_mps > 0 or any(w.mean_mps))
    gust = np.zeros((n_runs, n, 3))
    ticks_per_chunk = max(1, int(round(chunk_s / tick_s)))
    empty_noise = np.zeros((0, n_runs, n, 12))
    empty_wind = np.zeros((0, n_runs, n, 3))
    wall0 = time.perf_counter()
    tick = 0
    with threads(1 if n_runs * n < PARALLEL_MIN_VEHICLES else None):
        while tick < n_ticks:
            m = min(ticks_per_chunk, n_ticks - tick)
            noise = rng.normal(size=(m, n_runs, n, 12)) * noise_std if have_noise else empty_noise
            if have_wind:
                wind = np.empty((m, n_runs, n, 3))
                a = math.exp(-tick_s / w.gust_tau_s)
                b = w.gust_std_mps * math.sqrt(1 - a * a)
                for k in range(m):
                    gust = a * gust + b * rng.normal(size=gust.shape)
                    wind[k] = np.asarray(w.mean_mps) + gust
            else:
                wind = empty_wind
            kernel.advance(states, inputs, meas, noise, wind, tick, m, steps_per_tick, dt, model, vp,
                           mission.slots, indptr, indices, weights, mission.leader, mission.lead_scale, active,
                           mission.ref_t, mission.ref_x, mission.ref_y, mission.ref_z, mission.ref_yaw,
                           p, out_every, 0, out_states, out_inputs)
            tick += m
            if progress is not None:
                progress(tick * tick_s, n_ticks * tick_s)
    wall = time.perf_counter() - wall0
    if record:
        # the kernel records before each step; the final state closes the record
        out_states[-1] = states
        out_inputs[-1] = inputs
        t = np.arange(n_samples) * out_every * dt
    else:
        out_states = states[None].copy()
        out_inputs = inputs[None].copy()
        t = np.array([n_ticks * tick_s])
    u1 = leader_u1(mission, out_states, t)
    return BatchResult(mission, t, out_states, out_inputs, u1, wall, total_steps * n * n_runs)
