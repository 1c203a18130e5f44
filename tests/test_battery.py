"""Vehicle health: the battery model (pure), the flight controller's SYS_STATUS and
BATTERY_STATUS (fields, units, 1 Hz), the companion's thresholds, landing and relay, and the
console's battery column."""

from __future__ import annotations

import contextlib

import math

import numpy as np
import pytest

from companion import messages, params
from companion.config import Setup
from companion.model import FlightState, Port
from flightcore import scenario
from flightcore.battery import CHARGE_CRITICAL, CHARGE_LOW, CHARGE_OK, BatteryConfig, BatteryState, level
from flightcore.errors import ConfigError
from mavio.codec import FrameCodec
from mavio.link import mavlink2 as mav
from sim_bridge.bridge import battery_messages
from sim_bridge.fleet import FleetSim

from test_companion_vehicle import Bench, _ack, _cmd, _of, _state, _texts


# ------------------------------------------------------------------ the model

def test_current_grows_as_thrust_to_the_three_halves():
    cfg = BatteryConfig()
    assert float(cfg.current_a(0.0)) == pytest.approx(0.6)  # motors stopped: electronics only
    assert float(cfg.current_a(1.0)) == pytest.approx(5.6)  # hover
    assert float(cfg.current_a(2.0)) == pytest.approx(0.6 + 5.0 * 2 ** 1.5)
    assert float(cfg.current_a(-0.5)) == pytest.approx(0.6)  # no negative thrust


def test_voltage_is_linear_in_charge_with_sag_under_load():
    cfg = BatteryConfig()
    assert float(cfg.voltage_v(100.0, 0.0)) == pytest.approx(12.6)
    assert float(cfg.voltage_v(0.0, 0.0)) == pytest.approx(9.9)
    assert float(cfg.voltage_v(50.0, 10.0)) == pytest.approx(3 * 3.75 - 0.05 * 10.0)


def test_hover_drains_by_coulomb_counting_and_measures_the_flight_time():
    """Hover (thrust 1 weight) at 100 Hz from full: 1500 mAh at 5.6 A, 16.1 min to empty and
    13.7 min to the 15 % critical threshold."""
    cfg = BatteryConfig()
    b = BatteryState(cfg, 1)
    dt, t = 0.01, 0.0
    t_crit = None
    while b.remaining_pct[0] > 0.0:
        b.drain(np.array([1.0]), dt)
        t += dt
        if t_crit is None and b.remaining_pct[0] <= cfg.critical_pct:
            t_crit = t
    assert t / 60.0 == pytest.approx(cfg.hover_minutes(), abs=0.01) and t / 60.0 == pytest.approx(16.07, abs=0.01)
    assert t_crit / 60.0 == pytest.approx(13.66, abs=0.01)
    assert b.consumed_mah[0] == pytest.approx(1500.0, abs=0.1)
    assert b.energy_j[0] / 3600.0 == pytest.approx(16.4, abs=0.2)  # Wh: ~11 V mean under load x 1.5 Ah


def test_per_vehicle_initial_charge_and_charge_states():
    cfg = BatteryConfig(vehicle_initial_pct=(100.0, 25.0, 10.0))
    b = BatteryState(cfg, 4)
    assert b.remaining_pct.tolist() == [100.0, 25.0, 10.0, 100.0]  # the fourth: initial_pct
    assert b.charge_state().tolist() == [CHARGE_OK, CHARGE_LOW, CHARGE_CRITICAL, CHARGE_OK]
    assert [level(p, 30, 15) for p in (31, 30, 16, 15, -0.0)] == [0, 1, 1, 2, 2]


def test_battery_section_is_typed_and_refuses_unknown_keys():
    sc = scenario.load("paper-cyclic", ["battery.capacity_mah=2200", "battery.vehicle_initial_pct=[90, 50]"])
    assert sc.battery.capacity_mah == 2200.0 and sc.battery.vehicle_initial_pct == (90.0, 50.0)
    with pytest.raises(ConfigError, match="unknown key.*battery.capacty_mah.*accepted \\[battery\\]: capacity_mah"):
        scenario.load("paper-cyclic", ["battery.capacty_mah=1"])
    with pytest.raises(ConfigError, match="battery.critical_pct=40.0 must not exceed battery.low_pct=30.0"):
        scenario.load("paper-cyclic", ["battery.critical_pct=40"])
    with pytest.raises(ConfigError, match="vehicle_initial_pct has 4 entries for 3 vehicles"):
        scenario.load("paper-cyclic", ["battery.vehicle_initial_pct=[1, 2, 3, 4]"])
    with pytest.raises(ConfigError, match=r"battery.vehicle_initial_pct\[1\]=120.0 must be in \[0, 100\]"):
        scenario.load("paper-cyclic", ["battery.vehicle_initial_pct=[1, 120]"])


def test_fleetsim_drains_each_battery_by_its_thrust():
    m = scenario.load("paper-cyclic").resolve()
    f = FleetSim(m)
    u = np.array([[1.0, 0, 0, 0], [0.0, 0, 0, 0], [5.0, 0, 0, 0]])  # hover, off, beyond the rotors' 2 weights
    for _ in range(100):  # 1 s
        f.advance(u)
    mah = f.battery.consumed_mah
    assert mah == pytest.approx([5.6 / 3.6, 0.6 / 3.6, (0.6 + 5.0 * 2 ** 1.5) / 3.6], rel=1e-9)


# ------------------------------------------------------------------ the FC's messages

def test_draining_many_periods_at_once_gives_the_numbers_of_one_drain_per_period():
    """BatteryState.drain_periods against drain() per period, bit for bit (the bridge drains
    25 periods at a time, FleetSim.settle), through empty packs and with several vehicles."""
    cfg = scenario.load("paper-cyclic", ["battery.capacity_mah=20", "battery.vehicle_initial_pct=[100, 40, 3]"]
                        ).battery
    rng = np.random.default_rng(7)
    thrust = rng.uniform(0.0, 2.0, size=(400, 3))
    one, many = BatteryState(cfg, 3), BatteryState(cfg, 3)
    for row in thrust:
        one.drain(row, 0.01)
    for k in range(0, 400, 37):  # uneven batches, a last short one
        many.drain_periods(thrust[k:k + 37], 0.01)
    many.drain_periods(thrust[:0], 0.01)  # none: nothing changes
    for name in ("consumed_mah", "energy_j", "current_a", "voltage_v", "remaining_pct"):
        assert np.array_equal(getattr(one, name), getattr(many, name)), name
    assert one.remaining_pct[2] == 0.0 and 0.0 < one.remaining_pct[0] < 100.0  # emptied and not


def test_fleetsim_settles_the_periods_it_left_before_any_read():
    m = scenario.load("paper-cyclic", []).resolve()
    f, g = FleetSim(m), FleetSim(m)
    u = np.array([[1.0, 0.0, 0.0, 0.0], [1.3, 0.0, 0.0, 0.0], [0.4, 0.0, 0.0, 0.0]])
    ref = BatteryState(m.scenario.battery, 3)
    for k in range(60):
        f.advance(u)
        g.advance(u)
        ref.drain(np.clip(u[:, 0], 0.0, m.scenario.dynamics.thrust_to_weight), f.tick_s)
        if k % 7 == 0:
            g.settle(at_least=5)  # as the bridge does: only once enough periods are left
    for fleet in (f, g):
        assert np.array_equal(fleet.battery.consumed_mah, ref.consumed_mah)
        assert np.array_equal(fleet.battery.energy_j, ref.energy_j)


def test_flight_controller_messages_carry_the_pack_in_mavlink_units():
    cfg = BatteryConfig(vehicle_initial_pct=(100.0, 14.0))
    b = BatteryState(cfg, 2)
    for _ in range(100):
        b.drain(np.array([1.0, 1.0]), 0.01)
    enc = FrameCodec(2, mav.MAV_COMP_ID_AUTOPILOT1)
    sys_status, status = (enc.relay(m) for m in battery_messages(mav.MAVLink(None, 2, 1), b, 1))
    v = float(b.voltage_v[1])
    assert sys_status.voltage_battery == round(v * 1000) and sys_status.current_battery == 560  # mV, cA
    assert sys_status.battery_remaining == 14
    bit = mav.MAV_SYS_STATUS_SENSOR_BATTERY
    assert sys_status.onboard_control_sensors_present & bit and sys_status.onboard_control_sensors_enabled & bit
    assert not sys_status.onboard_control_sensors_health & bit  # critical: unhealthy
    assert (status.id, status.battery_function, status.type) == (0, mav.MAV_BATTERY_FUNCTION_ALL,
                                                                 mav.MAV_BATTERY_TYPE_LIPO)
    assert status.voltages[:3] == [round(v * 1000 / 3)] * 3 and status.voltages[3:] == [65535] * 7
    assert status.current_battery == 560 and status.current_consumed == 2 and status.battery_remaining == 14
    assert status.charge_state == mav.MAV_BATTERY_CHARGE_STATE_CRITICAL and status.temperature == 32767
    assert status.time_remaining == round((0.14 * 1500 - 5.6 / 3.6) / 5.6 * 3.6)  # s, at this current
    ok, _ = battery_messages(mav.MAVLink(None, 1, 1), b, 0)
    assert ok.onboard_control_sensors_health & bit and ok.battery_remaining == 100


class _Recorder:
    """A Link stand-in that keeps what the bridge sends."""

    def __init__(self, sysid):
        self.mav = mav.MAVLink(None, sysid, 1)
        self.sent = []

    def send(self, msg):
        self.sent.append(msg)

    def send_fields(self, items):  # as mavio.link.Link.send_fields: cls(*fields) of each, in order
        for cls, fields in items:
            self.send(cls(*fields))

    def batch(self):
        return contextlib.nullcontext()


def test_bridge_sends_both_at_one_hertz_of_simulated_time_before_the_state():
    from sim_bridge.bridge import Bridge, BridgeOptions, VehicleFC

    m = scenario.load("paper-cyclic").resolve()
    br = Bridge.__new__(Bridge)  # just the send path: no links, no loop
    br.fleet = FleetSim(m)
    br._next_battery_sim = 0.0
    v = VehicleFC(1, _Recorder(1))  # type: ignore[arg-type]
    for k in range(250):  # 2.5 s at 100 Hz
        t = k * 0.01
        br._send_state(v, br.fleet.states[0], int(round(t * 1000)), br._battery_due(t))
    kinds = [msg.get_type() for msg in v.link.sent]
    assert kinds.count("SYS_STATUS") == 3 and kinds.count("BATTERY_STATUS") == 3  # t = 0, 1, 2 s
    assert kinds[:4] == ["SYS_STATUS", "BATTERY_STATUS", "ATTITUDE", "LOCAL_POSITION_NED"]
    at = [k for k, kind in enumerate(kinds) if kind == "SYS_STATUS"]
    assert [kinds[:i].count("LOCAL_POSITION_NED") for i in at] == [0, 100, 200]
    assert BridgeOptions().duration_s > 0


# ------------------------------------------------------------------ the companion

def _fc_battery(bench, pct, mv=11000, ca=560, charge=mav.MAV_BATTERY_CHARGE_STATE_OK):
    bit = mav.MAV_SYS_STATUS_SENSOR_BATTERY
    ss = mav.MAVLink_sys_status_message(bit, bit, bit, 0, mv, ca, pct, 0, 0, 0, 0, 0, 0)
    bs = mav.MAVLink_battery_status_message(0, 1, 1, 32767, [mv // 3] * 3 + [65535] * 7, ca, 100, 10, pct, 600,
                                            charge, [0] * 4, 0, 0)
    bench.c.receive(Port.AUTOPILOT, bench.fc.relay(ss))
    bench.c.receive(Port.AUTOPILOT, bench.fc.relay(bs))


def test_low_battery_warns_once_and_critical_lands_once():
    b = Bench(sysid=3)
    b.state(_state(0.0, 1.0, 1.0))
    _fc_battery(b, 31)
    assert _texts(b.state(_state(0.0, 1.0, 1.0))) == []
    _fc_battery(b, 30)
    assert _texts(b.state(_state(0.0, 1.0, 1.0))) == ["battery low: 30% 11.0 V"]
    out = _of(b.state(_state(0.0, 1.0, 1.0)), "STATUSTEXT")
    assert out == []  # once
    _fc_battery(b, 15, mv=10480)
    out = b.state(_state(0.0, 1.0, 1.0))
    assert _texts(out) == ["battery critical: 15% 10.5 V: landing"]
    st = [m for m in _of(out, "STATUSTEXT", Port.RADIO)]
    assert st[0].severity == mav.MAV_SEVERITY_CRITICAL
    assert b.c.flight.state == FlightState.LANDING
    hb = [m for _ in range(10) for m in _of(b.state(_state(0.0, 1.0, 1.0)), "HEARTBEAT", Port.RADIO)]
    assert hb and hb[0].custom_mode == FlightState.LANDING  # announced in its slot (< 100 ms): others contract it out
    _fc_battery(b, 14)
    assert _texts(b.state(_state(0.0, 1.0, 0.9))) == []
    assert b.c.flight.state == FlightState.LANDING


def test_straight_to_critical_on_the_ground_refuses_the_take_off():
    b = Bench(sysid=1, overrides=["companion.autostart=false"])
    _fc_battery(b, 10)
    out = b.state(_state(0.0, 0.0, 0.0))
    assert _texts(out) == ["battery critical: 10% 11.0 V: take-off refused"]
    assert _ack(b.ground(_cmd(mav.MAV_CMD_COMPONENT_ARM_DISARM, p1=1))).result == mav.MAV_RESULT_ACCEPTED
    out = b.ground(_cmd(mav.MAV_CMD_NAV_TAKEOFF))
    assert _ack(out).result == mav.MAV_RESULT_DENIED and b.c.flight.state == FlightState.ARMED
    assert _texts(out) == ["takeoff refused: battery critical (10%)"]


def test_thresholds_are_per_vehicle_parameters():
    b = Bench(sysid=2, overrides=["battery.low_pct=50", "battery.critical_pct=20"])
    low, crit = params.find("BATT_LOW_PCT"), params.find("BATT_CRIT_PCT")
    assert not params.PARAMS[low].fleet and not params.PARAMS[crit].fleet
    assert params.value(b.c.setup, low) == 50.0 and params.value(b.c.setup, crit) == 20.0
    out = b.ground(mav.MAVLink_param_set_message(2, 191, b"BATT_CRIT_PCT", 25.0, mav.MAV_PARAM_TYPE_REAL32))
    assert _of(out, "PARAM_VALUE")[0].param_value == 25.0 and b.c.setup.scenario.battery.critical_pct == 25.0
    out = b.ground(mav.MAVLink_param_set_message(2, 191, b"BATT_CRIT_PCT", 60.0, mav.MAV_PARAM_TYPE_REAL32))
    assert _of(out, "PARAM_VALUE")[0].param_value == 25.0  # refused: above BATT_LOW_PCT
    assert any("must not exceed" in t for t in _texts(out))
    b.state(_state(1.0, 0.0, 1.0))
    _fc_battery(b, 25)
    assert _texts(b.state(_state(1.0, 0.0, 1.0))) == ["battery critical: 25% 11.0 V: landing"]


def test_sys_status_is_relayed_at_one_hertz_in_its_own_slot():
    b = Bench(sysid=2)
    seen = []
    for k in range(300):  # 3 s
        if k % 100 == 0:
            _fc_battery(b, 80 - k // 100, mv=12000)
        out = b.state(_state(1.0, 0.0, 1.0), t_ms=10 * k)
        for m in _of(out, "SYS_STATUS", Port.RADIO):
            seen.append((10 * k, m))
        assert len(_of(out, "SYS_STATUS", Port.GCS)) == len(_of(out, "SYS_STATUS", Port.RADIO))
    # vehicle 2 of 3: (1/3 + 5) broadcast periods of 100 ms after its first state, then every second
    assert [t for t, _ in seen] == [540, 1540, 2540]  # 533 ms, on the 10 ms steps
    m = seen[-1][1]
    assert (m.voltage_battery, m.current_battery, m.battery_remaining) == (12000, 560, 78)
    assert m.onboard_control_sensors_health & mav.MAV_SYS_STATUS_SENSOR_BATTERY


def test_no_battery_report_no_relay():
    b = Bench(sysid=1)
    out = []
    for k in range(200):
        out += b.state(_state(1.0, 0.0, 1.0), t_ms=10 * k)
    assert _of(out, "SYS_STATUS") == [] and b.c.counters.ignored == 0
    assert not math.isnan(b.c.command[0])


def test_critical_relay_marks_the_battery_unhealthy():
    b = Bench(sysid=1)
    _fc_battery(b, 5)
    b.state(_state(1.0, 0.0, 1.0))
    m = b.c.battery.sys_status()
    assert m.battery_remaining == 5 and not m.onboard_control_sensors_health & mav.MAV_SYS_STATUS_SENSOR_BATTERY


def test_setup_keeps_the_battery_section():
    s = Setup.load("paper-cyclic", ["battery.critical_pct=12"])
    assert s.scenario.battery.critical_pct == 12.0
    assert messages.heartbeat(True, 2, True, 4).custom_mode == 2


# ------------------------------------------------------------------ the console

def _relayed(sysid, pct, mv, healthy=True):
    enc = FrameCodec(sysid, mav.MAV_COMP_ID_ONBOARD_COMPUTER)
    bit = mav.MAV_SYS_STATUS_SENSOR_BATTERY
    return enc.relay(mav.MAVLink_sys_status_message(bit, bit, bit if healthy else 0, 0, mv, 560, pct,
                                                    0, 0, 0, 0, 0, 0, 0, 0, 0))


def test_console_reads_the_battery_and_colours_it_by_the_vehicles_thresholds():
    from groundstation.fleet import FleetModel
    from groundstation.widgets.fleet_table import COLUMNS, row_cells

    model = FleetModel()
    model.ingest(_relayed(1, 78, 11900), 1.0)
    model.ingest(_relayed(2, 30, 10900), 1.0)
    model.ingest(_relayed(3, 15, 10500), 1.0)
    v1, v2, v3 = (model.vehicles[i] for i in (1, 2, 3))
    assert (v1.battery_pct, v1.battery_v, v1.battery_a) == (78, 11.9, 5.6)
    assert [model.battery_level(v) for v in (v1, v2, v3)] == [0, 1, 2]  # the default 30 / 15 %
    col = [k for k, _ in COLUMNS].index("batt")
    cells = [row_cells(model, v, 1.0, 2.0)[col] for v in (v1, v2, v3)]
    assert [c.plain for c in cells] == ["78/11.9", "30/10.9", "15/10.5"]
    assert [str(c.style) for c in cells] == ["bold", "bold yellow", "bold white on red"]  # the leader bold
    # thresholds from the vehicle's own parameters once read
    model.ingest(FrameCodec(1, 191).relay(messages.param_value("BATT_LOW_PCT", 80.0, 34, 32)), 2.0)
    assert model.battery_level(v1) == 1
    # a vehicle that says its battery is unhealthy is critical whatever its percent
    model.ingest(_relayed(2, 40, 11000, healthy=False), 3.0)
    assert model.battery_level(v2) == 2
    model.ingest(mav_unknown := _relayed(4, -1, 65535), 3.0)
    assert mav_unknown.battery_remaining == -1
    v4 = model.vehicles[4]
    assert (v4.battery_pct, v4.battery_v, model.battery_level(v4)) == (None, None, 0)
    assert row_cells(model, v4, 3.0, 2.0)[col].plain == "-"


def test_critical_while_landing_already_keeps_the_landing():
    b = Bench(sysid=2)
    b.state(_state(1.0, 0.0, 1.0))
    assert _ack(b.ground(_cmd(mav.MAV_CMD_NAV_LAND, target=2))).result == mav.MAV_RESULT_ACCEPTED
    for _ in range(50):  # half a second of descent
        b.state(_state(1.0, 0.0, 1.0))
    ramp = b.c.flight.land_alt
    _fc_battery(b, 12)
    assert _texts(b.state(_state(1.0, 0.0, 1.0))) == ["battery critical: 12% 11.0 V: landing"]
    assert b.c.flight.state == FlightState.LANDING and b.c.flight.land_alt < ramp  # the ramp goes on, not restarted


def test_only_battery_0_counts_and_empty_is_an_emergency():
    b = Bench(sysid=1)
    other = mav.MAVLink_battery_status_message(1, 1, 1, 32767, [65535] * 10, 100, 5, 1, 3, 60, 3, [0] * 4, 0, 0)
    b.c.receive(Port.AUTOPILOT, b.fc.relay(other))
    assert not b.c.battery.heard
    s = BatteryState(BatteryConfig(vehicle_initial_pct=(0.0,)), 1)
    assert s.charge_state().tolist() == [mav.MAV_BATTERY_CHARGE_STATE_EMERGENCY]
    assert float(s.voltage_v[0]) == pytest.approx(9.9 - 0.05 * 0.6)  # empty, electronics only


def test_the_batch_radio_offers_the_sys_status_frames_too():
    """The batch engine's companions put SYS_STATUS on the air in its slot, as SITL's do: one
    frame a second per vehicle: 10 each in 10 s (from 0.5 s, its slot), against the single
    first one at 0.01 Hz."""
    from sim_bridge import batch, channel
    from sim_bridge.radio import RadioConfig

    def offered(rate):
        sc = ["duration=10", "sim.link=radio", f"companion.battery_rate_hz={rate}"]
        return batch.simulate(scenario.load("paper-cyclic", sc).resolve()).radio_summary()["frames_offered"]

    assert offered(1.0) - offered(0.01) == 3 * 9
    with_batt = channel.node_budget(RadioConfig(), 10.0)
    without = channel.node_budget(RadioConfig(), 10.0, battery_rate_hz=0.0)
    # one signed SYS_STATUS a second: 31 + 25 = 56 bytes, (6 + 11 + 56) * 8 / 250 kb/s = 2.336 ms
    # on air, + the mean backoff 3.5 * 20 symbols (1.12 ms), CCA 8 (0.128 ms), turnaround 12
    # (0.192 ms) and an LIFS of 40 (0.64 ms) at 16 us a symbol: 4.416 ms of channel a second
    sys_status_s = (6 + 11 + 56) * 8 / 250e3 + (3.5 * 20 + 8 + 12 + 40) * 16e-6
    assert (with_batt - without) == pytest.approx(sys_status_s, rel=1e-9)
