"""The console's interactions, driven with Textual's Pilot on the real app (make_app) over an
in-memory source: what each key or entry sends, what the panels show."""

from __future__ import annotations

import math
import time

import pytest
from pymavlink.dialects.v20 import common as mav

from groundstation import commands
from groundstation.app import make_app
from groundstation.screens import HelpScreen
from groundstation.widgets import EventLog, FleetTable, FormationPanel, YawStick
from groundstation.widgets.fleet_table import STALE_STYLE
from textual.widgets import Input, Select, Static

from gcs_support import loaded_source, run_async, settle, wait_until

SIZE = (120, 40)


def _sent(src, kind, **fields):
    return [m for m in src.sent_of(kind) if all(getattr(m, k) == v for k, v in fields.items())]


@run_async
async def test_yaw_stick_keys_send_manual_control_at_10_hz():
    src, _, n = loaded_source(3, clock=time.time)
    app = make_app(src)
    async with app.run_test(size=SIZE) as pilot:
        await settle(pilot, app, n)
        await pilot.press("right_square_bracket", "right_square_bracket")
        assert app.controls.stick.latched == pytest.approx(0.5)
        assert "r=+0.50" in str(app.screen.query_one(YawStick).render())
        t0 = len(src.sent_of("MANUAL_CONTROL"))
        await pilot.pause(1.0)
        sent = src.sent_of("MANUAL_CONTROL")
        per_s = len(sent) - t0
        assert 7 <= per_s <= 12, f"{per_s} MANUAL_CONTROL in 1 s, expected ~10"
        assert all(m.target == 1 and m.r == 500 for m in sent[-per_s:])
        await pilot.press("left_square_bracket", "left_square_bracket", "left_square_bracket")
        assert app.controls.stick.latched == pytest.approx(-0.25)
        await pilot.pause(0.3)
        assert src.sent_of("MANUAL_CONTROL")[-1].r == -250
        await pilot.press("backslash")
        await pilot.pause(0.5)
        after = src.sent_of("MANUAL_CONTROL")
        assert after[-1].r == 0
        quiet = len(after)
        await pilot.pause(0.5)
        assert len(src.sent_of("MANUAL_CONTROL")) == quiet, "a centred stick goes quiet after its release frames"


@run_async
async def test_formation_panel_refuses_unstable_change_and_sends_nothing():
    src, _, n = loaded_source(6)
    app = make_app(src, scenario="paper-cyclic")
    async with app.run_test(size=SIZE) as pilot:
        await settle(pilot, app, n)
        panel = app.screen.query_one(FormationPanel)
        panel.query_one("#fp-shape", Select).value = "polygon"
        panel.query_one("#fp-topo", Select).value = "complete"
        panel.query_one("#fp-norm", Select).value = False
        panel.query_one("#fp-gain", Input).value = "1"
        await pilot.pause(0.1)
        verdict = str(panel.query_one("#fp-verdict", Static).render())
        assert "REFUSED" in verdict and "unstable" in verdict and "complete topology of 6" in verdict
        before = len(src.sent)
        await pilot.click("#fp-apply")
        await pilot.pause(0.1)
        assert _sent(src, "PARAM_SET") == []
        assert all(m.get_type() in ("HEARTBEAT", "PARAM_REQUEST_READ") for m in src.sent[before:])
        assert "not sent" in str(panel.query_one("#fp-verdict", Static).render())
        assert any("formation change not sent" in e.text for e in app.model.events)


@run_async
async def test_valid_formation_change_is_one_fleet_wide_param_set_at_a_time_and_shows_echoes():
    """Apply sends each parameter once, to target_system 0 (the fleet-wide form: the leader
    proposes it to the fleet, companion/agreement.py), the next one when every vehicle has
    echoed it; a refusal (the coordinator's STATUSTEXT) stops the sequence."""
    src, fleet, n = loaded_source(3)
    app = make_app(src, scenario="paper-cyclic")
    async with app.run_test(size=SIZE) as pilot:
        await settle(pilot, app, n)
        panel = app.screen.query_one(FormationPanel)
        panel.query_one("#fp-shape", Select).value = "line-y"
        panel.query_one("#fp-spacing", Input).value = "1.2"
        panel.query_one("#fp-topo", Select).value = "chain"
        await pilot.pause(0.1)
        assert "OK: consistent line-y of 3" in str(panel.query_one("#fp-verdict", Static).render())
        await pilot.click("#fp-apply")
        order = [name for name, _ in app.controls.fleet_queue]
        # line-y is SHAPES[2], chain TOPOLOGY_KINDS[0]
        want = {"FORM_SHAPE": 2.0, "FORM_SPACING": 1.2, "TOPO_KIND": 0.0}
        first = app.controls.fleet_set.name
        assert sorted([first] + order) == sorted(want)
        for k, name in enumerate([first] + order):
            await wait_until(pilot, lambda: len(_sent(src, "PARAM_SET")) >= k + 1, what=f"PARAM_SET {name}")
            await pilot.pause(0.1)
            sets = _sent(src, "PARAM_SET")
            assert len(sets) == k + 1  # one at a time
            m = sets[-1]
            assert (m.param_id, m.target_system, m.target_component) == (name, 0, 0)
            assert round(m.param_value, 5) == want[name]
            if name == "TOPO_KIND":  # the leader refuses it for the fleet
                src.push(fleet.statustext(1, "TOPO_KIND refused: chain is not allowed here"))
                break
            for i in (1, 2, 3):
                src.push(fleet.reply(i, mav.MAVLink_param_value_message(
                    name.encode(), m.param_value, mav.MAV_PARAM_TYPE_REAL32, 25, 4)))
        await wait_until(pilot, lambda: all(r.status != "pending" for r in app.model.params.values()),
                         what="echoes")
        await pilot.pause(0.2)
        app.refresh_views()
        await pilot.pause()
        echo = str(panel.query_one("#fp-echo", Static).render())
        done = [name for name in want if name != "TOPO_KIND" and
                ([first] + order).index(name) < ([first] + order).index("TOPO_KIND")]
        for name in done:
            assert f"{name} 3/3 ok" in echo
        assert "TOPO_KIND 0/3 ok refused by 1,2,3" in echo and "chain is not allowed" in echo
        assert app.controls.fleet_set is None and not app.controls.fleet_queue
        assert any("formation change stopped at TOPO_KIND" in e.text for e in app.model.events)


@run_async
async def test_apply_runs_the_simulated_check_from_the_live_states_and_warns_without_refusing():
    """A 5 s scenario: reshaping into a line cannot settle in it. The change is sent anyway,
    the panel shows the check's line in yellow and the event log has the warning."""
    src, _, n = loaded_source(3)
    app = make_app(src, scenario="paper-cyclic", overrides=("duration=5",))
    async with app.run_test(size=SIZE) as pilot:
        await settle(pilot, app, n)
        panel = app.screen.query_one(FormationPanel)
        panel.query_one("#fp-shape", Select).value = "line-y"
        panel.query_one("#fp-spacing", Input).value = "3"
        await pilot.pause(0.1)
        assert "simulated check" not in str(panel.query_one("#fp-verdict", Static).render())  # edits: linear only
        await pilot.click("#fp-apply")
        await wait_until(pilot, lambda: len(_sent(src, "PARAM_SET")) >= 1, what="the first fleet-wide PARAM_SET")
        assert all(m.target_system == 0 for m in _sent(src, "PARAM_SET"))  # sent to the fleet, not refused
        shown = panel.query_one("#fp-verdict", Static).render()
        text = str(shown)
        assert "linear-zone settling estimate ~29.9 s" in text
        assert "WARNING: simulated check (5 s, from the live states): does NOT settle" in text
        assert any("yellow" in str(span.style) for span in shown.spans)
        warn = [e for e in app.model.events
                if e.text.startswith("warning: the formation does not settle within the 5 s")]
        assert len(warn) == 1 and warn[0].severity == mav.MAV_SEVERITY_WARNING
        assert any("formation change queued for 3 vehicles" in e.text and "does NOT settle" in e.text
                   for e in app.model.events)


@run_async
async def test_stale_vehicle_turns_red_and_failsafe_is_shown():
    src, fleet, n = loaded_source(3, seconds=6.0, silent_after={3: 3.0})
    fleet.system_status[1] = mav.MAV_STATE_CRITICAL
    src.push_many([(src.t, m) for m in fleet.messages_at(6.0, full=True) if m.get_srcSystem() == 2])
    app = make_app(src)
    async with app.run_test(size=SIZE) as pilot:
        await settle(pilot, app, n)
        table = app.screen.query_one(FleetTable)
        row3 = table.get_row("3")
        row1 = table.get_row("1")
        assert all(STALE_STYLE in str(c.style) for c in row3), "vehicle 3 unheard for 3 s must be red"
        assert float(row3[9].plain) == pytest.approx(3.0, abs=0.15)
        assert not any("red" in str(c.style) for c in row1[:-1])
        row2 = table.get_row("2")
        assert row2[10].plain == "FAILSAFE" and "red" in str(row2[10].style)
        assert any("vehicle 2 in FAILSAFE" in e.text for e in app.model.events)


@run_async
async def test_arm_takeoff_land_keys_and_command_acks():
    src, fleet, n = loaded_source(3)
    app = make_app(src)
    async with app.run_test(size=SIZE) as pilot:
        await settle(pilot, app, n)
        await pilot.press("down")  # cursor to vehicle 2
        await pilot.pause(0.05)
        await pilot.press("a")
        arm = _sent(src, "COMMAND_LONG", command=mav.MAV_CMD_COMPONENT_ARM_DISARM)
        assert [(m.target_system, m.target_component, m.param1) for m in arm] == [(2, 191, 1.0)]
        await pilot.press("T")
        to = _sent(src, "COMMAND_LONG", command=mav.MAV_CMD_NAV_TAKEOFF)
        assert sorted(m.target_system for m in to) == [1, 2, 3]
        await pilot.press("l", "L")
        land = _sent(src, "COMMAND_LONG", command=mav.MAV_CMD_NAV_LAND)
        assert sorted(m.target_system for m in land) == [1, 2, 2, 3]
        src.push(fleet.reply(2, mav.MAVLink_command_ack_message(mav.MAV_CMD_COMPONENT_ARM_DISARM,
                                                                mav.MAV_RESULT_ACCEPTED, 0, 0, 255, 190)))
        src.push(fleet.reply(3, mav.MAVLink_command_ack_message(mav.MAV_CMD_NAV_TAKEOFF,
                                                                mav.MAV_RESULT_DENIED, 0, 0, 255, 190)))
        await wait_until(pilot, lambda: sum(e.kind == "ack" for e in app.model.events) == 2, what="acks")
        app.refresh_views()
        await pilot.pause()
        lines = "\n".join(str(line.text) for line in app.screen.query_one(EventLog).lines)
        assert "ARM_DISARM: ACCEPTED" in lines and "TAKEOFF: DENIED" in lines
        assert "sent ARM -> 2" in lines


@run_async
async def test_waypoint_and_heading_entries_send_targets_to_the_leader_in_ned():
    src, _, n = loaded_source(3)
    app = make_app(src)
    async with app.run_test(size=SIZE) as pilot:
        await settle(pilot, app, n)
        app.screen.query_one("#wp-x", Input).value = "3"
        app.screen.query_one("#wp-y", Input).value = "-2"
        app.screen.query_one("#wp-alt", Input).value = "1.5"
        await pilot.click("#wp-go")
        app.screen.query_one("#hd-deg", Input).value = "30"
        await pilot.click("#hd-set")
        await pilot.pause(0.05)
        wp, hd = src.sent_of("SET_POSITION_TARGET_LOCAL_NED")
        assert (wp.target_system, wp.x, wp.y, wp.z) == (1, 3.0, -2.0, -1.5)
        assert wp.type_mask & commands.MASK_YAW and not wp.type_mask & commands.MASK_Z
        assert wp.time_boot_ms == 5000  # stamped with the fleet's simulated time
        assert hd.type_mask == commands.MASK_HEADING_ONLY
        assert hd.yaw == pytest.approx(math.radians(30), abs=1e-6)
        app.screen.query_one("#wp-x", Input).value = "north"
        await pilot.click("#wp-go")
        await pilot.pause(0.05)
        assert len(src.sent_of("SET_POSITION_TARGET_LOCAL_NED")) == 2, "a bad entry sends nothing"


@run_async
async def test_help_screen_opens_with_f1_and_question_mark():
    src, _, n = loaded_source(3)
    app = make_app(src)
    async with app.run_test(size=SIZE) as pilot:
        await settle(pilot, app, n)
        await pilot.press("f1")
        assert isinstance(app.screen, HelpScreen)
        await pilot.press("escape")
        assert not isinstance(app.screen, HelpScreen)
        await pilot.press("question_mark")
        assert isinstance(app.screen, HelpScreen)


@run_async
async def test_console_heartbeat_is_gcs_255_190_at_1_hz():
    src, _, n = loaded_source(3, clock=time.time)
    app = make_app(src)
    async with app.run_test(size=SIZE) as pilot:
        await settle(pilot, app, n)
        n0, t0 = len(src.sent_of("HEARTBEAT")), time.time()
        await pilot.pause(2.2)
        hb = src.sent_of("HEARTBEAT")
        elapsed = time.time() - t0  # a loaded host stretches the pause: count against the clock
        assert abs((len(hb) - n0) - elapsed) <= 1.5, (len(hb) - n0, elapsed)
        assert all(m.type == mav.MAV_TYPE_GCS for m in hb)
        frame = src._mav  # the source packs as the ground station
        assert (frame.srcSystem, frame.srcComponent) == (255, 190)
