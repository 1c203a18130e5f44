"""The console's widgets, one per module; each has a ``show(...)`` the screen calls with the
model and posts dataclass messages nested in its class for what the operator asks."""

from .error_plot import ErrorPlot
from .event_log import EventLog
from .fleet_table import FleetTable
from .formation_panel import FormationPanel
from .heading_entry import HeadingEntry
from .heading_plot import HeadingPlot
from .map_view import MapView
from .status_bar import SourceState, StatusBar
from .waypoint_entry import WaypointEntry
from .yaw_stick import YawStick

__all__ = ["ErrorPlot", "EventLog", "FleetTable", "FormationPanel", "HeadingEntry", "HeadingPlot", "MapView",
           "SourceState", "StatusBar", "WaypointEntry", "YawStick"]
