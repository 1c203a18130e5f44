"""Scenario values and settings that are refused by name (ConfigError, exit 2) instead of
failing mid-flight or being silently ignored."""

from pathlib import Path

import numpy as np
import pytest

from flightcore import scenario as scen
from flightcore.errors import ConfigError
from sim_bridge import cli


def refused(overrides, needle, name="paper-cyclic", load=scen.load):
    with pytest.raises(ConfigError) as exc:
        load(name, overrides).resolve()
    assert needle in str(exc.value), str(exc.value)


@pytest.mark.parametrize("overrides,needle", [
    (["sim.seed=-1"], "sim.seed=-1 must be a whole number in 0 .. 2**63 - 1"),
    (["sim.seed=99999999999999999999"], "sim.seed=99999999999999999999 must be"),
    (["sim.seed=9223372036854775808"], "sim.seed=9223372036854775808 must be"),
    (["sim.seed=1.5"], "sim.seed=1.5 must be a whole number"),
    (["dynamics.model=si", "wind.gust_std_mps=1", "wind.gust_tau_s=0"], "wind.gust_tau_s=0.0 must be positive"),
    (["dynamics.model=si", "wind.gust_std_mps=1", "wind.gust_tau_s=-2"], "wind.gust_tau_s=-2.0 must be positive"),
    (["dynamics.model=si", "wind.gust_tau_s=-1"], "wind.gust_tau_s=-1.0 must be positive"),  # no gusts: still refused
    (["noise.position_m=-0.01"], "noise.position_m=-0.01 must be >= 0"),
    (["noise.velocity_mps=-1"], "noise.velocity_mps=-1.0 must be >= 0"),
    (["noise.attitude_rad=-1"], "noise.attitude_rad=-1.0 must be >= 0"),
    (["noise.rate_radps=-1"], "noise.rate_radps=-1.0 must be >= 0"),
    (["dynamics.model=si", "wind.gust_std_mps=-0.5"], "wind.gust_std_mps=-0.5 must be >= 0"),
    (["duration=0.004"], "duration=0.004 s is shorter than one control period (1/sim.control_rate_hz = 0.01 s)"),
    (["vehicles.initial_positions=[[0,0,-0.5],[1,1,0],[2,2,0]]"],
     "vehicles.initial_positions[0]=[0.0, 0.0, -0.5] starts below the ground plane z = 0"),
    (["output.rate_hz=5000"], "output.rate_hz=5000 is faster than the physics rate 1/sim.dt=1000 Hz"),
    # a yaw profile that starts before the run or steps faster than the controller runs
    (["reference.yaw_steps.start_s=-5"], "reference.yaw_steps.start_s=-5.0 must be >= 0 seconds"),
    (["reference.yaw_steps.hold_s=0"], "reference.yaw_steps.hold_s=0.0 must be positive"),
    (["reference.yaw_steps.hold_s=0.001"],
     "reference.yaw_steps.hold_s=0.001 s is shorter than one control period (1/sim.control_rate_hz = 0.01 s)"),
    # a value of the wrong type is quoted as TOML writes it, not as Python's repr
    (["vehicles.count=true"], "vehicles.count=true must be a whole number"),
    (["law.cm_gain_k=abc"], 'law.cm_gain_k="abc" must be a number'),
    (["formation.radius=[1, false]"], "formation.radius=[1, false] must be a number"),
    (["formation.shape={a = 1}"], "formation.shape={a = 1} must be a string"),
])
def test_bad_values_are_refused_by_name(overrides, needle):
    refused(overrides, needle)


@pytest.mark.parametrize("overrides,needle", [
    # steps and sample intervals beyond a 64-bit count: an OverflowError traceback once the run started
    (["duration=1", "output.rate_hz=1e-300"], "output.rate_hz=1e-300 is a sample every 1e+303 physics steps"),
    (["duration=1", "sim.dt=1e-300"], "duration=1 s is 1e+300 physics steps of sim.dt=1e-300 s"),
    (["duration=1e17", "output.rate_hz=1e-20"], "duration=1e+17 s is 1e+20 physics steps of sim.dt=0.001 s"),
])
def test_a_run_too_long_to_count_in_steps_exits_2_naming_the_value(tmp_path, capsys, overrides, needle):
    refused(overrides, needle)
    out = tmp_path / "x"
    rc = cli.main(["batch", "--scenario", "paper-cyclic", "--out", str(out)]
                  + [a for o in overrides for a in ("--set", o)])
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()
    scen.load("paper-cyclic", ["output.rate_hz=1e-6"]).resolve()  # a sample interval longer than the run: t = 0, end


BIG = "1" + "0" * 400  # an integer no float holds: float() raises OverflowError
HUGE = "1" + "0" * 5000  # beyond Python's 4300-digit int conversion: tomllib raises a bare ValueError


@pytest.mark.parametrize("overrides,needle", [
    ([f"formation.radius={BIG}"], f"formation.radius={BIG} must be finite"),
    ([f"vehicles.initial_yaw=[{BIG}]"], f"vehicles.initial_yaw[0]={BIG} must be finite"),
    ([f"law.longitudinal={BIG}"], f"law.longitudinal={BIG} must be finite"),
    ([f"radio.loss={BIG}"], f"radio.loss={BIG} must be a probability in [0, 1]"),
    (["formation.shape=pairwise", f"formation.offsets=[{{i=1,j=2,dx={BIG},dy=0}},{{i=2,j=3,dx=1,dy=0}}]"],
     "formation.offsets[0] has a non-finite offset"),
    ([f"formation.radius={HUGE}"], "--set formation.radius: the value is not a usable TOML value (Exceeds the limit"),
])
def test_an_integer_too_large_for_a_number_exits_2_naming_the_key(tmp_path, capsys, overrides, needle):
    if not overrides[0].startswith("radio."):  # (the radio table is checked by the runner: batch.check_run)
        refused(overrides, needle)
    out = tmp_path / "x"
    rc = cli.main(["batch", "--scenario", "paper-cyclic", "--out", str(out), "--duration", "1"]
                  + [a for o in overrides for a in ("--set", o)])
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and len(err.strip().splitlines()) == 1, err[:300]
    assert not out.exists()


def test_a_scenario_file_with_an_integer_beyond_conversion_exits_2_naming_it(tmp_path, capsys):
    (tmp_path / "big.toml").write_text(f"duration = {HUGE}\n")
    rc = cli.main(["batch", "--scenario", str(tmp_path / "big.toml"), "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc == 2 and f"scenario file {tmp_path / 'big.toml'} is not valid TOML" in err, err[:300]


PAIRWISE = ["formation.shape=pairwise"]


@pytest.mark.parametrize("offset,needle", [
    # each was read with int() / float(): 2.9 flew as vehicle 2, "2" as 2, "1" as 1 m, true as 1 m
    ("{i=1,j=2.9,dx=1,dy=0}", "formation.offsets[0]={i = 1, j = 2.9, dx = 1, dy = 0} needs whole numbers i, j"),
    ('{i="1",j=2,dx=1,dy=0}', 'formation.offsets[0]={i = "1", j = 2, dx = 1, dy = 0} needs whole numbers i, j'),
    ('{i=1,j=2,dx="1",dy=0}', 'formation.offsets[0]={i = 1, j = 2, dx = "1", dy = 0} needs whole numbers i, j'),
    ("{i=1,j=2,dx=1,dy=true}", "formation.offsets[0]={i = 1, j = 2, dx = 1, dy = true} needs whole numbers i, j"),
    ("{i=true,j=2,dx=1,dy=0}", "formation.offsets[0]={i = true, j = 2, dx = 1, dy = 0} needs whole numbers i, j"),
])
def test_a_pairwise_offset_of_the_wrong_type_exits_2_naming_it(tmp_path, capsys, offset, needle):
    overrides = PAIRWISE + [f"formation.offsets=[{offset},{{i=2,j=3,dx=1,dy=0}}]"]
    refused(overrides, needle)
    out = tmp_path / "x"
    rc = cli.main(["batch", "--scenario", "paper-cyclic", "--out", str(out), "--duration", "1"]
                  + [a for o in overrides for a in ("--set", o)])
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


@pytest.mark.parametrize("model", ["si", "paper"])
def test_the_laws_gravity_is_the_models_and_refused_as_a_setting(tmp_path, capsys, model):
    # law.gravity_mps2 was accepted: replaced by dynamics.gravity_mps2 on the SI model without
    # a word, and on the paper model (g = 1) it flew a law normalised by another g
    out = tmp_path / "x"
    rc = cli.main(["batch", "--scenario", "paper-cyclic", "--out", str(out), "--duration", "1",
                   "--set", f"dynamics.model={model}", "--set", "law.gravity_mps2=5"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "law.gravity_mps2=5 is not a setting: the law's g is the model's" in err, err
    assert len(err.strip().splitlines()) == 1 and not out.exists()
    si = scen.load("paper-cyclic", ["dynamics.model=si", "dynamics.gravity_mps2=9.7"]).resolve()
    assert si.law.gravity_mps2 == 9.7


@pytest.mark.parametrize("key", ["integral_gain=0.1", "observer_rate=4", "observer_drag=0.2"])
def test_an_integral_setting_with_the_integral_off_exits_2_naming_it(tmp_path, capsys, key):
    # law.integral_level = 0 is the paper's law: these were accepted and had no effect
    out = tmp_path / "x"
    rc = cli.main(["batch", "--scenario", "paper-cyclic", "--out", str(out), "--duration", "1",
                   "--set", "law.integral_level=0", "--set", f"law.{key}"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert f"law.{key.split('=')[0]} is only used with the integral action on (law.integral_level > 0" in err, err
    assert len(err.strip().splitlines()) == 1 and not out.exists()


def test_a_sweep_turning_the_integral_off_and_on_may_fix_its_settings(tmp_path):
    from sim_bridge import sweep

    spec = tmp_path / "spec.toml"
    spec.write_text('scenario = "paper-cyclic"\n[set]\nduration = 1.0\n"law.observer_rate" = 4.0\n'
                    '[grid]\n"law.integral_level" = [0.0, 0.45]\n')
    assert len(sweep.plan(sweep.load_spec(spec)).points) == 2


def test_edge_values_still_load():
    assert scen.load("paper-cyclic", ["sim.seed=9223372036854775807"]).sim.seed == 2**63 - 1
    assert scen.load("paper-cyclic", ["duration=0.01"]).resolve().scenario.duration == 0.01
    scen.load("paper-cyclic", ["wind.gust_tau_s=0"])  # no gusts: the time constant is unused
    scen.load("paper-cyclic", ["vehicles.initial_positions=[[0,0,0],[1,1,0.5],[2,2]]"]).resolve()


def test_yaw_steps_of_one_control_period_merge_with_the_waypoints():
    """The shortest hold accepted (one control period) steps every period; the waypoints'
    positions carry over between the steps (the merge is by bisection, not a scan per step)."""
    m = scen.load("yaw-experiment", ["reference.yaw_steps.hold_s=0.01", "duration=0.05",
                                     "reference.waypoints=[{t=0.0,x=1.0},{t=0.025,x=2.0}]"]).resolve()
    np.testing.assert_allclose(m.ref_t, [0.0, 0.01, 0.02, 0.025, 0.03, 0.04], atol=1e-12)
    np.testing.assert_allclose(m.ref_x, [1.0, 1.0, 1.0, 2.0, 2.0, 2.0])
    np.testing.assert_allclose(m.ref_yaw, [0.5, -0.5, 0.5, 0.5, -0.5, 0.5])
    long = scen.load("yaw-experiment", ["reference.yaw_steps.hold_s=0.01", "duration=600"]).resolve()
    assert len(long.ref_t) == 60_000 and long.ref_yaw[-1] == -0.5


def test_batch_refuses_several_runs_it_would_not_write(tmp_path, capsys):
    out = tmp_path / "x"
    rc = cli.main(["batch", "--scenario", "paper-cyclic", "--out", str(out), "--set", "sim.runs=3",
                   "--set", "noise.position_m=0.01", "--set", "duration=1"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "sim.runs=3" in err and "sim-bridge sweep" in err, err
    assert not out.exists()


def test_the_sitl_refuses_several_runs():
    from sim_bridge import serve

    with pytest.raises(ConfigError, match=r"sim.runs=2: the SITL flies and writes one run"):
        serve.load_mission("paper-cyclic", ["sim.runs=2"])


def test_write_run_refuses_a_result_of_several_runs(tmp_path):
    from sim_bridge import batch, output

    r = batch.simulate(scen.load("paper-cyclic", ["duration=0.05"]).resolve(), runs=2)
    with pytest.raises(ValueError, match="this result has 2 runs"):
        output.write_run(tmp_path / "r", r)
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("name,overrides,needle", [
    ("paper-cyclic", ["topology.edges=[[1,2],[2,3]]"],
     "topology.edges is only used with topology.kind='custom' (got 'cyclic')"),
    ("paper-cyclic", ["topology.undirected=true"], "topology.undirected=true is only used with topology.kind='custom'"),
    ("paper-cyclic", ["formation.slots=[[0,0],[1,0],[2,0]]"],
     "formation.slots is only used with formation.shape='custom' (got 'triangle')"),
    ("paper-cyclic", ["formation.offsets=[{i=1,j=2,dx=1.0,dy=0.0}]"],
     "formation.offsets is only used with formation.shape='pairwise' (got 'triangle')"),
    ("line-x", ["formation.radius=2"], "formation.radius=2 is only used with formation.shape='triangle' or 'polygon' "
                                       "(got 'line-x')"),
    ("paper-cyclic", ["formation.angle_deg=20"], "formation.angle_deg=20 is only used with formation.shape='v'"),
    ("paper-cyclic", ["safety.min_separation=0", "safety.margin=1.0"],
     "safety.margin is only used with the collision avoidance on (safety.min_separation > 0; 0 turns it off)"),
    ("paper-cyclic", ["geofence.x_min=-3", "geofence.x_max=8", "geofence.y_min=-4", "geofence.y_max=4"],
     "geofence.x_min is only used with geofence.enable=true (the fence is off"),
    ("paper-cyclic", ["geofence.polygon=[[-3,-4],[12,-4],[12,4]]", "geofence.enable=false"],
     "geofence.polygon is only used with geofence.enable=true"),
    ("paper-cyclic", ["formation.spacing=2"], "formation.spacing=2 is only used with formation.shape='line-x', "
                                              "'line-y', 'v', 'grid' (got 'triangle')"),
    ("line-x", ["formation.shape=polygon", "formation.spacing=2"],
     "formation.spacing=2 is only used with formation.shape='line-x', 'line-y', 'v', 'grid' (got 'polygon')"),
    ("paper-cyclic", ["vehicles.initial_positions=[[0,0,0],[1,1,0],[2,2,0],[3,3,0]]"],
     "vehicles.initial_positions has 4 entries for 3 vehicles"),
    ("paper-cyclic", ["vehicles.initial_yaw=[0.0,0.1,0.2,0.3]"], "vehicles.initial_yaw has 4 entries for 3 vehicles"),
    ("paper-cyclic", ["wind.mean_mps=[2.0,0.0,0.0]"], "wind.mean_mps is only used with dynamics.model='si'"),
    ("paper-cyclic", ["wind.gust_std_mps=1.0"], "wind.gust_std_mps is only used with dynamics.model='si'"),
    ("paper-cyclic", ["dynamics.mass_kg=1.0"], "dynamics.mass_kg is only used with dynamics.model='si'"),
    ("paper-cyclic", ["dynamics.drag_n_per_mps=0.1"], "dynamics.drag_n_per_mps is only used with dynamics.model='si'"),
])
def test_settings_given_that_cannot_take_effect_are_refused_by_name(name, overrides, needle):
    refused(overrides, needle, name, load=scen.load_checked)
    scen.load(name, overrides)  # the ground station's and companion's loads carry every setting: not refused


@pytest.mark.parametrize("name,overrides,needle,load", [
    ("paper-cyclic", ["duration=10", "faults=[{vehicle=2,t=12.0,kind='companion-lost'}]"],
     "faults[0].t=12 starts at or after the end of the run (duration=10 s)", scen.load_checked),
    ("paper-cyclic", ["reference.waypoints=[{t=0.0,x=0.0,y=0.0},{t=5.0,x=1.0},{t=5.0,x=2.0}]"],
     "reference.waypoints has two waypoints at t=5 s", scen.load),
    # a reference given that the run ends before: never flown
    ("paper-cyclic", ["duration=50", "reference.waypoints=[{t=0.0,x=3.0},{t=50.0,x=10.0}]"],
     "reference.waypoints[1].t=50 starts at or after the end of the run (duration=50 s)", scen.load_checked),
    ("yaw-experiment", ["reference.yaw_steps.start_s=100"],
     "reference.yaw_steps.start_s=100 starts at or after the end of the run (duration=100 s)", scen.load_checked),
])
def test_faults_given_after_the_end_and_waypoints_at_one_time_are_refused(name, overrides, needle, load):
    refused(overrides, needle, name, load=load)


def test_a_built_ins_fault_after_a_shorter_duration_is_the_built_ins():
    """fault-companion-lost flown for 30 s (a smoke test): its fault at 38 s is inherited, not given."""
    assert scen.load_checked("fault-companion-lost", ["duration=30"]).faults[0].t == 38.0


def test_a_files_waypoint_after_its_own_end_is_refused_and_a_bases_is_not(tmp_path, capsys):
    """A scenario file whose own waypoint comes after its own duration is refused (exit 2,
    nothing written); paper-cyclic's second leg under a shorter --duration or a file's
    duration is the built-in's, as its faults are."""
    f = tmp_path / "short.toml"
    f.write_text('base = "paper-cyclic"\nduration = 50.0\n[[reference.waypoints]]\nt = 0.0\nx = 3.0\n'
                 '[[reference.waypoints]]\nt = 80.0\nx = 10.0\n')
    out = tmp_path / "x"
    assert cli.main(["batch", "--scenario", str(f), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "reference.waypoints[1].t=80 starts at or after the end of the run (duration=50 s)" in err, err
    assert not out.exists()
    assert scen.load_checked(str(f), ["duration=30"]).duration == 30.0  # a shorter run asked for: flown, never reached
    assert scen.load_checked("paper-cyclic", ["duration=30"]).reference.waypoints[1].t == 60.0
    g = tmp_path / "base.toml"
    g.write_text('base = "paper-cyclic"\nduration = 50.0\n')
    assert scen.load_checked(str(g)).reference.waypoints[1].t == 60.0


def test_inherited_settings_under_a_switched_shape_or_topology_are_not_refused():
    """A base's or built-in's value that an override makes irrelevant is the base's."""
    scen.load_checked("yaw-experiment", ["topology.kind=chain"]).resolve()  # its custom edges
    scen.load_checked("paper-chain", ["formation.shape=line-x"]).resolve()  # its radius = 1.0
    scen.load_checked("paper-cyclic", ["vehicles.count=1", "formation.shape=custom",
                                       "formation.slots=[[0.0, 0.0]]"]).resolve()  # its 3 initial positions


def test_si_keys_on_the_si_model_are_not_refused():
    scen.load_checked("paper-cyclic", ["dynamics.model=si", "wind.mean_mps=[2.0,0.0,0.0]", "wind.gust_std_mps=1.0",
                                       "dynamics.mass_kg=0.6", "dynamics.drag_n_per_mps=0.1"]).resolve()
    scen.load_checked("paper-cyclic", ["dynamics.thrust_to_weight=2.5"]).resolve()  # clips the battery's thrust


def test_batch_refuses_a_radius_for_a_line(tmp_path, capsys):
    rc = cli.main(["batch", "--scenario", "line-x", "--out", str(tmp_path / "x"), "--set", "formation.radius=2"])
    err = capsys.readouterr().err
    assert rc == 2 and "formation.radius=2 is only used with formation.shape='triangle' or 'polygon'" in err, err
    assert not (tmp_path / "x").exists()


def test_settings_that_take_effect_still_load():
    scen.load("yaw-experiment").resolve()  # custom edges
    scen.load("paper-cyclic", ["topology.kind=custom", "topology.edges=[[1,2],[2,3],[3,1]]",
                               "topology.undirected=true"]).resolve()
    scen.load("paper-cyclic", ["vehicles.count=5", "formation.shape=polygon", "formation.radius=2",
                               "topology.kind=chain"]).resolve()
    scen.load("paper-cyclic", ["vehicles.count=5", "formation.shape=v", "formation.angle_deg=20",
                               "topology.kind=chain"]).resolve()
    # a base that sets formation.radius to its default, switched to a line (line-x on paper-chain)
    scen.load("paper-chain", ["formation.shape=line-x"]).resolve()
    scen.load("paper-cyclic", ["duration=10", "faults=[{vehicle=2,t=9.0,kind='companion-lost'}]"]).resolve()
    # a built-in's initial positions cut short by a smaller fleet: its first entries
    one = scen.load("paper-cyclic", ["vehicles.count=1", "formation.shape=custom", "formation.slots=[[0.0, 0.0]]"])
    assert one.resolve().initial_states.shape == (1, 12)


def test_extra_initial_positions_in_a_file_are_refused(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text('base = "paper-cyclic"\n[vehicles]\ncount = 3\n'
                 'initial_positions = [[0,0,0],[1,1,0],[2,2,0],[3,3,0]]\n')
    with pytest.raises(ConfigError, match="vehicles.initial_positions has 4 entries for 3 vehicles"):
        scen.load_checked(str(f))


def test_every_built_in_scenario_and_shipped_sweep_still_loads_and_runs():
    import glob

    from sim_bridge import batch, sweep

    root = __import__("pathlib").Path(__file__).resolve().parents[1]
    assert cli.main(["scenarios"]) == 0
    for name in scen.builtin_names():
        r = batch.simulate(scen.load(name).resolve(), duration=0.2)
        assert r.states.shape[0] >= 2 and np.all(np.isfinite(r.states)), name
    specs = sorted(glob.glob(str(root / "benchmarks/sweeps/*.toml")) + glob.glob(str(root / "docs/sweeps/*.toml")))
    specs = [s for s in specs if not s.endswith("fleet-base.toml")]  # a scenario, not a spec
    assert len(specs) >= 7
    for s in specs:
        assert sweep.plan(sweep.load_spec(s)).rows, s
    for f in sorted(glob.glob(str(root / "benchmarks/avoidance/*.toml"))) + [str(root / "benchmarks/sweeps/"
                                                                                    "fleet-base.toml")]:
        scen.load(f).resolve()


def test_a_files_value_under_a_command_line_switch_is_the_files_as_a_bases_would_be(tmp_path):
    """A copy of a built-in behaves as the built-in: its radius under --set formation.shape
    is not refused (the shape was changed where the radius was not); the same radius given
    on the command line is, and so is one inside an inline table."""
    copy = tmp_path / "copy.toml"
    copy.write_text((Path(scen.__file__).parent / "scenarios" / "paper-cyclic.toml").read_text())
    scen.load_checked(str(copy), ["formation.shape=line-y"]).resolve()
    scen.load_checked("paper-cyclic", ["formation.shape=line-y"]).resolve()
    refused(["formation.shape=line-y", "formation.radius=2"], "formation.radius=2 is only used with",
            str(copy), load=scen.load_checked)
    refused(['formation={shape="v", radius=2.0}'], "formation.radius=2 is only used with", load=scen.load_checked)
    own = tmp_path / "own.toml"  # the file itself gives both: its own radius cannot take effect
    own.write_text('base = "paper-cyclic"\n[formation]\nshape = "line-y"\nradius = 2.0\n')
    refused([], "formation.radius=2 is only used with", str(own), load=scen.load_checked)


def test_a_files_fence_switched_off_on_the_command_line_is_not_refused(tmp_path):
    """A scenario file's fence under --set geofence.enable=false is the file's (off for this
    run), as a file's radius under a --set shape is; the fence given on its own is refused."""
    f = tmp_path / "fenced.toml"
    f.write_text('base = "paper-cyclic"\n[geofence]\nenable = true\nx_min = -3.0\nx_max = 12.5\ny_min = -4.0\n'
                 'y_max = 4.0\n')
    assert scen.load_checked(str(f), ["geofence.enable=false"]).geofence.x_max == 12.5
    assert scen.load_checked(str(f)).geofence.on


def test_a_bad_entry_of_a_list_of_tables_is_named_by_its_index():
    """faults.until=3.0 must be later than faults.t=5.0: of which [[faults]] entry?"""
    with pytest.raises(ConfigError, match=r"^faults\[1\]: faults.until=3.0 must be later than faults.t=5.0"):
        scen.load("fault-companion-lost", ["faults=[{vehicle=2, t=1.0}, {vehicle=3, t=5.0, until=3.0}]"])
