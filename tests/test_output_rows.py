"""The rows of trajectory.csv: the first is the initial state at t = 0, the last the final
state at t = duration, also when the duration is not a whole number of output intervals
(batch engine and the SITL bridge's FleetSim record alike, at the same sample times)."""

import json
import subprocess
import sys

import numpy as np
import pytest

from flightcore import scenario as scen
from sim_bridge import batch, cli, dynamics
from sim_bridge.fleet import FleetSim


def _rows(out):
    data = np.loadtxt(out / "trajectory.csv", delimiter=",", skiprows=1, ndmin=2)
    return data, json.loads((out / "summary.json").read_text())


def test_last_row_is_the_final_state_at_the_duration(tmp_path):
    sets = ["duration=10", "output.rate_hz=0.7"]
    out = tmp_path / "r07"
    assert cli.main(["batch", "--scenario", "paper-cyclic", "--out", str(out)] + sum((["--set", s] for s in sets),
                                                                                       [])) == 0
    data, summ = _rows(out)
    times = np.unique(data[:, 0])
    # samples every 1429 steps of 1 ms (round(1 / 0.7 ms)), then the final state at 10 s
    np.testing.assert_allclose(times, list(np.arange(7) * 1.429) + [10.0], atol=1e-9)
    assert summ["duration"] == pytest.approx(10.0, abs=1e-9), summ["duration"]
    final = batch.simulate(scen.load("paper-cyclic", sets).resolve(), record=False).states[0, 0]
    last = data[data[:, 0] == 10.0]
    np.testing.assert_allclose(last[:, 2:11], final[:, 0:9], atol=5e-6, rtol=1e-5,
                               err_msg="the row at t=10 is not the state at t=10")
    # the row at 8.574 is the state then, not the final one
    at = data[np.isclose(data[:, 0], 8.574)]
    assert np.abs(at[:, 2:5] - last[:, 2:5]).max() > 1e-4, "the 8.574 s row holds the final state"


def test_one_interval_longer_than_the_run_keeps_the_initial_and_the_final_state(tmp_path):
    sets = ["duration=1", "output.rate_hz=0.1"]
    out = tmp_path / "r01"
    assert cli.main(["batch", "--scenario", "paper-cyclic", "--out", str(out)] + sum((["--set", s] for s in sets),
                                                                                       [])) == 0
    data, summ = _rows(out)
    m = scen.load("paper-cyclic", sets).resolve()
    assert data.shape == (2 * m.n, 11)
    np.testing.assert_allclose(data[:m.n, 0], 0.0)
    np.testing.assert_allclose(data[m.n:, 0], 1.0, atol=1e-9)
    np.testing.assert_allclose(data[:m.n, 2:11], m.initial_states[:, 0:9], atol=1e-9,
                               err_msg="the first row is not the initial state")
    final = batch.simulate(m, record=False).states[0, 0]
    np.testing.assert_allclose(data[m.n:, 2:11], final[:, 0:9], atol=5e-6, rtol=1e-5)
    assert summ["duration"] == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize("duration,rate,expect", [(1.0, 0.1, [0.0, 1.0]),
                                                  (10.0, 0.7, list(np.arange(7) * 1.429) + [10.0]),
                                                  (1.0, 20.0, list(np.arange(21) * 0.05)),
                                                  (0.1, 30.0, [0.0, 0.033, 0.066, 0.099, 0.1]),
                                                  (0.02, 200.0, list(np.arange(5) * 0.005))])
def test_fleetsim_samples_at_the_batch_times_from_the_initial_state_to_the_duration(duration, rate, expect):
    """The bridge's record has the batch engine's sample times for any output rate: every
    round(1 / (rate dt)) physics steps from t = 0, mid-period ones too (30 Hz: 33 ms apart at
    1 ms steps and 10 ms periods; 200 Hz: two a period), then the final state."""
    m = scen.load("paper-cyclic", [f"duration={duration}", f"output.rate_hz={rate}"]).resolve()
    fs = FleetSim(m)
    u = np.zeros((m.n, 4))
    u[:, 0] = 1.0  # hover thrust (weights)
    for _ in range(m.scenario.timing.ticks(duration)):
        fs.advance(u)
    r = fs.result(u, 0.0)
    np.testing.assert_allclose(r.t, expect, atol=1e-9)
    np.testing.assert_allclose(r.states[0, 0], m.initial_states, atol=1e-12)
    np.testing.assert_allclose(r.states[-1, 0], fs.states, atol=1e-12)
    n_batch = batch.simulate(m).t.shape[0]
    assert r.t.shape[0] == n_batch, (r.t, n_batch)


def test_fleetsim_mid_period_sample_is_the_state_at_that_step():
    """A sample inside a control period is the state after that many physics steps with the
    period's inputs held (the period is integrated in two pieces, bit for bit as in one)."""
    m = scen.load("paper-cyclic", ["duration=0.1", "output.rate_hz=30"]).resolve()
    fs, ref = FleetSim(m), FleetSim(m)
    u = np.zeros((m.n, 4))
    u[:, 0] = 1.3
    u[:, 1] = 0.2  # a roll torque: the state moves within the period
    fs.advance(u)
    fs.advance(u)
    fs.advance(u)  # steps 20-29, then 30-39 with the sample at step 33
    fs.advance(u)
    for _ in range(3):
        ref.advance(u)
    t, s = fs.sample(1)
    assert t == pytest.approx(0.033, abs=1e-12)
    mid = ref.states.copy()
    dynamics.integrate_fleet(mid, u, 3, m.scenario.sim.dt, ref.model, ref.vp, ref.wind)
    np.testing.assert_array_equal(s, mid)
    ref.advance(u)
    np.testing.assert_array_equal(fs.states, ref.states)
    assert np.abs(s - fs.states).max() > 1e-6  # the sample is not the period's end


def test_output_rate_above_the_physics_rate_is_refused(tmp_path):
    p = subprocess.run([sys.executable, "-m", "sim_bridge.cli", "batch", "--scenario", "paper-cyclic", "--out",
                        str(tmp_path / "x"), "--set", "output.rate_hz=5000", "--set", "duration=1"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    assert "output.rate_hz=5000" in p.stderr and "1/sim.dt=1000 Hz" in p.stderr, p.stderr
    assert not (tmp_path / "x").exists()
    assert scen.load("paper-cyclic", ["output.rate_hz=1000"]).timing.sample_steps == 1
