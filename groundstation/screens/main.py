"""MainScreen: every panel at once; routes widget messages to the app and the model back."""

from __future__ import annotations

from typing import TYPE_CHECKING, cast

from textual import on
from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.screen import Screen
from textual.widgets import Footer

from ..fleet import FleetModel
from ..widgets import (ErrorPlot, EventLog, FleetTable, FormationPanel, HeadingEntry, HeadingPlot, MapView,
                       SourceState, StatusBar, WaypointEntry, YawStick)


if TYPE_CHECKING:  # pragma: no cover - the app imports this screen
    from ..app import GroundStationApp


class MainScreen(Screen):
    DEFAULT_CSS = """
    MainScreen FleetTable { height: 9; border: round $primary; }
    MainScreen #body { height: 1fr; }
    MainScreen #left { width: 62; }
    MainScreen #right { width: 1fr; }
    MainScreen #pilot { height: 4; border: round $primary; padding: 0 1; }
    MainScreen #pilot Horizontal { height: 1; }
    MainScreen MapView { height: 1fr; min-height: 8; }
    MainScreen #plots { height: 14; }
    MainScreen ErrorPlot, MainScreen HeadingPlot { width: 1fr; height: 1fr; }
    """

    def __init__(self, stale_s: float = 2.0, **kw):
        super().__init__(**kw)
        self.stale_s = stale_s

    def compose(self) -> ComposeResult:
        yield StatusBar(id="status")
        yield FleetTable(stale_s=self.stale_s, id="fleet")
        with Horizontal(id="body"):
            with Vertical(id="left"):
                yield FormationPanel(id="formation")
                with Vertical(id="pilot"):
                    with Horizontal():
                        yield WaypointEntry(id="waypoint")
                        yield HeadingEntry(id="heading")
                    yield YawStick(id="stick")
                yield EventLog(id="events")
            with Vertical(id="right"):
                yield MapView(stale_s=self.stale_s, id="map")
                with Horizontal(id="plots"):
                    yield ErrorPlot(id="errors")
                    yield HeadingPlot(id="headings")
        yield Footer()

    @property
    def console(self) -> GroundStationApp:
        """The app this screen drives (its methods are the console's actions)."""
        return cast("GroundStationApp", self.app)

    def on_mount(self) -> None:
        self.query_one("#pilot").border_title = "leader (m, deg)"
        self.query_one(FleetTable).focus()
        self.console.screen_ready(self)

    # ------------------------------------------------------------------ model -> widgets
    def show(self, model: FleetModel, now_s: float, src: SourceState, stick_r: float, stick_rate: float) -> None:
        self.query_one(StatusBar).show(model, src)
        self.query_one(FleetTable).show(model, now_s)
        self.query_one(MapView).show(model, now_s)
        self.query_one(ErrorPlot).show(model.series)
        self.query_one(HeadingPlot).show(model.series, model.leader_sysid)
        self.query_one(EventLog).show(model)
        self.query_one(FormationPanel).show_echoes(model)
        self.query_one(YawStick).show(stick_r, stick_rate, model.leader_sysid)

    # ------------------------------------------------------------------ widgets -> app
    @on(FleetTable.VehicleSelected)
    def _selected(self, event: FleetTable.VehicleSelected) -> None:
        self.console.select_vehicle(event.sysid)

    @on(FormationPanel.Changed)
    def _formation_changed(self, event: FormationPanel.Changed) -> None:
        panel = self.query_one(FormationPanel)
        if event.settings is None:
            panel.show_error(event.error)
        else:
            panel.show_verdict(self.console.preview_formation(event.settings))

    @on(FormationPanel.ApplyRequested)
    def _formation_apply(self, event: FormationPanel.ApplyRequested) -> None:
        self.query_one(FormationPanel).show_plan(self.console.apply_formation(event.settings))

    @on(WaypointEntry.Submitted)
    def _waypoint(self, event: WaypointEntry.Submitted) -> None:
        self.console.send_waypoint(event.x_m, event.y_m, event.altitude_m)

    @on(HeadingEntry.Submitted)
    def _heading(self, event: HeadingEntry.Submitted) -> None:
        self.console.send_heading(event.yaw_rad)

    @on(WaypointEntry.Invalid)
    def _invalid(self, event: WaypointEntry.Invalid) -> None:
        self.console.notify(event.error, severity="error")


class ReplayScreen(MainScreen):
    """The main screen with the replay keys, which win over the focused widget."""

    BINDINGS = [
        Binding("space", "app.replay_pause", "Pause", priority=True),
        Binding("left", "app.replay_seek(-10)", "-10 s", priority=True),
        Binding("right", "app.replay_seek(10)", "+10 s", priority=True),
        Binding("plus", "app.replay_speed(2)", "Faster", priority=True),
        Binding("minus", "app.replay_speed(0.5)", "Slower", priority=True),
    ]
