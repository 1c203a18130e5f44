"""HelpScreen: the key bindings and what each panel shows (F1 or ?; Escape closes)."""

from __future__ import annotations

from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import VerticalScroll
from textual.screen import ModalScreen
from textual.widgets import Markdown

HELP = """\
# Ground station keys

| key | action |
|---|---|
| `a` / `A` | arm the selected vehicle / all vehicles (COMMAND_LONG 400, param1 1) |
| `d` / `D` | disarm the selected vehicle / all (refused by a vehicle in the air) |
| `t` / `T` | take off the selected vehicle / all (COMMAND_LONG 22, scenario altitude) |
| `l` / `L` | land the selected vehicle / all (COMMAND_LONG 21) |
| `k` | KILL the selected vehicle: forced disarm (param2 21196), motors off in the air too |
| `K` / `F8` | KILL ALL: every vehicle and target 0, until each shows disarmed (3 s at most); `F8` in a text field too |
| `[` / `]` | yaw stick one step (0.25) left / right; it stays there (MANUAL_CONTROL r at 10 Hz) |
| `{` / `}` | yaw stick full left / right while the key is held (auto-repeat) |
| `\\` | centre the yaw stick |
| `Esc` | leave a text field (back to the fleet table) |
| `F1` / `?` | this help |
| `q` | quit |
| replay: `space`, `left` / `right`, `+` / `-` | pause, seek -10 / +10 s, speed x2 / /2 |

The selected vehicle is the fleet table's cursor row (up / down).

Kills, and commands to more than one vehicle (`A`, `D`, `T`, `L`), ask first, naming the
vehicles: `y` sends, `n` / `Esc` / `Enter` (Cancel has the focus) send nothing.

# Panels

* **fleet**: sysid, role, armed/flight mode (HEARTBEAT), position x north, y east,
  altitude up (paper frame, m), heading and tilt (deg), link % (MAVLink sequence gaps over
  the last 100 frames), age since last heard (a vehicle older than 2 s turns red), failsafe
  (HEARTBEAT system_status CRITICAL / EMERGENCY).
* **map**: north up; digits are vehicles, `o` their desired slots, `+` the CM reference,
  `x` the fleet's centre of mass.
* **formation**: shape, radius, spacing, topology, normalised gains, consensus gain. Every
  edit shows the verdict (consistency, separation, stability) from flightcore before
  anything is sent; Apply sends PARAM_SET to every vehicle in an order that keeps each
  intermediate formation valid; the echoes (PARAM_VALUE) and refusals (STATUSTEXT) follow.
* **leader**: CM waypoint (x, y m, optional altitude) and absolute heading (deg) sent to the
  leader as SET_POSITION_TARGET_LOCAL_NED; the yaw stick state.
* **plots**: coordination error and CM error (m), heading of every vehicle (rad), against
  the fleet's simulated time.
* **events**: STATUSTEXT, COMMAND_ACK, what the console sent, each kill's outcome, and a
  sysid two sources send as (`DUP ID` in the fleet table: the event names both streams).
"""


class HelpScreen(ModalScreen):
    DEFAULT_CSS = """
    HelpScreen { align: center middle; }
    HelpScreen VerticalScroll { width: 96; height: 34; border: thick $primary; background: $surface; }
    """
    BINDINGS = [Binding("escape,f1,question_mark,q", "app.pop_screen", "Close")]

    def compose(self) -> ComposeResult:
        with VerticalScroll():
            yield Markdown(HELP)
