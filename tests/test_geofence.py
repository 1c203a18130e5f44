"""The geofence ([geofence], docs/scenarios.md): references and slots refused at resolve and
by the companion, the law's bounded term that holds a vehicle inside (batch), the breach
watch's landing, and the fence's download over the MAVLink mission protocol."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companion.model import FlightState, Port
from flightcore import geodesy, geofence, scenario, step
from flightcore.errors import EXIT_USAGE, ConfigError, FormationError, GeofenceError
from mavio.link import mavlink2 as mav
from sim_bridge import batch

from test_companion_vehicle import Bench, _state

# a box around paper-cyclic's second leg whose x_max the leader's run-ahead crosses without the term
BOX = ["geofence.enable=true", "geofence.x_min=-3", "geofence.x_max=11.6", "geofence.y_min=-4",
       "geofence.y_max=4", "geofence.margin=0.5"]
# a tight box around the first leg only (its (10, 0) waypoint replaced), for the companion tests
TIGHT = ["geofence.enable=true", "geofence.x_min=-2", "geofence.x_max=5.1", "geofence.y_min=-3",
         "geofence.y_max=3", "geofence.margin=1", "reference.waypoints=[{t=0.0, x=3.0, y=0.0}]"]
TOL_M = 1e-9


def _inside(sc, states):
    poly = sc.geofence.vertices()
    return np.array([[geofence.signed_distance(poly, float(p[0]), float(p[1])) for p in row] for row in states])


# ------------------------------------------------------------------ the section


def test_off_by_default_and_unknown_keys_refused_by_name():
    sc = scenario.load("paper-cyclic")
    assert not sc.geofence.on and sc.geofence.vertices() == []
    with pytest.raises(ConfigError, match="geofence.ceiling"):
        scenario.load("paper-cyclic", ["geofence.ceiling=3"])
    with pytest.raises(ConfigError, match="geofence.action='rtl'"):
        scenario.load("paper-cyclic", ["geofence.action=rtl"])
    with pytest.raises(ConfigError, match="needs a polygon"):
        scenario.load("paper-cyclic", ["geofence.enable=true"])
    with pytest.raises(ConfigError, match="not both"):
        scenario.load("paper-cyclic", ["geofence.polygon=[[0, 0], [1, 0], [0, 1]]", "geofence.x_min=0"])
    with pytest.raises(ConfigError, match="simple polygon"):  # a bow tie
        scenario.load("paper-cyclic", ["geofence.enable=true", "geofence.polygon=[[0, 0], [5, 5], [5, 0], [0, 5]]"])
    with pytest.raises(ConfigError, match="no room"):
        scenario.load("paper-cyclic", ["geofence.alt_max=1.5", "geofence.margin=1"])


def test_a_polygon_or_a_box():
    sc = scenario.load("paper-cyclic", ["geofence.polygon=[[-3, -4], [12, -4], [12, 4], [-3, 4]]",
                                        "geofence.enable=true"])
    assert sc.geofence.vertices() == [(-3, -4), (12, -4), (12, 4), (-3, 4)]
    sc.resolve()
    box = scenario.load("paper-cyclic", BOX).geofence.vertices()
    assert box == [(-3, -4), (11.6, -4), (11.6, 4), (-3, 4)]
    assert geofence.signed_distance(box, 0.0, 0.0) == pytest.approx(3.0)
    assert geofence.signed_distance(box, 12.6, 0.0) == pytest.approx(-1.0)


def test_existing_scenarios_fly_bit_for_bit_with_the_fence_off():
    base = batch.simulate(scenario.load("paper-cyclic", ["duration=10"]).resolve())
    off = batch.simulate(scenario.load("paper-cyclic", ["duration=10"] + BOX[1:]).resolve())  # enable=false
    assert np.array_equal(base.states, off.states) and np.array_equal(base.inputs, off.inputs)


# ------------------------------------------------------------------ refusals at resolve


def test_a_waypoint_outside_the_fence_is_refused_naming_it():
    with pytest.raises(GeofenceError, match=r"t=60 s: CM \(10, 0\) m is 2.00 m outside the geofence"):
        scenario.load("paper-cyclic", ["geofence.enable=true", "geofence.x_min=-3", "geofence.x_max=8",
                                       "geofence.y_min=-4", "geofence.y_max=4"]).resolve()
    assert issubclass(GeofenceError, FormationError)


def test_a_formation_whose_slot_leaves_the_fence_is_refused():
    # the CM reference (10, 0) is 1.5 m inside, the leader's slot (11, 0) only 0.5 m: inside the 1 m margin
    with pytest.raises(GeofenceError, match="slot of vehicle 1 .* within its margin 1 m"):
        scenario.load("paper-cyclic", ["geofence.enable=true", "geofence.x_min=-3", "geofence.x_max=11.5",
                                       "geofence.y_min=-4", "geofence.y_max=4"]).resolve()
    with pytest.raises(GeofenceError, match="ceiling"):
        scenario.load("paper-cyclic", BOX + ["geofence.alt_max=1.2"]).resolve()


def test_sim_bridge_batch_exits_2_on_a_fence_refusal(tmp_path):
    exe = Path(sys.executable).parent / "sim-bridge"
    p = subprocess.run([str(exe), "batch", "--scenario", "paper-cyclic", "--set", "geofence.enable=true", "--set",
                        "geofence.x_min=-3", "--set", "geofence.x_max=8", "--set", "geofence.y_min=-4",
                        "--set", "geofence.y_max=4", "--out", str(tmp_path / "run")],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == EXIT_USAGE, p.stderr
    assert "outside the geofence" in p.stderr and len(p.stderr.strip().splitlines()) == 1


# ------------------------------------------------------------------ the law's term (batch)


def test_a_vehicle_driven_at_the_fence_stays_inside():
    """paper-cyclic's second leg: the leader runs ahead of the CM (docs/reproduction.md) to
    x = 11.89 m; with the fence at x = 11.6 m (slot at 11 m, margin 0.5 m) the term holds it
    inside at every sample, and the formation still arrives."""
    free = scenario.load("paper-cyclic", BOX[1:])  # the same box, off
    r0 = batch.simulate(free.resolve())
    fenced = scenario.load("paper-cyclic", BOX)
    r = batch.simulate(fenced.resolve())
    d0 = _inside(fenced, r0.states[:, 0])
    d = _inside(fenced, r.states[:, 0])
    assert d0.min() < -0.2  # without the term the leader crosses the fence
    assert d.min() > TOL_M, d.min()  # with it every vehicle is inside at every sample
    assert d.min() > 0.25  # measured: 0.317 m inside, at t = 86.2 s
    cm = r.states[-1, 0, :, :2].mean(axis=0)
    np.testing.assert_allclose(cm, [10.0, 0.0], atol=0.01)
    # the inputs keep the paper's bounds (the term is inside sigma_1)
    assert np.abs(r.inputs[:, 0, :, 2]).max() <= 3.0 + 1e-9 and np.abs(r.inputs[:, 0, :, 1]).max() <= 2.0 + 1e-9


def _hover_in_wind(on, xmin, margin, wind):
    ov = ["dynamics.model=si", f"wind.mean_mps=[{wind[0]}, 0.0, 0.0]", f"wind.gust_std_mps={wind[1]}",
          "duration=60", "reference.waypoints=[{t=0.0, x=0.0, y=0.0}]",
          "vehicles.initial_positions=[[0.0, 1.5, 0.0], [0.5, -0.5, 0.0], [-0.2, -1.0, 0.0]]",
          f"geofence.enable={on}", f"geofence.x_min={xmin}", "geofence.x_max=4", "geofence.y_min=-4",
          "geofence.y_max=4", f"geofence.margin={margin}"]
    sc = scenario.load("paper-cyclic", ov)
    return _inside(sc, batch.simulate(sc.resolve()).states[:, 0]).min()


def test_wind_towards_the_fence():
    """The SI model hovering at (0, 0) with vehicles 2 and 3's slots 0.7 m from the fence
    (x_min = -1.2 m, margin 0.5 m), a 3 m/s wind towards it with 1.5 m/s gusts: inside
    throughout (measured 0.425 m at the closest). A wind beyond the term's authority (4 m/s,
    3 m/s gusts, slots 0.35 m from the fence, margin 0.3 m) pushes a vehicle out all the
    same, less far than without it (measured 0.076 m out against 1.22 m; 0.83 m before the
    push's normalised authority): what the companion's breach action (docs/companion.md,
    Geofence) is for."""
    assert _hover_in_wind("true", -1.2, 0.5, (-3.0, 1.5)) > 0.4
    strong_on = _hover_in_wind("true", -0.85, 0.3, (-4.0, 3.0))
    strong_off = _hover_in_wind("false", -0.85, 0.3, (-4.0, 3.0))
    assert strong_off < strong_on < 0 and strong_on - strong_off > 0.3


# ------------------------------------------------------------------ the step


def test_fence_push_is_bounded_and_points_inside():
    m = scenario.load("paper-cyclic", BOX).resolve()
    fp = step.fleet_params(m, 1.0, False)
    assert fp[step.FP_FENCE_N] == 4
    res = np.zeros(3)
    step.fence_push(np.array([0.0, 0.0, 1.0, 0.0]), np.zeros(3), fp, res)
    assert list(res) == [0.0, 0.0, 0.0]  # deep inside
    for x, expect_w in ((11.35, 0.5), (11.6, 1.0), (12.5, 1.0)):
        step.fence_push(np.array([x, 0.0, 1.0, 0.0]), np.zeros(3), fp, res)
        assert res[0] == pytest.approx(expect_w)
        bound = max(fp[step.FP_FENCE_LEVEL], fp[step.FP_FENCE_AUTH])  # 0.75, 0.75 on the paper model
        assert res[1] < 0 and abs(res[2]) < 1e-12 and np.hypot(res[1], res[2]) <= bound + 1e-12
    # moving towards the boundary it acts earlier (the distance predicted over lag and braking)
    step.fence_push(np.array([10.0, 0.0, 1.0, 0.0]), np.array([0.5, 0.0, 0.0]), fp, res)
    assert 0.0 < res[0] <= 1.0 and res[1] < 0


def test_the_fence_term_reads_the_boundary_the_vehicle_heads_for():
    """At (5, 3) in the box (x up to 11.6, y up to 4) the nearest boundary is y = 4, 1 m
    away; running north at 2.5 m/s the vehicle stops (lag 2 s + braking at 0.3 g: 15.4 m on)
    beyond x_max: the term acts, pushing south, though the boundary it nears is east."""
    fp = step.fleet_params(scenario.load("paper-cyclic", BOX).resolve(), 1.0, False)
    res = np.zeros(3)
    step.fence_push(np.array([5.0, 3.0, 1.0, 0.0]), np.zeros(3), fp, res)
    assert res[0] == 0.0  # at rest 1 m inside, beyond the 0.5 m margin
    step.fence_push(np.array([5.0, 3.0, 1.0, 0.0]), np.array([2.5, 0.0, 0.0]), fp, res)
    assert res[0] == 1.0 and res[1] < 0 and abs(res[2]) < 1e-12
    # moving along the east boundary, no breach ahead: nothing
    step.fence_push(np.array([2.0, 3.0, 1.0, 0.0]), np.array([0.2, 0.0, 0.0]), fp, res)
    assert res[0] == 0.0


def test_the_si_model_driven_at_the_fence_stays_inside():
    """The SI model (g = 9.81) on paper-cyclic's second leg: the leader runs ahead to
    x = 18.4 m at 4.3 m/s. A fence 1.5 m past its slot (x_max = 12.5 m, margin 1 m) holds it
    inside at every sample with the push's normalised authority (measured 0.092 m inside);
    a push of `level` m alone (geofence.authority=0, 0.076 normalised) lets it out (0.235 m)."""
    box = ["dynamics.model=si", "geofence.enable=true", "geofence.x_min=-3", "geofence.x_max=12.5",
           "geofence.y_min=-4", "geofence.y_max=4", "geofence.margin=1"]
    fenced = scenario.load("paper-cyclic", box)
    r = batch.simulate(fenced.resolve())
    assert _inside(fenced, r.states[:, 0]).min() > 0.05
    np.testing.assert_allclose(r.states[-1, 0, :, :2].mean(axis=0), [10.0, 0.0], atol=0.01)
    weak = scenario.load("paper-cyclic", box + ["geofence.authority=0"])
    assert _inside(weak, batch.simulate(weak.resolve()).states[:, 0]).min() < -0.1


# ------------------------------------------------------------------ the companion


def _statustexts(out):
    """The STATUSTEXTs sent to one port, their chunks (50 characters each) joined."""
    st = [o for o in out if o.msg.get_type() == "STATUSTEXT"]
    if not st:
        return []
    text, texts = "", []
    for o in st:
        if o.port != st[0].port:
            continue
        text += o.msg.text
        if len(o.msg.text) < 50:
            texts.append(text)
            text = ""
    return texts + ([text] if text else [])


def _target(x, y, z=-1.0):
    mask = (mav.POSITION_TARGET_TYPEMASK_VX_IGNORE | mav.POSITION_TARGET_TYPEMASK_VY_IGNORE
            | mav.POSITION_TARGET_TYPEMASK_VZ_IGNORE | mav.POSITION_TARGET_TYPEMASK_AX_IGNORE
            | mav.POSITION_TARGET_TYPEMASK_AY_IGNORE | mav.POSITION_TARGET_TYPEMASK_AZ_IGNORE
            | mav.POSITION_TARGET_TYPEMASK_YAW_IGNORE | mav.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)
    return mav.MAVLink_set_position_target_local_ned_message(0, 1, 191, mav.MAV_FRAME_LOCAL_NED, mask,
                                                             x, y, z, 0, 0, 0, 0, 0, 0, 0, 0)


def test_a_cm_reference_outside_the_fence_is_refused_with_a_statustext():
    b = Bench(sysid=1, overrides=TIGHT)
    b.state(_state(3.0, 2.0, 1.0))
    out = b.ground(_target(9.0, 0.0), Port.GCS)
    texts = _statustexts(out)
    assert any("refused" in t and "outside the geofence" in t for t in texts), texts
    assert (b.c.reference().x, b.c.reference().y) == (3.0, 0.0) and b.c.counters.fence_refused == 1
    # the CM inside but a slot about it in the margin
    out = b.ground(_target(4.0, 0.0), Port.GCS)
    assert any("slot of vehicle 1" in t and "geofence" in t for t in _statustexts(out))
    out = b.ground(_target(2.5, 0.5), Port.GCS)  # inside with every slot
    assert not any("refused" in t for t in _statustexts(out))
    assert (b.c.reference().x, b.c.reference().y) == (2.5, 0.5)


def test_a_take_off_above_the_ceiling_is_refused():
    b = Bench(sysid=1, overrides=TIGHT + ["geofence.alt_max=4"])
    b.state(_state(3.0, 2.0, 1.0))
    cmd = mav.MAVLink_command_long_message(1, 191, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 3.5)
    out = b.ground(cmd, Port.GCS)
    ack, = [o.msg for o in out if o.msg.get_type() == "COMMAND_ACK"]
    assert ack.result == mav.MAV_RESULT_DENIED
    assert any("takeoff refused" in t and "geofence ceiling 4 m" in t for t in _statustexts(out)), _statustexts(out)
    out = b.ground(mav.MAVLink_command_long_message(1, 191, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 2.5),
                   Port.GCS)
    assert [o.msg for o in out if o.msg.get_type() == "COMMAND_ACK"][0].result == mav.MAV_RESULT_ACCEPTED


@pytest.mark.parametrize("action, lands", [("land", True), ("hold", False)])
def test_a_breach_is_announced_once_and_lands_when_configured(action, lands):
    b = Bench(sysid=2, overrides=TIGHT + [f"geofence.action={action}"])
    out = b.state(_state(3.0, 2.0, 1.0))
    assert b.c.flight.state == FlightState.FLYING
    out = b.state(_state(6.0, 0.0, 1.0))  # 0.9 m past x_max
    texts = [t for t in _statustexts(out) if "geofence breached" in t]
    assert len(texts) == 1 and "0.90 m outside" in texts[0], texts
    assert (b.c.flight.state == FlightState.LANDING) == lands
    out = b.state(_state(6.0, 0.0, 1.0))
    assert not any("geofence breached" in t for t in _statustexts(out)) and b.c.fence.breaches == 1


def test_fence_parameters_read_and_set():
    from companion import params

    b = Bench(sysid=1, overrides=TIGHT)
    s = b.c.setup
    assert params.value(s, params.find("FENCE_ENABLE")) == 1.0
    assert params.value(s, params.find("FENCE_MARGIN")) == 1.0
    assert params.value(s, params.find("FENCE_ACTION")) == 1.0  # land
    assert params.PARAMS[-5].name == "FENCE_ENABLE"  # appended: earlier indices do not move
    hold = params.apply(s, params.find("FENCE_ACTION"), 0.0)
    assert hold.scenario.geofence.action == "hold"
    with pytest.raises(FormationError, match="geofence"):  # a margin the reference's slots do not keep
        params.apply(s, params.find("FENCE_MARGIN"), 1.5)


# ------------------------------------------------------------------ the mission protocol


def _download(b, kind=mav.MAV_MISSION_TYPE_FENCE):
    out = b.ground(mav.MAVLink_mission_request_list_message(1, 191, kind), Port.GCS)
    count, = [o.msg for o in out if o.msg.get_type() == "MISSION_COUNT"]
    items = []
    for seq in range(count.count):
        out = b.ground(mav.MAVLink_mission_request_int_message(1, 191, seq, kind), Port.GCS)
        item, = [o.msg for o in out if o.msg.get_type() == "MISSION_ITEM_INT"]
        items.append(item)
    assert b.ground(mav.MAVLink_mission_ack_message(1, 191, mav.MAV_MISSION_ACCEPTED, kind), Port.GCS) == []
    return count, items


def test_the_fence_downloads_over_the_mission_protocol():
    b = Bench(sysid=1, overrides=TIGHT)
    b.state(_state(3.0, 2.0, 1.0))
    count, items = _download(b)
    assert (count.count, count.mission_type, count.target_system) == (4, mav.MAV_MISSION_TYPE_FENCE, 255)
    o = b.c.origin
    poly = b.c.setup.scenario.geofence.vertices()
    for k, it in enumerate(items):
        assert (it.seq, it.command, it.frame, it.param1, it.mission_type) == (
            k, mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, mav.MAV_FRAME_GLOBAL, 4.0, mav.MAV_MISSION_TYPE_FENCE)
        n, e, _ = geodesy.geodetic_to_ned(it.x * 1e-7, it.y * 1e-7, o.alt_m, o)
        assert (n, e) == pytest.approx(poly[k], abs=0.02)  # degE7: about 1 cm
    # past the last vertex, and the mission list, stay empty
    out = b.ground(mav.MAVLink_mission_request_int_message(1, 191, 4, mav.MAV_MISSION_TYPE_FENCE), Port.GCS)
    ack, = [x.msg for x in out if x.msg.get_type() == "MISSION_ACK"]
    assert ack.type == mav.MAV_MISSION_INVALID_SEQUENCE
    assert _download(b, mav.MAV_MISSION_TYPE_MISSION)[0].count == 0


def test_no_fence_no_items():
    b = Bench(sysid=1)
    b.state(_state(3.0, 2.0, 1.0))
    assert _download(b)[0].count == 0


def test_the_console_map_draws_the_fence():
    from groundstation.fleet import FleetModel
    from groundstation.widgets.map_view import render_map

    model = FleetModel()
    model.cm_reference = lambda: (0.0, 0.0)  # type: ignore[method-assign]
    plain = render_map(model, 60, 20, 0.0).plain
    model.fence_xy = [(-3.0, -4.0), (5.0, -4.0), (5.0, 4.0), (-3.0, 4.0)]
    fenced = render_map(model, 60, 20, 0.0).plain
    assert ":" not in plain and fenced.count(":") > 40
