"""Snapshots of the console's screens at 120 x 40 from synthetic fleets with frozen clocks.

Regenerate after an intended change with ``pytest tests/test_groundstation_snapshots.py
--snapshot-update`` and look at the SVGs (snapshot_report.html) before keeping them.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mav
from textual.widgets import Input, Select

from groundstation.app import make_app
from groundstation.source import ReplaySource
from groundstation.synthetic import SyntheticFleet, write_tlog
from groundstation.widgets import FormationPanel

from gcs_support import loaded_source, settle, wait_until

SIZE = (120, 40)


def test_main_screen_three_vehicles(snap_compare):
    src, fleet, n = loaded_source(3, seconds=8.0)
    src.push(fleet.statustext(2, "neighbour 3 heard again", mav.MAV_SEVERITY_INFO))
    app = make_app(src, heartbeat=False, plot_redraw_s=0.0)

    async def run_before(pilot):
        await settle(pilot, app, n + 1)

    assert snap_compare(app, terminal_size=SIZE, run_before=run_before)


def test_stale_vehicle_and_failsafe(snap_compare):
    src, fleet, n = loaded_source(3, seconds=6.0, silent_after={3: 3.0})
    fleet.system_status[1] = mav.MAV_STATE_CRITICAL
    extra = [m for m in fleet.messages_at(6.0, full=True) if m.get_srcSystem() == 2]
    src.push_many([(src.t, m) for m in extra])
    app = make_app(src, heartbeat=False, plot_redraw_s=0.0)

    async def run_before(pilot):
        await settle(pilot, app, n + len(extra))

    assert snap_compare(app, terminal_size=SIZE, run_before=run_before)


def test_fleet_configuration_split(snap_compare):
    """Vehicle 3 flies another formation configuration: its config cell is marked, the event
    log says the fleet split."""
    fleet = SyntheticFleet(3)
    fleet.config = {1: (1, -2146808065), 2: (1, -2146808065), 3: (0, 108554328)}
    src, fleet, n = loaded_source(3, seconds=6.0, fleet=fleet)
    app = make_app(src, heartbeat=False, plot_redraw_s=0.0)

    async def run_before(pilot):
        await settle(pilot, app, n)

    assert snap_compare(app, terminal_size=SIZE, run_before=run_before)


def test_battery_low_and_critical(snap_compare):
    """Vehicle 2's battery is low (yellow), vehicle 3's critical (red), vehicle 1's fine."""
    fleet = SyntheticFleet(3)
    fleet.battery = {1: (82, 12050), 2: (27, 10900), 3: (14, 10420)}
    src, fleet, n = loaded_source(3, seconds=6.0, fleet=fleet)
    src.push(fleet.statustext(3, "battery critical: 15% 10.5 V: landing", mav.MAV_SEVERITY_CRITICAL))
    app = make_app(src, heartbeat=False, plot_redraw_s=0.0)

    async def run_before(pilot):
        await settle(pilot, app, n + 1)

    assert snap_compare(app, terminal_size=SIZE, run_before=run_before)


def test_formation_verdict_refuses_unstable_change(snap_compare):
    src, _, n = loaded_source(6, seconds=4.0, fleet=SyntheticFleet(6, radius_m=1.5))
    app = make_app(src, heartbeat=False, plot_redraw_s=0.0)

    async def run_before(pilot):
        await settle(pilot, app, n)
        panel = app.screen.query_one(FormationPanel)
        panel.query_one("#fp-shape", Select).value = "polygon"
        panel.query_one("#fp-topo", Select).value = "complete"
        panel.query_one("#fp-gain", Input).value = "1"
        await pilot.pause(0.1)
        app.refresh_views()
        await pilot.pause()

    assert snap_compare(app, terminal_size=SIZE, run_before=run_before)


def test_help_screen(snap_compare):
    src, _, n = loaded_source(3, seconds=2.0)
    app = make_app(src, heartbeat=False, plot_redraw_s=0.0)

    async def run_before(pilot):
        await settle(pilot, app, n)
        await pilot.press("f1")
        await pilot.pause(0.1)

    assert snap_compare(app, terminal_size=SIZE, run_before=run_before)


def test_replay_screen_after_seek(snap_compare, tmp_path):
    path = tmp_path / "synthetic.tlog"
    write_tlog(path, SyntheticFleet(3), 20.0)
    wall = [100.0]
    src = ReplaySource(path, speed=1.0, wall=lambda: wall[0])  # frozen wall clock
    app = make_app(src, plot_redraw_s=0.0)

    async def run_before(pilot):
        await pilot.pause(0.1)
        await pilot.press("right")  # +10 s
        await pilot.press("space")  # pause
        await wait_until(pilot, lambda: app.model.sim_time_s is not None and app.model.sim_time_s >= 9.9,
                         what="replay at 10 s")
        await pilot.pause(0.2)
        app.refresh_views()
        await pilot.pause()

    assert snap_compare(app, terminal_size=SIZE, run_before=run_before)


def test_kill_all_confirmation(snap_compare):
    """K: the modal that names what will stop, before anything is sent."""
    src, _, n = loaded_source(3, seconds=4.0)
    app = make_app(src, heartbeat=False, plot_redraw_s=0.0)

    async def run_before(pilot):
        await settle(pilot, app, n)
        await pilot.press("K")
        await pilot.pause(0.1)

    assert snap_compare(app, terminal_size=SIZE, run_before=run_before)
    assert src.sent_of("COMMAND_LONG") == []


def test_group_take_off_confirmation(snap_compare):
    src, _, n = loaded_source(3, seconds=4.0)
    app = make_app(src, heartbeat=False, plot_redraw_s=0.0)

    async def run_before(pilot):
        await settle(pilot, app, n)
        await pilot.press("T")
        await pilot.pause(0.1)

    assert snap_compare(app, terminal_size=SIZE, run_before=run_before)


def test_duplicate_sysid(snap_compare):
    """A second node sends as vehicle 2 (its own sequence numbers and clock): the fleet table
    marks it, the event log names both sources."""
    src, fleet, n = loaded_source(3, seconds=4.0)
    enc = mav.MAVLink(None, srcSystem=2, srcComponent=191)
    enc.seq = 140
    dec = mav.MAVLink(None)
    extra = []
    for k in range(8):
        for m in (mav.MAVLink_attitude_message(900 + 100 * k, 0, 0, 0.5, 0, 0, 0),
                  mav.MAVLink_local_position_ned_message(900 + 100 * k, -3.0, 2.0, -1.0, 0, 0, 0)):
            extra.append((src.t, dec.parse_char(m.pack(enc))))
            enc.seq += 1
            extra += [(src.t, m2) for m2 in fleet.messages_at(4.0 + 0.1 * k) if m2.get_srcSystem() == 2][:2]
    src.push_many(extra)
    app = make_app(src, heartbeat=False, plot_redraw_s=0.0)

    async def run_before(pilot):
        await settle(pilot, app, n + len(extra))

    assert snap_compare(app, terminal_size=SIZE, run_before=run_before)
    assert app.model.vehicles[2].duplicate is not None


def test_main_screen_with_a_geofence(snap_compare):
    """The scenario's [geofence] drawn on the map as red ':' (the legend says so)."""
    src, fleet, n = loaded_source(3, seconds=8.0)
    app = make_app(src, heartbeat=False, plot_redraw_s=0.0,
                   overrides=["geofence.enable=true", "geofence.x_min=-3", "geofence.x_max=12.5",
                              "geofence.y_min=-4", "geofence.y_max=4"])

    async def run_before(pilot):
        await settle(pilot, app, n)

    assert snap_compare(app, terminal_size=SIZE, run_before=run_before)


def _unsafe_apply_app():
    """Triangle -> line-y with the avoidance off: the preview predicts vehicles 1 and 3 ~0.1 m apart."""
    src, _, n = loaded_source(3, seconds=5.0)
    app = make_app(src, scenario="paper-cyclic", overrides=("safety.min_separation=0",), heartbeat=False,
                   plot_redraw_s=0.0)

    async def apply(pilot):
        await settle(pilot, app, n)
        app.screen.query_one(FormationPanel).query_one("#fp-shape", Select).value = "line-y"
        await pilot.pause(0.05)
        await pilot.click("#fp-apply")
        await pilot.pause(0.1)

    return app, apply


def test_unsafe_preview_confirmation(snap_compare):
    """The second confirmation names the predicted closest pair and the figures; nothing sent yet."""
    app, apply = _unsafe_apply_app()
    assert snap_compare(app, terminal_size=SIZE, run_before=apply)


def test_unsafe_preview_cancelled(snap_compare):
    """After a cancel the formation panel keeps the preview's figures: min separation in red."""
    app, apply = _unsafe_apply_app()

    async def run_before(pilot):
        await apply(pilot)
        await pilot.press("n")
        await pilot.pause(0.1)
        app.refresh_views()
        await pilot.pause()

    assert snap_compare(app, terminal_size=SIZE, run_before=run_before)
