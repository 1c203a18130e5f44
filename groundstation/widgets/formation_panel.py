"""FormationPanel: shape, size, topology and gain; the verdict before applying; the echoes.

Every edit posts :class:`FormationPanel.Changed` (the app answers with :meth:`show_verdict`);
Apply posts :class:`FormationPanel.ApplyRequested`. The panel never sends anything itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from rich.text import Text
from textual import on
from textual.app import ComposeResult
from textual.containers import Horizontal, Vertical
from textual.message import Message
from textual.widgets import Button, Input, Label, Select, Static

from flightcore.graphs import TOPOLOGY_KINDS
from flightcore.shapes import SHAPES

from ..fleet import FleetModel
from ..formation import PARAM_KEYS, FormationSettings, Plan, Verdict
from .waypoint_entry import FLOAT32_MAX


def _number(text: str, name: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"{name} {text!r} is not a number") from None
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"{name} {text!r} must be a positive number")
    if v > FLOAT32_MAX:  # its PARAM_SET could not be packed
        raise ValueError(f"{name} {text!r} is too large for a MAVLink float ({name} <= {FLOAT32_MAX:.3g})")
    return v


class FormationPanel(Vertical):
    DEFAULT_CSS = """
    FormationPanel { height: auto; border: round $primary; padding: 0 1; }
    FormationPanel Horizontal { height: 1; }
    FormationPanel Label { padding: 0 1 0 0; }
    FormationPanel Select { width: 13; margin-right: 1; }
    FormationPanel #fp-norm { width: 8; }
    FormationPanel Input { width: 7; margin-right: 1; }
    FormationPanel Button { min-width: 8; margin-left: 1; }
    FormationPanel #fp-verdict { height: auto; max-height: 8; }
    FormationPanel #fp-echo { height: auto; max-height: 2; color: $text-muted; }
    """

    @dataclass
    class Changed(Message):
        """The fields now describe ``settings`` (None with ``error`` if a field is invalid)."""

        settings: FormationSettings | None
        error: str = ""

    @dataclass
    class ApplyRequested(Message):
        settings: FormationSettings

    _echo_shown: str | None = None

    def compose(self) -> ComposeResult:
        with Horizontal():
            yield Label("shape")
            yield Select([(s, s) for s in SHAPES], allow_blank=False, compact=True, id="fp-shape")
            yield Label("radius")
            yield Input("1", compact=True, id="fp-radius")
            yield Label("spacing")
            yield Input("1", compact=True, id="fp-spacing")
        with Horizontal():
            yield Label("graph")
            yield Select([(k, k) for k in TOPOLOGY_KINDS], allow_blank=False, compact=True, id="fp-topo")
            yield Label("norm")
            yield Select([("off", False), ("on", True)], allow_blank=False, compact=True, id="fp-norm")
            yield Label("gain")
            yield Input("1", compact=True, id="fp-gain")
            yield Button("Apply", compact=True, variant="primary", id="fp-apply")
        yield Static("", id="fp-verdict")
        yield Static("", id="fp-echo")

    def on_mount(self) -> None:
        self.border_title = "formation (m)"

    # ------------------------------------------------------------------ values
    def set_settings(self, s: FormationSettings) -> None:
        """Fill the fields (the current formation when the console starts)."""
        self.query_one("#fp-shape", Select).value = s.shape
        self.query_one("#fp-radius", Input).value = f"{s.radius_m:g}"
        self.query_one("#fp-spacing", Input).value = f"{s.spacing_m:g}"
        self.query_one("#fp-topo", Select).value = s.topology
        self.query_one("#fp-norm", Select).value = bool(s.normalise)
        self.query_one("#fp-gain", Input).value = f"{s.consensus_gain:g}"

    def settings(self) -> FormationSettings:
        """The fields as settings; ValueError naming the bad field."""
        return FormationSettings(
            shape=str(self.query_one("#fp-shape", Select).value),
            radius_m=_number(self.query_one("#fp-radius", Input).value, "radius"),
            spacing_m=_number(self.query_one("#fp-spacing", Input).value, "spacing"),
            topology=str(self.query_one("#fp-topo", Select).value),
            normalise=bool(self.query_one("#fp-norm", Select).value),
            consensus_gain=_number(self.query_one("#fp-gain", Input).value, "gain"))

    def _changed(self) -> None:
        try:
            self.post_message(self.Changed(self.settings()))
        except ValueError as exc:
            self.post_message(self.Changed(None, str(exc)))

    @on(Select.Changed)
    def _select_changed(self, event: Select.Changed) -> None:
        event.stop()
        self._changed()

    @on(Input.Changed)
    def _input_changed(self, event: Input.Changed) -> None:
        event.stop()
        self._changed()

    @on(Button.Pressed, "#fp-apply")
    @on(Input.Submitted)
    def _apply(self, event) -> None:
        event.stop()
        try:
            s = self.settings()
        except ValueError as exc:
            self.show_error(str(exc))
            return
        self.post_message(self.ApplyRequested(s))

    # ------------------------------------------------------------------ display
    def show_error(self, text: str) -> None:
        self.query_one("#fp-verdict", Static).update(Text(f"invalid: {text}", style="bold red"))

    def show_verdict(self, verdict: Verdict, prefix: str = "") -> None:
        """The linear verdict; after an Apply, the preview's figures first (red: they break
        the separation, the change waits for a second confirmation) and the simulated check
        under the verdict (yellow: it does not settle within the scenario's duration)."""
        style = "green" if verdict.ok else "bold red"
        word = "OK" if verdict.ok else "REFUSED"
        if verdict.figures:
            text = Text(f"{prefix}{'UNSAFE ' if verdict.confirm else ''}preview: {verdict.figures}\n",
                        style="bold red" if verdict.confirm else style)
            text.append(f"{word}: {verdict.text}", style=style)
        else:
            text = Text(f"{prefix}{word}: {verdict.text}", style=style)
        if verdict.check:
            text.append(f"\n{'WARNING: ' if verdict.warning else ''}{verdict.check}",
                        style="bold yellow" if verdict.warning else style)
        self.query_one("#fp-verdict", Static).update(text)

    def show_plan(self, plan: Plan) -> None:
        if plan.pending:
            self.show_verdict(plan.verdict, prefix="nothing sent yet, confirm or cancel; ")
        elif plan.ok:
            self.show_verdict(plan.verdict, prefix=f"sent ({plan.note}) ")
        elif plan.verdict.ok:
            self.show_verdict(plan.verdict, prefix=f"{plan.note}; ")
        else:
            self.show_verdict(plan.verdict, prefix="not sent, ")

    def show_echoes(self, model: FleetModel) -> None:
        """Per parameter of the last change: vehicles that echoed it / refused it / pending."""
        parts = []
        for name in PARAM_KEYS:
            reqs = [r for (s, n), r in sorted(model.params.items()) if n == name]
            if not reqs:
                continue
            ok = sum(r.status == "accepted" for r in reqs)
            bad = [r for r in reqs if r.status == "refused"]
            pend = sum(r.status == "pending" for r in reqs)
            txt = f"{name} {ok}/{len(reqs)} ok"
            if pend:
                txt += f" {pend} pending"
            if bad:
                txt += f" refused by {','.join(str(r.sysid) for r in bad)}"
            parts.append(txt)
        reasons = sorted({r.reason for r in model.params.values() if r.status == "refused" and r.reason})
        text = Text("echoes: " + ("; ".join(parts) if parts else "none yet"))
        if reasons:
            text.append("\n" + reasons[0], style="red")
        if text.markup != self._echo_shown:
            self._echo_shown = text.markup
            self.query_one("#fp-echo", Static).update(text)
