"""The console's preview before Apply and before a CM waypoint's Go (issue 11, point 3):
the predicted figures on the panel, and a second confirmation for a change whose preview
breaks the separation (cancel sends nothing, confirm sends)."""

from __future__ import annotations

from groundstation.app import make_app
from groundstation.screens import ConfirmScreen
from groundstation.widgets import FormationPanel
from textual.widgets import Input, Select, Static

from gcs_support import loaded_source, run_async, settled, wait_until

SIZE = (120, 40)
AVOID_OFF = ("safety.min_separation=0",)  # the paper's law: vehicles may cross


def _verdict(app) -> str:
    return str(app.screen.query_one(FormationPanel).query_one("#fp-verdict", Static).render())


def _modal_text(app) -> str:
    return " ".join(str(w.render()) for w in app.screen.query(Static))


async def _apply_shape(pilot, app, shape: str) -> None:
    panel = app.screen.query_one(FormationPanel)
    panel.query_one("#fp-shape", Select).value = shape
    await pilot.pause(0.05)
    await pilot.click("#fp-apply")
    await pilot.pause(0.05)


@run_async
async def test_unsafe_formation_change_waits_for_a_second_confirmation():
    """Triangle -> line-y with the avoidance off: vehicles 1 and 3 are predicted ~0.1 m
    apart. The panel shows the figures; nothing is sent until the operator confirms."""
    src, _, n = loaded_source(3)
    app = make_app(src, scenario="paper-cyclic", overrides=AVOID_OFF)
    async with settled(app, n, SIZE) as pilot:
        await _apply_shape(pilot, app, "line-y")
        assert isinstance(app.screen, ConfirmScreen)
        modal = _modal_text(app)
        assert "UNSAFE formation change" in modal and "vehicles 1 and 3 are predicted 0.1" in modal
        assert "closer than 0.6 m" in modal and "Nothing has been sent" in modal
        assert src.sent_of("PARAM_SET") == []
        await pilot.press("n")  # cancel
        await pilot.pause(0.05)
        assert not isinstance(app.screen, ConfirmScreen)
        assert src.sent_of("PARAM_SET") == []
        text = _verdict(app)
        assert "cancelled, nothing sent" in text and "preview: min separation 0.1" in text and "UNSAFE" in text
        assert any(e.text.startswith("cancelled, nothing sent: formation change") for e in app.model.events)

        await pilot.click("#fp-apply")  # again, and confirm this time
        await pilot.pause(0.05)
        assert isinstance(app.screen, ConfirmScreen) and src.sent_of("PARAM_SET") == []
        await pilot.press("y")
        await wait_until(pilot, lambda: len(src.sent_of("PARAM_SET")) >= 1, what="the fleet-wide PARAM_SET")
        assert [m.param_id for m in src.sent_of("PARAM_SET")] == ["FORM_SHAPE"]
        assert "sent (order FORM_SHAPE)" in _verdict(app)
        assert any("sent despite the preview" in e.text for e in app.model.events)


@run_async
async def test_safe_formation_change_is_sent_at_once_with_its_figures():
    """The same change with the avoidance on (0.6 m): predicted 0.66 m apart, sent as before."""
    src, _, n = loaded_source(3)
    app = make_app(src, scenario="paper-cyclic")
    async with settled(app, n, SIZE) as pilot:
        await _apply_shape(pilot, app, "line-y")
        assert not isinstance(app.screen, ConfirmScreen)
        await wait_until(pilot, lambda: len(src.sent_of("PARAM_SET")) >= 1, what="the fleet-wide PARAM_SET")
        text = _verdict(app)
        assert "preview: min separation 0.6" in text and "limit 0.6 m)" in text and "UNSAFE" not in text
        assert "peak tilt" in text and "fence no fence" in text
        assert any(e.text.startswith("preview: min separation") for e in app.model.events)


@run_async
async def test_unsafe_cm_waypoint_waits_for_a_second_confirmation():
    """The leader panel's Go: the formation flown (line-y, the avoidance off) from the live
    triangle to the waypoint crosses vehicles: asked first; cancel sends nothing."""
    src, _, n = loaded_source(3)
    app = make_app(src, scenario="paper-cyclic", overrides=AVOID_OFF + ('formation.shape="line-y"',))
    async with settled(app, n, SIZE) as pilot:
        app.screen.query_one("#wp-x", Input).value = "1"
        app.screen.query_one("#wp-y", Input).value = "0"
        await pilot.click("#wp-go")
        await pilot.pause(0.05)
        assert isinstance(app.screen, ConfirmScreen)
        assert "UNSAFE CM waypoint (1, 0)" in _modal_text(app)
        assert src.sent_of("SET_POSITION_TARGET_LOCAL_NED") == []
        await pilot.press("escape")
        await pilot.pause(0.05)
        assert src.sent_of("SET_POSITION_TARGET_LOCAL_NED") == []
        await pilot.click("#wp-go")
        await pilot.pause(0.05)
        await pilot.press("y")
        await pilot.pause(0.05)
        (wp,) = src.sent_of("SET_POSITION_TARGET_LOCAL_NED")
        assert (wp.target_system, wp.x, wp.y) == (1, 1.0, 0.0)
        assert any(e.text.startswith("CM waypoint (1, 0) preview: min separation") for e in app.model.events)


@run_async
async def test_safe_cm_waypoint_is_sent_at_once():
    src, _, n = loaded_source(3)
    app = make_app(src, scenario="paper-cyclic")
    async with settled(app, n, SIZE) as pilot:
        app.screen.query_one("#wp-x", Input).value = "2"
        app.screen.query_one("#wp-y", Input).value = "1"
        await pilot.click("#wp-go")
        await pilot.pause(0.05)
        assert not isinstance(app.screen, ConfirmScreen)
        assert len(src.sent_of("SET_POSITION_TARGET_LOCAL_NED")) == 1


@run_async
async def test_a_kill_key_cancels_the_preview_confirmation_and_asks_for_the_kill():
    src, _, n = loaded_source(3)
    app = make_app(src, scenario="paper-cyclic", overrides=AVOID_OFF)
    async with settled(app, n, SIZE) as pilot:
        await _apply_shape(pilot, app, "line-y")
        assert isinstance(app.screen, ConfirmScreen) and not app.screen.danger
        await pilot.press("f8")  # KILL ALL, from any screen
        await pilot.pause(0.05)
        assert isinstance(app.screen, ConfirmScreen) and app.screen.danger  # the kill's own confirmation
        assert src.sent_of("PARAM_SET") == []
        assert any(e.text.startswith("cancelled, nothing sent: formation change") for e in app.model.events)
        await pilot.press("n")
