"""The bridge's physics: a fleet advanced one control period at a time, and its record.

:class:`FleetSim` holds the true states (N, 12) (paper frame, layout of
:mod:`flightcore.law`), integrates them with :func:`sim_bridge.dynamics.integrate_fleet`
at ``sim.dt`` with the inputs held for one control period (1 / ``sim.control_rate_hz``),
adds the scenario's measurement noise to what the flight controllers report, draws the
scenario's wind gusts (SI model), and samples states and applied inputs at
``output.rate_hz`` exactly as the batch engine does (the same :attr:`Scenario.timing
<flightcore.scenario.Scenario.timing>` and :class:`~sim_bridge.batch.Disturbance`), so :func:`result` is a
:class:`~sim_bridge.batch.BatchResult` that :func:`sim_bridge.output.write_run` writes.

:func:`failsafe_input` (:func:`sim_bridge.dynamics.failsafe_input`) is the bridge's failsafe
when a companion is lost.

Each vehicle's battery (:mod:`flightcore.battery`, the scenario's ``[battery]``) is drained
by the thrust that vehicle flies over each period (the applied inputs, failsafe included,
clipped to [0, ``dynamics.thrust_to_weight``] weights as the rotors are); the bridge reports
it as SYS_STATUS and BATTERY_STATUS. :meth:`FleetSim.advance` leaves the drain of its period
to :meth:`FleetSim.settle`, which drains the periods left so far in one pass (the same
numbers as one drain per period) and which the bridge calls every ``SETTLE_PERIODS`` while
its companions compute; reading :attr:`FleetSim.battery` settles first, so no reader sees a
pack a period behind.
"""

from __future__ import annotations

import numpy as np

from flightcore.battery import BatteryState
from flightcore.scenario import Mission

from . import batch, dynamics

SETTLE_PERIODS = 25  # the bridge drains the batteries every this many periods (FleetSim.settle)
MAX_UNDRAINED = 1000  # advance() drains them itself once this many periods are left

failsafe_input = dynamics.failsafe_input  # the bridge's failsafe (kernel and bridge share it)


class FleetSim:
    """True states of ``mission``'s fleet, advanced by :meth:`advance` one control period."""

    def __init__(self, mission: Mission, seed: int = 0):
        sc = mission.scenario
        self.mission = mission
        self.n = mission.n
        self.states = mission.initial_states.astype(float).copy()
        self.timing = sc.timing
        self.dt = self.timing.dt
        self.steps_per_tick = self.timing.steps_per_tick
        self.tick_s = self.timing.tick_s
        self.sample_steps = self.timing.sample_steps
        self.model = batch.model_id(mission)
        self.vp = batch.vehicle_vector(mission)
        self.tick = 0
        self._dist = batch.Disturbance(sc, self.n, np.random.default_rng(seed))
        # the wind each vehicle flew in over the last control period, m/s, paper frame (the
        # mean before the first): what the bridge reports as WIND_COV
        mean = np.asarray(sc.wind.mean_mps, dtype=float) if self._dist.has_wind else np.zeros(3)
        self.wind = np.zeros((self.n, 3)) + mean
        self._t: list[float] = []
        self._s: list[np.ndarray] = []
        self._u: list[np.ndarray] = []
        self.vehicle_steps = 0
        self._battery = BatteryState(sc.battery, self.n)
        self._undrained: list[np.ndarray] = []  # the thrust (n,) of each period not yet drained
        self._thrust_max = float(sc.dynamics.thrust_to_weight)

    @property
    def battery(self) -> BatteryState:
        """The packs, drained by every period advanced so far (:meth:`settle` first)."""
        self.settle()
        return self._battery

    def settle(self, at_least: int = 1) -> None:
        """Drain the packs by the periods flown that :meth:`advance` left undone, if there
        are ``at_least`` of them (the bridge calls this while its companions compute, off
        the tick's critical path)."""
        rows = self._undrained
        if rows and len(rows) >= at_least:
            self._undrained = []
            self._battery.drain_periods(np.clip(np.array(rows), 0.0, self._thrust_max), self.tick_s)

    @property
    def have_wind(self) -> bool:
        """The simulator applies a wind: the SI model with a ``[wind]`` mean or gusts."""
        return self._dist.has_wind

    @property
    def t_s(self) -> float:
        """Simulated time of the current tick, s."""
        return self.tick * self.tick_s

    def warm_up(self) -> None:
        """Compile (or load from numba's cache) the integrator on a throw-away copy."""
        s = self.states.copy()
        dynamics.integrate_fleet(s, np.zeros((self.n, 4)), 1, self.dt, self.model, self.vp,
                                 np.zeros((self.n, 3)))

    def measured(self) -> np.ndarray:
        """What the flight controllers report: true states plus the scenario's noise."""
        if not self._dist.has_noise:
            return self.states.copy()
        return self.states + self._dist.noise(self.states.shape)

    @property
    def samples_taken(self) -> int:
        """How many output samples :meth:`advance` has taken so far."""
        return len(self._t)

    def sample(self, k: int) -> tuple[float, np.ndarray]:
        """Output sample ``k``: (t s, states (N, 12), a copy it keeps)."""
        return self._t[k], self._s[k]

    def advance(self, inputs: np.ndarray) -> None:
        """Integrate one control period with ``inputs`` (N, 4) held; tick += 1. On the way it
        samples (t, states, the inputs held) at every physics step of the period that is an
        output sample step (every ``sample_steps`` from step 0), as the batch engine does: the
        same sample times for any ``output.rate_hz``, mid-period ones included."""
        if self._dist.has_wind:
            self.wind = self._dist.next_wind()
        u = np.ascontiguousarray(inputs, dtype=float)
        steps, every = self.steps_per_tick, self.sample_steps
        g0 = self.tick * steps
        done = 0
        nxt = -(-g0 // every) * every  # the first sample step at or after g0
        while nxt < g0 + steps:
            if nxt - g0 > done:
                dynamics.integrate_fleet(self.states, u, nxt - g0 - done, self.dt, self.model, self.vp, self.wind)
                done = nxt - g0
            self._t.append(nxt * self.dt)  # (the batch's sample times: step index x dt)
            self._s.append(self.states.copy())
            self._u.append(u.copy())
            nxt += every
        if steps > done:
            dynamics.integrate_fleet(self.states, u, steps - done, self.dt, self.model, self.vp, self.wind)
        self._undrained.append(u[:, 0].copy())  # drained by settle() or the next read of battery
        if len(self._undrained) >= MAX_UNDRAINED:
            self.settle()
        self.tick += 1
        self.vehicle_steps += steps * self.n

    def result(self, last_inputs: np.ndarray, wall_s: float) -> batch.BatchResult:
        """The record so far closed by the current state, as a one-run BatchResult."""
        t, s, u = list(self._t), list(self._s), list(self._u)
        if not t or self.t_s > t[-1] + 1e-12:
            t.append(self.t_s)
            s.append(self.states.copy())
            u.append(np.array(last_inputs, dtype=float))
        t_arr = np.asarray(t)
        states = np.stack(s)[:, None]
        inputs = np.stack(u)[:, None]
        u1 = batch.leader_u1(self.mission, states, t_arr)
        return batch.BatchResult(self.mission, t_arr, states, inputs, u1, wall_s, self.vehicle_steps)
