"""ConfirmScreen: a command that stops vehicles or addresses more than one waits for a yes.

The modal names what will happen and to whom ("disarm ALL 3 vehicles now: they will fall",
"take off vehicles 1, 2, 3"); ``y`` or the confirm button sends, ``n``, ``Esc`` or the
cancel button (which has the focus, so a stray ``Enter`` sends nothing) drop it. It is
dismissed with True (send) or False.
"""

from __future__ import annotations

from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.screen import ModalScreen
from textual.widgets import Button, Static


class ConfirmScreen(ModalScreen[bool]):
    DEFAULT_CSS = """
    ConfirmScreen { align: center middle; }
    ConfirmScreen > Vertical { width: 76; height: auto; border: thick $primary; background: $surface;
                               padding: 1 2; }
    ConfirmScreen.danger > Vertical { border: thick $error; }
    ConfirmScreen #cf-title { text-style: bold; width: 1fr; }
    ConfirmScreen.danger #cf-title { color: $text-error; }
    ConfirmScreen #cf-text { margin: 1 0; width: 1fr; }
    ConfirmScreen Horizontal { height: auto; align: center middle; }
    ConfirmScreen Button { margin: 0 2; }
    ConfirmScreen #cf-keys { color: $text-muted; width: 1fr; content-align: center middle; }
    """
    BINDINGS = [Binding("y", "answer(True)", "Confirm"), Binding("n,escape", "answer(False)", "Cancel")]

    def __init__(self, title: str, text: str, *, confirm: str = "Send", danger: bool = False, **kw):
        super().__init__(classes="danger" if danger else "", **kw)
        self.title_text = title
        self.text = text
        self.confirm_label = confirm
        self.danger = danger

    def compose(self) -> ComposeResult:
        with Vertical():
            yield Static(self.title_text, id="cf-title")
            yield Static(self.text, id="cf-text")
            with Horizontal():
                yield Button(f"{self.confirm_label} (y)", id="cf-yes", variant="error" if self.danger else "primary")
                yield Button("Cancel (n / Esc)", id="cf-no")
            yield Static("y: confirm   n / Esc: cancel", id="cf-keys")

    def on_mount(self) -> None:
        self.query_one("#cf-no", Button).focus()

    def on_button_pressed(self, event: Button.Pressed) -> None:
        event.stop()
        self.dismiss(event.button.id == "cf-yes")

    def action_answer(self, yes: bool) -> None:
        self.dismiss(yes)
