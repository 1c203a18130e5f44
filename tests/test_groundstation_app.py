"""The console's interactions, driven with Textual's Pilot on the real app (make_app) over an
in-memory source: what each key or entry sends, what the panels show."""

from __future__ import annotations

import math
import time

import pytest
from pymavlink.dialects.v20 import common as mav

from groundstation import commands
from groundstation.app import make_app
from groundstation.screens import ConfirmScreen, HelpScreen
from groundstation.widgets import EventLog, FleetTable, FormationPanel, YawStick
from groundstation.widgets.fleet_table import STALE_STYLE
from textual.widgets import Input, Select, Static

from gcs_support import loaded_source, run_async, settled, wait_until

SIZE = (120, 40)


def _sent(src, kind, **fields):
    return [m for m in src.sent_of(kind) if all(getattr(m, k) == v for k, v in fields.items())]


@run_async
async def test_yaw_stick_keys_send_manual_control_at_10_hz():
    src, _, n = loaded_source(3, clock=time.time)
    app = make_app(src)
    async with settled(app, n, SIZE) as pilot:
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
    async with settled(app, n, SIZE) as pilot:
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
    async with settled(app, n, SIZE) as pilot:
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
    async with settled(app, n, SIZE) as pilot:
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
    async with settled(app, n, SIZE):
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
    async with settled(app, n, SIZE) as pilot:
        await pilot.press("down")  # cursor to vehicle 2
        await pilot.pause(0.05)
        await pilot.press("a")
        arm = _sent(src, "COMMAND_LONG", command=mav.MAV_CMD_COMPONENT_ARM_DISARM)
        assert [(m.target_system, m.target_component, m.param1) for m in arm] == [(2, 191, 1.0)]
        await pilot.press("T")  # three vehicles: asks first
        assert isinstance(app.screen, ConfirmScreen)
        assert _sent(src, "COMMAND_LONG", command=mav.MAV_CMD_NAV_TAKEOFF) == []
        await pilot.press("y")
        to = _sent(src, "COMMAND_LONG", command=mav.MAV_CMD_NAV_TAKEOFF)
        assert sorted(m.target_system for m in to) == [1, 2, 3]
        await pilot.press("l", "L", "y")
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
async def test_a_long_event_is_wrapped_at_the_panels_width_with_nothing_cut():
    src, _, n = loaded_source(3)
    app = make_app(src)
    async with settled(app, n, SIZE) as pilot:
        text = "cancelled, nothing sent: Take off 3 vehicles: 1, 2, 3? and a tail that goes on to the end"
        app.model.log(app.model.t0_s or 0.0, text)
        app.refresh_views()
        await pilot.pause()
        log = app.screen.query_one(EventLog)
        width = log.scrollable_content_region.width
        lines = [line.text for line in log.lines]
        assert max(len(line.rstrip()) for line in lines) <= width, (width, lines)
        assert text in " ".join(line.strip() for line in lines)


@run_async
async def test_a_value_too_large_for_a_mavlink_float_is_refused_naming_it_and_the_console_runs_on():
    src, _, n = loaded_source(3)
    app = make_app(src)
    async with settled(app, n, SIZE) as pilot:
        for field, value in (("#wp-x", "1e300"), ("#wp-alt", "1e39"), ("#hd-deg", "-1e300")):
            for f, v in (("#wp-x", "1"), ("#wp-y", "0"), ("#wp-alt", ""), ("#hd-deg", "")):
                app.screen.query_one(f, Input).value = v
            app.screen.query_one(field, Input).value = value
            app.screen.query_one(field, Input).focus()
            await pilot.press("enter")
            await pilot.pause()
            assert f"{value!r} is too large for a MAVLink float" in str(list(app._notifications)[-1].message)
        panel = app.screen.query_one(FormationPanel)
        panel.query_one("#fp-radius", Input).value = "1e300"  # its PARAM_SET could not be packed
        panel.query_one("#fp-radius", Input).focus()
        await pilot.press("enter")
        await pilot.pause(0.5)
        assert "radius '1e300' is too large for a MAVLink float" in str(panel.query_one("#fp-verdict", Static).render())
        for value in ("1e30", "-361", "360.5"):  # a MAVLink float, but no heading: refused, nothing sent
            app.screen.query_one("#hd-deg", Input).value = value
            app.screen.query_one("#hd-deg", Input).focus()
            await pilot.press("enter")
            await pilot.pause()
            assert f"heading {value!r} deg is beyond a turn" in str(list(app._notifications)[-1].message)
        assert app.is_running
        assert src.sent_of("SET_POSITION_TARGET_LOCAL_NED") == [] and src.sent_of("PARAM_SET") == []


@run_async
async def test_waypoint_and_heading_entries_send_targets_to_the_leader_in_ned():
    src, _, n = loaded_source(3)
    app = make_app(src)
    async with settled(app, n, SIZE) as pilot:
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
    async with settled(app, n, SIZE) as pilot:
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
    async with settled(app, n, SIZE) as pilot:
        n0, t0 = len(src.sent_of("HEARTBEAT")), time.time()
        await pilot.pause(2.2)
        hb = src.sent_of("HEARTBEAT")
        elapsed = time.time() - t0  # a loaded host stretches the pause: count against the clock
        assert abs((len(hb) - n0) - elapsed) <= 1.5, (len(hb) - n0, elapsed)
        assert all(m.type == mav.MAV_TYPE_GCS for m in hb)
        frame = src._mav  # the source packs as the ground station
        assert (frame.srcSystem, frame.srcComponent) == (255, 190)


# ------------------------------------------------------------------ kill switch and confirmations

def _kills(src):
    return [m for m in _sent(src, "COMMAND_LONG", command=mav.MAV_CMD_COMPONENT_ARM_DISARM) if m.param1 == 0.0]


def _disarmed_heartbeat(fleet, sysid):
    return fleet.reply(sysid, mav.MAVLink_heartbeat_message(
        mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_GENERIC, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0,
        mav.MAV_STATE_STANDBY, 3))


def _confirm_text(app) -> str:
    return " ".join(str(w.render()) for w in app.screen.query(Static))


@run_async
async def test_kill_key_asks_naming_the_vehicle_cancel_sends_nothing_yes_sends_the_forced_disarm():
    src, fleet, n = loaded_source(3)
    app = make_app(src)
    async with settled(app, n, SIZE) as pilot:
        await pilot.press("down")  # vehicle 2
        await pilot.pause(0.05)
        await pilot.press("k")
        assert isinstance(app.screen, ConfirmScreen) and app.screen.danger
        text = _confirm_text(app)
        assert "KILL: disarm vehicle 2 now: it will fall" in text and "vehicle 2 (FLYING)" in text
        await pilot.press("a", "T")  # other command keys do nothing while it asks
        await pilot.press("n")
        assert not isinstance(app.screen, ConfirmScreen)
        await pilot.press("k", "enter")  # the focus is on Cancel: a stray Enter sends nothing
        await pilot.press("k", "escape")
        await pilot.pause(0.1)
        assert _sent(src, "COMMAND_LONG") == []
        assert sum("cancelled, nothing sent: KILL: disarm vehicle 2" in e.text for e in app.model.events) == 3
        await pilot.press("k", "y")
        kills = _kills(src)
        assert [(m.target_system, m.target_component, m.param2) for m in kills] == [(2, 191, 21196.0)] * 2  # 2 a round
        assert app.controls.killing
        assert any("KILL: forced disarm (param2=21196) -> vehicle 2" in e.text for e in app.model.events)


@run_async
async def test_kill_all_goes_to_every_sysid_and_target_0_and_repeats_until_each_heartbeat_shows_disarmed():
    """K asks "disarm ALL 3 vehicles now: they will fall"; yes sends the forced disarm to 1, 2, 3
    and 0 at once, again every 0.15 s to those still armed, and stops when each HEARTBEAT
    shows it disarmed or after 3 s, logging which."""
    src, fleet, n = loaded_source(3)
    app = make_app(src)
    async with settled(app, n, SIZE) as pilot:
        src.push(fleet.reply(2, mav.MAVLink_command_long_message(2, 191, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0,
                                                                 0)))  # noise: not a command of ours
        await pilot.press("down")
        await pilot.press("t")  # one vehicle: no question, and retried without an ACK ...
        assert len(_sent(src, "COMMAND_LONG", command=mav.MAV_CMD_NAV_TAKEOFF)) == 1
        await pilot.press("K")
        assert isinstance(app.screen, ConfirmScreen)
        text = _confirm_text(app)
        assert "KILL: disarm ALL 3 vehicles now: they will fall" in text
        assert "1 (FLYING), 2 (FLYING), 3 (FLYING)" in text and "target_system 0" in text
        await pilot.press("y")
        t0 = src.t
        first = _kills(src)
        assert sorted(m.target_system for m in first) == [0, 1, 2, 3]
        assert all(m.param2 == 21196.0 and m.confirmation == 0 for m in first)
        assert app.controls.pending_commands == {}  # ... but not after a kill
        src.t = t0 + 0.2
        await wait_until(pilot, lambda: len(_kills(src)) >= 8, what="the second round")
        assert sorted(m.target_system for m in _kills(src)[4:8]) == [0, 1, 2, 3]
        assert all(m.confirmation == 1 for m in _kills(src)[4:8])
        src.push(_disarmed_heartbeat(fleet, 1), t0 + 0.25)
        src.push(_disarmed_heartbeat(fleet, 2), t0 + 0.3)
        await wait_until(pilot, lambda: len(app.controls.kill_state.done) == 2, what="1 and 2 disarmed")
        src.t = t0 + 0.4
        await wait_until(pilot, lambda: len(_kills(src)) >= 10, what="the third round")
        assert sorted(m.target_system for m in _kills(src)[8:]) == [0, 3]  # only the one still armed
        src.t = t0 + 3.2
        await wait_until(pilot, lambda: not app.controls.killing, what="the kill's timeout")
        assert app.controls.kill_state.done == {1: pytest.approx(0.25), 2: pytest.approx(0.3)}
        texts = [e.text for e in app.model.events]
        assert any("KILL: vehicle 1 disarmed (HEARTBEAT) 0.25 s after the kill, 2 copies sent to it" in t
                   for t in texts)
        assert any(t.startswith("KILL: no disarmed HEARTBEAT from vehicle(s) 3 3 s after the kill") for t in texts)
        sent = len(_kills(src))
        src.t = t0 + 4.0
        await pilot.pause(0.2)
        assert len(_kills(src)) == sent, "nothing more after the timeout"
        assert len(_sent(src, "COMMAND_LONG", command=mav.MAV_CMD_NAV_TAKEOFF)) == 1, "the take-off was not retried"


@run_async
async def test_kill_all_ends_when_every_vehicle_showed_disarmed_and_f8_works_from_a_text_field():
    src, fleet, n = loaded_source(3)
    app = make_app(src)
    async with settled(app, n, SIZE) as pilot:
        app.screen.query_one("#wp-x", Input).focus()
        await pilot.press("K")  # typed into the field
        assert not isinstance(app.screen, ConfirmScreen)
        await pilot.press("f8")
        assert isinstance(app.screen, ConfirmScreen) and "ALL 3 vehicles" in _confirm_text(app)
        await pilot.press("y")
        t0 = src.t
        for i in (1, 2, 3):
            src.push(_disarmed_heartbeat(fleet, i), t0 + 0.1 * i)
        await wait_until(pilot, lambda: not app.controls.killing, what="every vehicle disarmed")
        assert any("KILL: all 3 vehicle(s) disarmed within 0.30 s" in e.text for e in app.model.events)
        assert all(app.model.vehicles[i].armed is False for i in (1, 2, 3))


@run_async
async def test_group_commands_ask_first_naming_the_vehicles_one_vehicle_does_not():
    src, fleet, n = loaded_source(3)
    app = make_app(src)
    async with settled(app, n, SIZE) as pilot:
        for key, command in (("A", mav.MAV_CMD_COMPONENT_ARM_DISARM), ("T", mav.MAV_CMD_NAV_TAKEOFF),
                             ("L", mav.MAV_CMD_NAV_LAND), ("D", mav.MAV_CMD_COMPONENT_ARM_DISARM)):
            await pilot.press(key)
            assert isinstance(app.screen, ConfirmScreen), key
            assert "3 vehicles: 1, 2, 3?" in _confirm_text(app) and "1 (FLYING), 2 (FLYING), 3 (FLYING)" in \
                _confirm_text(app)
            await pilot.press("escape")
            assert _sent(src, "COMMAND_LONG") == [], key
        await pilot.press("A")
        await pilot.click("#cf-yes")
        await pilot.pause(0.05)
        arm = _sent(src, "COMMAND_LONG", command=mav.MAV_CMD_COMPONENT_ARM_DISARM)
        assert sorted((m.target_system, m.param1, m.param2) for m in arm) == [(1, 1.0, 0.0), (2, 1.0, 0.0),
                                                                              (3, 1.0, 0.0)]
        await pilot.press("l")  # the selected vehicle alone: at once
        assert not isinstance(app.screen, ConfirmScreen)
        assert [m.target_system for m in _sent(src, "COMMAND_LONG", command=mav.MAV_CMD_NAV_LAND)] == [1]


@run_async
async def test_a_key_file_others_may_read_is_warned_of_at_the_start(tmp_path):
    from argparse import Namespace

    from groundstation.cli import _key_warnings
    from mavio.signing import keygen

    key = keygen(tmp_path / "fleet.key")
    assert _key_warnings(Namespace(key=str(key))) == ()  # 0600: nothing to say
    key.chmod(0o644)  # copied to this machine without its mode
    warnings = _key_warnings(Namespace(key=str(key)))
    assert len(warnings) == 1 and "is readable by others (mode 644); chmod 600 it" in warnings[0]
    assert _key_warnings(Namespace(key=None)) == ()
    src, _, n = loaded_source(3)
    app = make_app(src, warnings=warnings)
    async with settled(app, n, SIZE):
        shown = [str(note.message) for note in app._notifications]
        assert any("readable by others" in text for text in shown), shown
