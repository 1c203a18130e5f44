"""The verdict checked against the nonlinear flight (sim_bridge/verdict.py, issue 17)."""

import dataclasses
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from flightcore import scenario as scen
from groundstation.formation import FormationContext, FormationSettings, LiveState, plan
from sim_bridge import batch, runmetrics, verdict

# The n = 7 case of issue 17: "stable, settling ~117 s" by the linear verdict, 0.49 m off at 600 s.
# (Measured without the collision avoidance, as docs/reproduction.md's verdict section: with it
# the same graph settles, 144 s after the start.)
N7_EDGES = "[[1,2],[2,3],[3,4],[3,7],[4,5],[5,6],[6,7],[7,1]]"
N7 = ["vehicles.count=7", "formation.shape=polygon", "formation.radius=1.5", "topology.kind=custom",
      f"topology.edges={N7_EDGES}", "reference.waypoints=[{t=0.0,x=0.0,y=0.0}]", "duration=600",
      "safety.min_separation=0"]


@pytest.fixture(scope="module")
def n7():
    return scen.load("paper-cyclic", N7).resolve()


def test_the_n7_case_is_reported_as_not_settling_beside_its_linear_estimate(n7):
    assert n7.stability.stable and n7.stability.settling_time_s == pytest.approx(116.8, abs=0.5)
    c = verdict.simulated_check(n7)
    assert c.simulated and not c.settled and math.isnan(c.settling_s) and c.finite
    assert c.window_s == 600 and c.from_s == 0.0
    assert c.distance_error_end_m == pytest.approx(0.49, abs=0.03)  # the issue: 0.50 m at t = 600 s
    assert c.cm_error_end_m < 0.05
    assert "does not settle within the run" in c.text and "linear-zone estimate ~117 s" in c.text
    assert c.warning is not None and "600 s run" in c.warning and "~117 s" in c.warning
    d = c.as_dict()
    assert d["settled"] is False and d["settling_s"] is None and d["linear_settling_s"] == pytest.approx(116.8, abs=0.5)
    assert d["tolerance_distance_m"] == 0.05 and d["tolerance_cm_m"] == 0.05 and d["policy"] == "warn"
    json.dumps(d)  # JSON-safe


def test_the_check_agrees_with_the_flight_on_the_paper_scenario():
    """The check (one 10 ms RK4 step per control period, 2 Hz samples) settles when the 1 kHz
    flight does, within a sample period."""
    m = scen.load("paper-cyclic", ["safety.min_separation=0"]).resolve()  # the figure of docs/performance.md
    c = verdict.simulated_check(m)
    assert c.settled and c.from_s == 60.0 and c.dt_s == 0.01 and c.control_rate_hz == 100 and c.output_rate_hz == 2
    assert c.settling_s == pytest.approx(52.5, abs=1.0)  # docs/performance.md: 52.4 s in SITL
    flight = batch.simulate(m)
    st = verdict.settling(m, flight.t, flight.states[:, 0])
    assert st.settled and c.settling_s == pytest.approx(st.settling_s, abs=0.5)
    assert c.warning is None and "settles 52.5 s after the reference change at t = 60 s" in c.text


def test_settled_means_both_errors_below_their_tolerances_to_the_end():
    m = scen.load("paper-cyclic").resolve()  # slots: a triangle; CM reference (3, 0) then (10, 0) at 60 s
    t = np.arange(0.0, 121.0, 1.0)
    states = np.zeros((t.size, 3, 12))
    ref = np.where(t[:, None] < 60, [3.0, 0.0], [10.0, 0.0])
    states[:, :, 0:2] = m.slots[None, :, :2] + ref[:, None, :]
    assert verdict.settling(m, t, states).settling_s == 0.0  # on the slots from the change on
    off = states.copy()
    off[t >= 100, :, 0] += 0.049  # the whole formation shifted: CM error 0.049 m, no distance error
    assert verdict.settling(m, t, off).settled
    off[t == 110, :, 0] += 0.002  # one sample at 0.051 m
    st = verdict.settling(m, t, off)
    assert st.settled_at_s == 111.0 and st.settling_s == 51.0 and st.from_s == 60.0
    bent = states.copy()
    bent[-1, 0, 0] += 0.1  # vehicle 1 0.1 m out at the last sample: distance error 0.087 m, CM error 0.033 m
    st = verdict.settling(m, t, bent)
    assert not st.settled and st.distance_error_m[-1] == pytest.approx(0.087, abs=0.002)
    assert st.cm_error_m[-1] == pytest.approx(0.1 / 3, abs=1e-9)
    bent[-1] = np.nan
    assert not verdict.settling(m, t, bent).settled


def test_heading_steps_are_not_reference_changes_of_the_formation():
    m = scen.load("yaw-experiment").resolve()
    assert len(m.ref_t) > 2 and verdict.horizontal_change_times(m) == []
    c = verdict.simulated_check(m)
    assert c.settled and c.from_s == 0.0


def test_the_check_flies_the_nominal_scenario():
    sc_over = ["radio.loss=0.3", "noise.position_m=0.05", "sim.runs=4", "output.rate_hz=50",
               "faults=[{vehicle=2,t=10.0,kind='companion-lost'}]", "companion.broadcast_rate_hz=5"]
    m = scen.load("paper-cyclic", sc_over).resolve()
    assert batch.link_model(m) == "radio" and len(m.scenario.faults) == 1
    cm = verdict.check_mission(m, 120.0)
    sc = cm.scenario
    assert batch.link_model(cm) == "ideal" and sc.radio == {} and sc.faults == () and sc.sim.runs == 1
    assert sc.noise.position_m == 0 and sc.sim.dt == 0.01 and sc.sim.control_rate_hz == 100
    assert sc.output.rate_hz == 2.0 and sc.companion.broadcast_rate_hz == 10.0
    assert cm.slots is m.slots and cm.initial_states is m.initial_states
    def at(dt, rate):
        sim = dataclasses.replace(m.scenario.sim, dt=dt, control_rate_hz=rate)
        return verdict.check_mission(dataclasses.replace(m, scenario=dataclasses.replace(m.scenario, sim=sim)), 120.0)

    assert at(0.001, 25.0).scenario.sim.dt == pytest.approx(0.01)  # 4 steps per 40 ms control period
    assert at(0.02, 25.0).scenario.sim.dt == 0.02  # never finer than the scenario's own step
    assert verdict.check_mission(m, 120.0, n_samples_max=36).scenario.output.rate_hz == pytest.approx(0.1)


def test_the_check_starts_from_given_states_and_holds_a_live_reference():
    m = scen.load("paper-cyclic").resolve()
    held = verdict.live_mission(m, 75.0, (1.0, -2.0))
    assert held.ref_t.tolist() == [0.0] and (held.ref_x[0], held.ref_y[0]) == (1.0, -2.0)
    assert held.ref_z[0] == m.ref_z[1] and verdict.live_mission(m, 75.0, None).ref_x[0] == 10.0
    formed = np.zeros((3, 12))
    formed[:, 0:2] = m.slots[:, :2] + [1.0, -2.0]
    formed[:, 2] = 1.0
    c = verdict.simulated_check(held, formed, window_s=30.0, start="from the live states")
    assert c.settled and c.settling_s == 0.0 and c.window_s == 30.0 and "from the live states" in c.text
    with pytest.raises(ValueError, match=r"initial_states has shape \(2, 12\); expected \(3, 12\)"):
        verdict.simulated_check(m, np.zeros((2, 12)))
    with pytest.raises(ValueError, match="window_s=-1"):
        verdict.simulated_check(m, window_s=-1)


def test_a_forced_unstable_topology_is_warned_about_and_a_large_fleet_is_not_simulated(monkeypatch):
    m = scen.load("paper-cyclic", ["vehicles.count=6", "topology.kind=complete", "formation.shape=polygon",
                                   "topology.force=true", "duration=60"]).resolve()
    c = verdict.simulated_check(m)
    assert not c.settled and not c.linear_stable and math.isinf(c.linear_settling_s)
    assert "refused, flown with topology.force" in c.warning
    monkeypatch.setattr(verdict, "CHECK_MAX_VEHICLES", 5)
    skip = verdict.simulated_check(m)
    assert not skip.simulated and skip.warning is None and "6 vehicles is more than 5" in skip.text


def test_batch_prints_both_numbers_warns_and_writes_them(tmp_path):
    out = tmp_path / "n7"
    p = subprocess.run([sys.executable, "-m", "sim_bridge.cli", "batch", "--scenario", "paper-cyclic",
                        "--out", str(out), *[x for kv in N7 for x in ("--set", kv)]],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr  # a warning, not a refusal
    assert "sim-bridge batch: warning: the formation does not settle within the 600 s run" in p.stderr
    assert "linear-zone settling estimate ~117 s" in p.stdout and "does not settle within the run" in p.stdout
    summ = json.loads((out / "summary.json").read_text())
    assert summ["topology"]["settling_linear_s"] == pytest.approx(116.8, abs=0.5)
    assert summ["topology"]["marginal_real_part"] == 1e-3
    sc = summ["simulated_check"]
    assert sc["settled"] is False and sc["window_s"] == 600
    assert sc["distance_error_end_m"] == pytest.approx(0.49, abs=0.03)
    # and the flight agrees: still off at the end
    assert summ["checkpoints"][-1]["distance_error_m"] == pytest.approx(0.49, abs=0.03) and summ["settling_s"] is None


def test_paper_run_summary_has_a_settled_check_matching_the_flight(tmp_path):
    from sim_bridge import cli

    assert cli.main(["batch", "--scenario", "paper-chain", "--out", str(tmp_path / "c")]) == 0
    summ = json.loads((tmp_path / "c" / "summary.json").read_text())
    sc = summ["simulated_check"]
    assert sc["settled"] and sc["warning"] is None and sc["from_s"] == 60.0
    assert sc["settling_s"] == pytest.approx(summ["settling_s"], abs=0.5)  # flight: distance error only
    assert summ["metrics"]["settling_tolerance_m"] == runmetrics.SETTLING_TOL_M == sc["tolerance_distance_m"]


def test_console_apply_warns_from_the_initial_states_and_settles_from_formed_live_states():
    over = ('topology.kind="custom"', f"topology.edges={N7_EDGES}", "reference.waypoints=[{t=0.0,x=0.0,y=0.0}]",
            "duration=600", "safety.min_separation=0")
    ctx = FormationContext("paper-cyclic", over, 7)
    cur = FormationSettings("polygon", 1.0, 1.0, "custom", False, 1.0)
    target = FormationSettings("polygon", 1.5, 1.0, "custom", False, 1.0)
    cold = plan(ctx, cur, target, LiveState(None, None, None))
    assert cold.ok and cold.sets == (("FORM_RADIUS", 1.5),)  # sent anyway: a warning
    assert "does NOT settle" in cold.verdict.check and "not every vehicle heard yet" in cold.verdict.check
    assert "does not settle within the 600 s run" in cold.verdict.warning and "~117 s" in cold.verdict.warning
    m = scen.load("paper-cyclic", list(over) + ["vehicles.count=7", "formation.shape=polygon",
                                                 "formation.radius=1.5"]).resolve()
    live = np.zeros((7, 12))
    live[:, 0:2] = m.slots[:, :2] + 0.2  # formed, 0.28 m from the CM reference
    live[:, 2] = 1.0
    warm = plan(ctx, cur, target, LiveState(live, 300.0, (0.0, 0.0)))
    assert warm.ok and warm.verdict.warning == "" and "from the live states): settles" in warm.verdict.check
    assert "linear-zone settling estimate ~117 s" in warm.verdict.text
    quick = plan(ctx, cur, target, simulated=False)
    assert quick.ok and quick.verdict.check == ""


def test_a_long_run_is_checked_up_to_600_s_past_its_last_reference_change():
    """A day-long console session (``--duration 86400``, as groundstation --sitl starts) is
    checked over its first 660 s (the paper's last waypoint at 60 s + 600 s), not flown for
    a day before the bridge's clock starts; the text says how much of the run it flew."""
    from flightcore import scenario

    m = scenario.load("paper-cyclic", ["duration=86400"]).resolve()
    assert verdict.check_window_s(m) == 660.0
    assert verdict.check_window_s(scenario.load("paper-cyclic", ["duration=120"]).resolve()) == 120.0
    c = verdict.simulated_check(m)
    assert c.window_s == 660.0 and c.run_s == 86400.0 and c.settled
    assert "the first 660 s of the 86400 s run" in c.text
    short = verdict.simulated_check(scenario.load("paper-cyclic", ["duration=30"]).resolve())
    assert short.window_s == 30.0 and math.isnan(short.run_s)
    assert "does not settle within the 30 s run" in short.warning


def test_the_random_digraph_benchmark_flies_the_law_without_the_avoidance():
    """benchmarks/bench_verdict.py flies its cases as the n = 7 case and docs/reproduction.md's
    300-digraph tables were measured: without the collision avoidance (on by default since it
    came). Its case 2 (ring of 4 plus 1>3, 4>3, unit gain) is the doc's row: 0.608 m off at
    600 s in the flight, not settled."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_verdict.py"
    spec = importlib.util.spec_from_file_location("bench_verdict", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    case = bench.draw_cases(3, 17)[2]
    assert case["n"] == 4 and case["chords"] == [[1, 3], [4, 3]] and case["gain"] == 1.0
    m = scen.load("paper-cyclic", bench.overrides(case, bench.DURATION_S)).resolve()
    assert m.scenario.safety.min_separation == 0.0
    fl = batch.simulate(m)
    st = verdict.settling(m, fl.t, fl.states[:, 0])
    assert not st.settled and st.distance_error_m[-1] == pytest.approx(0.608, abs=0.001)
