"""Screens compose widgets and route their messages to the app; they hold no state."""

from .confirm import ConfirmScreen
from .help import HelpScreen
from .main import MainScreen, ReplayScreen

__all__ = ["ConfirmScreen", "HelpScreen", "MainScreen", "ReplayScreen"]
