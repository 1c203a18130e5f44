"""The kill switch in closed loop, in process: three companions, the paper dynamics (with the
ground plane), the console's Controls + FleetModel as the ground-station node, and a radio
with 30 % loss in bursts (tests/fleet_harness.py), over many seeds on the fleet's clock."""

from __future__ import annotations

import numpy as np

from companion.config import Setup
from companion.model import FlightState

from fleet_harness import BURSTY_30, RadioFleet

SEEDS = range(12)
BUDGET_S = 1.0


def _fleet(seed: int) -> RadioFleet:
    f = RadioFleet(Setup.load("paper-cyclic"), seed=seed, **BURSTY_30)
    f.attach_console()
    f.run(4.0)  # flying the formation at 1 m
    assert all(c.flight.state == FlightState.FLYING for c in f.comps) and np.all(f.states[:, 2] > 0.6)
    return f


def test_kill_all_disarms_every_vehicle_within_1_s_under_bursty_loss_and_they_fall():
    worst, times = 0.0, []
    for seed in SEEDS:
        f = _fleet(seed)
        ids = f.console.kill(all_vehicles=True)
        k = f.console.kill_state
        assert ids == [1, 2, 3] and k.fleet
        f.run(BUDGET_S, until=lambda f: not f.console.killing)
        assert set(k.done) == {1, 2, 3}, (seed, k.done, k.timed_out)
        assert all(c.flight.state == FlightState.DISARMED for c in f.comps)
        times += list(k.done.values())
        worst = max(worst, max(k.done.values()))
        f.run(1.5)
        assert np.all(f.states[:, 2] == 0.0), (seed, f.states[:, 2])  # on the ground plane
        assert all(float(u[0]) == 0.0 for u in f.u)
        assert not any(c.flight.state == FlightState.FLYING for c in f.comps)
    assert worst < BUDGET_S
    print(f"\nkill all, {len(SEEDS)} seeds, 30 % bursty loss: first disarmed HEARTBEAT after "
          f"median {np.median(times):.3f} s, worst {worst:.3f} s (fleet clock)")


def test_kill_one_vehicle_the_others_fly_on_without_it():
    f = _fleet(3)
    f.console.kill(ids=[2])
    f.run(BUDGET_S, until=lambda f: not f.console.killing)
    assert set(f.console.kill_state.done) == {2}
    f.run(6.0)
    assert f.states[1, 2] == 0.0
    assert [c.flight.state for c in f.comps] == [FlightState.FLYING, FlightState.DISARMED, FlightState.FLYING]
    assert np.all(f.states[[0, 2], 2] > 0.7), f.states[:, 2]  # not pulled down by the fallen one
    for i in (0, 2):  # out of their consensus rows
        assert 1 not in f.comps[i].row, (i, f.comps[i].row)
    texts = [e.text for e in f.console.model.events]
    assert any(t.startswith("KILL: vehicle 2 disarmed (HEARTBEAT)") for t in texts)
    assert any(t.startswith("KILL: all 1 vehicle(s) disarmed within") for t in texts)


def test_a_kill_cancels_the_commands_being_retried_so_nothing_flies_again():
    f = _fleet(5)
    f.console.arm(ids=[1])
    f.console.takeoff(ids=[1, 2])
    assert f.console.pending_commands
    f.console.kill(all_vehicles=True)
    assert f.console.pending_commands == {}
    f.run(4.0)
    assert all(c.flight.state == FlightState.DISARMED for c in f.comps)
    assert np.all(f.states[:, 2] == 0.0)
