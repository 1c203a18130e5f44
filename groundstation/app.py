"""The Textual ground station: :func:`make_app` builds it around any source (live link,
tlog replay, in-memory) so tests run the real app without a network.

The app owns the :class:`~groundstation.fleet.FleetModel`, the
:class:`~groundstation.worker.LinkWorker` (run as a Textual thread worker) and the
:class:`~groundstation.controls.Controls`; key bindings call the console, the screen routes
widget messages here, and a timer redraws the widgets from the model.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from textual import on
from textual.app import App
from textual.binding import Binding
from textual.css.query import NoMatches
from textual.screen import ModalScreen

from mavio.link import mavlink2 as mav
from mavio.tlog import TlogWriter

from . import commands
from .controls import KILL_TIMEOUT_S, Controls
from .fleet import FleetModel
from .formation import FormationContext, FormationSettings, Plan, Verdict
from .screens import ConfirmScreen, HelpScreen, MainScreen, ReplayScreen
from .source import LinkSource, ReplaySource
from .widgets import ErrorPlot, FleetTable, FormationPanel, HeadingPlot, SourceState
from .worker import LinkWorker


class GroundStationApp(App):
    TITLE = "groundstation"
    BINDINGS = [
        Binding("a", "arm(False)", "Arm"),
        Binding("A", "arm(True)", "Arm all", show=False),
        Binding("d", "disarm(False)", "Disarm", show=False),
        Binding("D", "disarm(True)", "Disarm all", show=False),
        Binding("t", "takeoff(False)", "Take off"),
        Binding("T", "takeoff(True)", "Take off all", show=False),
        Binding("l", "land(False)", "Land"),
        Binding("L", "land(True)", "Land all", show=False),
        Binding("k", "kill(False)", "Kill"),
        Binding("K", "kill(True)", "KILL ALL"),
        Binding("f8", "kill(True)", "KILL ALL", show=False, priority=True),  # from a text field too
        Binding("left_square_bracket", "stick(-1)", "Yaw <"),
        Binding("right_square_bracket", "stick(1)", "Yaw >"),
        Binding("backslash", "stick_centre", "Centre"),
        Binding("left_curly_bracket", "stick_hold(-1)", "Hold yaw <", show=False),
        Binding("right_curly_bracket", "stick_hold(1)", "Hold yaw >", show=False),
        Binding("escape", "focus_fleet", "Fleet", show=False),
        Binding("f1", "help", "Help"),
        Binding("question_mark", "help", "Help", show=False),
        Binding("q", "quit", "Quit"),
    ]

    def __init__(self, source, *, scenario: str = "paper-cyclic", overrides=(), vehicles: int | None = None,
                 tlog_path: str | Path | None = None, exit_at_end: bool = False, refresh_hz: float = 5.0,
                 stale_s: float = 2.0, heartbeat: bool = True, on_exit=None, plot_redraw_s: float = 1.0,
                 warnings: tuple[str, ...] = (), nothing_heard: tuple[float, str] | None = None):
        super().__init__()
        self.nothing_heard = nothing_heard  # (s, what to check) of a silent link; None: --connect's
        self.start_warnings = tuple(warnings)  # shown as notifications once the screen is up
        self.source = source
        self.replay = isinstance(source, ReplaySource)
        self.exit_at_end = exit_at_end
        self.refresh_hz = refresh_hz
        self.stale_s = stale_s
        self.plot_redraw_s = plot_redraw_s
        self.tlog_path = Path(tlog_path) if tlog_path else None
        self._on_exit = on_exit
        ctx = FormationContext(scenario, tuple(overrides), vehicles)
        slots = leader = fence = None
        try:
            from flightcore import scenario as scen

            mission = scen.load(scenario, list(overrides)
                                + ([f"vehicles.count={vehicles}"] if vehicles else [])).resolve()
            slots, leader = mission.slots[:, :2], mission.leader + 1
            fence = mission.scenario.geofence.vertices() if mission.scenario.geofence.on else None
        except Exception:  # noqa: BLE001 - the CLI reports a bad scenario; the console still runs
            pass
        self.model = FleetModel(leader_sysid=leader or 1, slots_xy=slots)
        self.model.fence_xy = fence
        tlog = TlogWriter(self.tlog_path, clock=source.now) if self.tlog_path and not self.replay else None
        self.link = LinkWorker(source, target=self, tlog=tlog, heartbeat_period_s=1.0 if heartbeat else None)
        self.controls = Controls(self.model, self.link, ctx, source.now)
        self.main: MainScreen | None = None
        self.updates = 0  # redraws done (benchmarks)
        self._opened_s = source.now()  # when the link was opened: "nothing heard for S s" counts from here
        self.replayed = 0  # records of a replay ingested so far

    # ------------------------------------------------------------------ lifecycle
    def on_mount(self) -> None:
        self.push_screen(ReplayScreen(self.stale_s) if self.replay else MainScreen(self.stale_s))
        self.run_worker(self.link.run, thread=True, name="link", exit_on_error=True)
        self.set_interval(1.0 / self.refresh_hz, self.refresh_views)
        self.set_interval(0.05, self._tick)
        for text in self.start_warnings:
            self.notify(text, title="warning", severity="warning", timeout=20)

    def screen_ready(self, screen: MainScreen) -> None:
        self.main = screen
        for plot in (ErrorPlot, HeadingPlot):
            screen.query_one(plot).min_redraw_s = self.plot_redraw_s
        screen.query_one(FormationPanel).set_settings(self.controls.current_settings())
        self.refresh_views()

    def on_unmount(self) -> None:
        self.link.close()
        self.source.close()
        if self._on_exit is not None:
            self._on_exit()

    @on(LinkWorker.Received)
    def _received(self, event: LinkWorker.Received) -> None:
        if event.reset:
            self.model.clear()
            self.replayed = 0
        self.model.ingest_many(event.items)
        self.replayed += len(event.items)
        if not self.replay:
            self.controls.request_params()

    @on(LinkWorker.Stopped)
    def _stopped(self, event: LinkWorker.Stopped) -> None:
        if event.error:
            self.notify(f"link stopped: {event.error}", severity="error")

    def _tick(self) -> None:
        if not self.replay:
            self.controls.tick()
        elif (self.exit_at_end and self.source.finished and self.replayed >= len(self.source.records)
              and not self.link.stopping):
            self.refresh_views()
            self.link.stop()
            self.exit(return_code=0)

    def source_state(self) -> SourceState:
        src = self.source
        tlog = self.tlog_path.name if self.tlog_path and not self.replay else None
        if self.replay:
            return SourceState(src.label, None, src.elapsed_s, src.duration_s, src.speed, src.paused, src.finished)
        signer = getattr(getattr(src, "link", None), "signer", None)
        c = None if signer is None else signer.counters
        # (not a RADIO_STATUS from another sender than the modem: the hub's first one comes before
        # a signed frame has taught the console who its modem is, in every run)
        dropped = 0 if c is None else c.unsigned - c.unsigned_not_modem + c.bad_signature
        silent = (src.now() - self._opened_s) if isinstance(src, LinkSource) and not self.model.messages else None
        state = SourceState(getattr(src, "label", "link"), tlog, sig_dropped=dropped, silent_s=silent)
        if self.nothing_heard is None:
            return state
        limit_s, hint = self.nothing_heard
        return dataclasses.replace(state, silent_limit_s=limit_s, silent_hint=hint)

    def refresh_views(self) -> None:
        if self.main is None or not self.main.is_attached:
            return
        now = self.source.now()
        try:
            self.main.show(self.model, now, self.source_state(), self.controls.stick.value(now),
                           self.controls.stick_rate_radps())
        except NoMatches:  # the screen is being torn down (the app is exiting)
            return
        self.updates += 1

    # ------------------------------------------------------------------ routed from the screen
    def select_vehicle(self, sysid: int) -> None:
        self.controls.selected = sysid

    def preview_formation(self, settings: FormationSettings) -> Verdict:
        return self.controls.preview(settings)

    def apply_formation(self, settings: FormationSettings) -> Plan:
        """Preview the change (the simulated check from the live states); send it at once
        when the preview is safe, else only after a second confirmation (the returned plan
        is then ``pending``; the panel shows the outcome when the operator answers)."""
        if self.replay:
            return Plan(Verdict(False, "replay: nothing is sent"))
        p = self.controls.plan_formation(settings)
        if not (p.ok and p.verdict.confirm):
            return self.controls.send_formation(p)

        def show(plan: Plan) -> None:
            if self.main is not None and self.main.is_attached:
                self.main.query_one(FormationPanel).show_plan(plan)

        def cancelled() -> None:
            show(dataclasses.replace(p, sets=(), note="cancelled, nothing sent"))

        self._confirm_preview("formation change", p.verdict, lambda: show(self.controls.send_formation(p)),
                              cancelled)
        return dataclasses.replace(p, pending=True)

    def send_waypoint(self, x_m: float, y_m: float, altitude_m: float | None) -> None:
        """The CM waypoint after its preview: at once when safe, else after a confirmation."""
        if self.replay:
            self.controls.waypoint(x_m, y_m, altitude_m)
            return
        v = self.controls.preview_waypoint(x_m, y_m, altitude_m)
        where = f"CM waypoint ({x_m:g}, {y_m:g})" + ("" if altitude_m is None else f", alt {altitude_m:g} m")
        if v.figures:
            self.model.log(self.source.now(), f"{where} preview: {v.figures}")
        if v.ok and v.confirm:
            self._confirm_preview(where, v, lambda: self.controls.waypoint(x_m, y_m, altitude_m))
            return
        self.controls.waypoint(x_m, y_m, altitude_m)

    def _confirm_preview(self, what: str, verdict: Verdict, send, cancelled=None) -> None:
        """The second confirmation of a change whose preview is unsafe (``verdict.confirm``)."""
        def answered(yes: bool | None) -> None:
            if yes:
                self.model.log(self.source.now(), f"{what} sent despite the preview: {verdict.confirm}",
                               severity=mav.MAV_SEVERITY_WARNING)
                send()
            else:
                self.model.log(self.source.now(), f"cancelled, nothing sent: {what} ({verdict.confirm})")
                if cancelled is not None:
                    cancelled()
            self.refresh_views()

        text = (f"The preview (the batch engine from the live states) predicts: {verdict.confirm}.\n\n"
                f"{verdict.figures}\n\nNothing has been sent. Send it anyway?")
        # not danger=True: that marks a kill confirmation, and the kill switch must still cancel this one
        self.push_screen(ConfirmScreen(f"UNSAFE {what}: send anyway?", text, confirm="Send anyway"), answered)

    def send_heading(self, yaw_rad: float) -> None:
        self.controls.heading(yaw_rad)

    # ------------------------------------------------------------------ actions
    def _targets(self, all_vehicles: bool, what: str) -> list[int]:
        """Who a command key addresses; [] (with a notice) when nobody is selected."""
        ids = self.controls.targets(all_vehicles)
        if not ids:
            self.notify(f"{what}: select a vehicle in the fleet table first", severity="warning")
        return ids

    def _confirm(self, title: str, text: str, send, *, confirm: str = "Send", danger: bool = False) -> None:
        """``send()`` once the operator confirms (ConfirmScreen); a cancel is logged, nothing sent."""
        def answered(yes: bool | None) -> None:
            if yes:
                send()
            else:
                self.model.log(self.source.now(), f"cancelled, nothing sent: {title}")
            self.refresh_views()

        self.push_screen(ConfirmScreen(title, text, confirm=confirm, danger=danger), answered)

    def _group(self, what: str, detail: str, ids: list[int], send) -> None:
        """A command to ``ids``: at once for one vehicle, after a confirmation naming them for more."""
        if not ids:
            return
        if len(ids) == 1:
            send(ids)
            self.refresh_views()
            return
        self._confirm(f"{what} {len(ids)} vehicles: {', '.join(map(str, ids))}?",
                      f"{detail} to vehicles {self.controls.describe(ids)}.", lambda: send(ids))

    def _modal_open(self) -> bool:
        return isinstance(self.screen, ModalScreen)

    def action_arm(self, all_vehicles: bool) -> None:
        if not self._modal_open():
            self._group("Arm", "ARM_DISARM param1 1 (motors idle on the ground)", self._targets(all_vehicles, "arm"),
                        lambda ids: self.controls.arm(ids=ids, armed=True))

    def action_disarm(self, all_vehicles: bool) -> None:
        if not self._modal_open():
            self._group("Disarm", "ARM_DISARM param1 0 (refused by a vehicle in the air: land it, or kill with k / K)",
                        self._targets(all_vehicles, "disarm"), lambda ids: self.controls.arm(ids=ids, armed=False))

    def action_takeoff(self, all_vehicles: bool) -> None:
        if not self._modal_open():
            self._group("Take off", "NAV_TAKEOFF to the scenario's altitude", self._targets(all_vehicles, "take off"),
                        lambda ids: self.controls.takeoff(ids=ids))

    def action_land(self, all_vehicles: bool) -> None:
        if not self._modal_open():
            self._group("Land", "NAV_LAND in place", self._targets(all_vehicles, "land"),
                        lambda ids: self.controls.land(ids=ids))

    def action_kill(self, all_vehicles: bool) -> None:
        """The kill switch: a forced disarm of the selected vehicle (k) or of the whole fleet
        (K, F8), after a confirmation naming what will stop. From any screen: an open
        confirmation is cancelled first."""
        if isinstance(self.screen, ConfirmScreen):
            if self.screen.danger:
                return  # a kill confirmation is already asking
            self.screen.dismiss(False)
        if self.replay:
            self.notify("replay: nothing is sent", severity="warning")
            return
        ids = self._targets(all_vehicles, "kill")
        if not ids:
            return
        how = (f"Forced disarm (ARM_DISARM param1 0, param2 {commands.FORCE_DISARM_MAGIC}), sent again until "
               f"{'each' if len(ids) > 1 else 'its'} HEARTBEAT shows it disarmed ({KILL_TIMEOUT_S:g} s at most).")
        if all_vehicles:
            title = f"KILL: disarm ALL {len(ids)} vehicles now: they will fall"
            text = (f"Motors off at once, in the air too: vehicles {self.controls.describe(ids)}, and every "
                    f"vehicle through target_system 0. {how}")
        else:
            title = f"KILL: disarm vehicle {ids[0]} now: it will fall"
            text = f"Motors off at once, in the air too: vehicle {self.controls.describe(ids)}. {how}"
        self._confirm(title, text, lambda: self.controls.kill(all_vehicles, ids=ids), confirm="KILL", danger=True)

    def action_stick(self, direction: int) -> None:
        self.controls.stick_step(direction)
        self.controls.stick_tick()
        self.refresh_views()

    def action_stick_hold(self, direction: int) -> None:
        self.controls.stick_spring(direction)
        self.controls.stick_tick()
        self.refresh_views()

    def action_stick_centre(self) -> None:
        self.controls.stick_centre()
        self.controls.stick_tick()
        self.refresh_views()

    def action_help(self) -> None:
        if not isinstance(self.screen, HelpScreen):
            self.push_screen(HelpScreen())

    def action_focus_fleet(self) -> None:
        if self.main is not None and self.screen is self.main:
            self.main.query_one(FleetTable).focus()

    def action_replay_pause(self) -> None:
        self.source.toggle_pause()
        self.refresh_views()

    def action_replay_seek(self, delta_s: float) -> None:
        self.source.seek(float(delta_s))

    def action_replay_speed(self, factor: float) -> None:
        self.source.set_speed(self.source.speed * float(factor))
        self.refresh_views()


def make_app(source, **kw) -> GroundStationApp:
    """The ground station around ``source`` (see :mod:`groundstation.source`). Keywords:
    ``scenario``, ``overrides``, ``vehicles`` (formation verdicts and the leader),
    ``tlog_path`` (record everything; None: no tlog), ``exit_at_end`` (replay),
    ``refresh_hz``, ``stale_s``, ``heartbeat``, ``on_exit`` (called when the app ends),
    ``plot_redraw_s`` (shortest time between two redraws of a plot; 0 in snapshot tests),
    ``warnings`` (texts shown as notifications at the start: a key file others may read),
    ``nothing_heard`` ((seconds, what to check) before the status line says a live link heard
    nothing; default 5 s and the bridge's ``--gcs-url``)."""
    return GroundStationApp(source, **kw)
