"""``groundstation`` on the command line: bad flags exit 2 naming the value, replay
--exit-at-end exits 0, and a smoke test in a real terminal (tmux) when tmux is present."""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from groundstation.cli import main
from groundstation.synthetic import SyntheticFleet, write_tlog

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("argv, needle", [
    (["--sitl", "0"], "0 vehicles"),
    (["--sitl", "many"], "'many'"),
    (["--connect", "bogus:xyz"], "bogus:xyz"),
    (["--scenario", "no-such-scenario"], "no-such-scenario"),
    (["--sitl", "4"], "vehicles.count=3, got 4"),
    (["replay", "/no/such.tlog"], "/no/such.tlog"),
    (["replay", "x.tlog", "--speed", "-2"], "'-2'"),
    (["replay", "x.tlog", "--speed", "1e9"], "'1e9' must be in 1/64 .. 1024"),  # what the + / - keys allow
    (["replay", "x.tlog", "--speed", "0.001"], "'0.001' must be in 1/64 .. 1024"),
    (["experiment", "yaw", "--duration", "abc"], "'abc'"),
    (["experiment", "yaw", "--profile", "/no/profile.csv"], "/no/profile.csv"),
    (["experiment", "yaw", "--from-tlog", "/no/run.tlog"], "'/no/run.tlog' does not exist"),
    (["experiment", "yaw", "--from-tlog", "/"], "'/' is a directory, not a tlog"),
    (["experiment", "roll"], "'roll'"),
    (["--key", "/no/key.file"], "/no/key.file"),
    (["--no-signing"], "--no-signing"),
    (["--duration", "30"], "--duration applies to --sitl only"),
    (["--connect", "udpin:127.0.0.1:14550", "--lockstep"], "--lockstep applies to --sitl only"),
    (["--out", "runs/x"], "--out applies to --sitl only"),
])
def test_bad_flags_exit_2_naming_the_value(argv, needle, capsys):
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse's own errors
        rc = exc.code
    assert rc == 2
    assert needle in capsys.readouterr().err


def test_replay_speed_flag_and_keys_share_one_range(tmp_path):
    """--speed accepts the factors the + / - keys stay within, its ends included (one pair of
    limits, groundstation/replay_speed.py)."""
    from groundstation.cli import build_parser
    from groundstation.replay_speed import MAX_SPEED, MIN_SPEED
    from groundstation.source import ReplaySource

    for text, speed in (("0.015625", MIN_SPEED), ("1024", MAX_SPEED)):
        assert build_parser().parse_args(["replay", "x.tlog", "--speed", text]).speed == speed
    path = tmp_path / "run.tlog"
    write_tlog(path, SyntheticFleet(3), 1.0)
    src = ReplaySource(path, wall=lambda: 0.0)
    src.set_speed(MAX_SPEED * 2)
    assert src.speed == MAX_SPEED
    src.set_speed(MIN_SPEED / 2)
    assert src.speed == MIN_SPEED


def test_the_command_line_imports_no_pymavlink_or_textual():
    """groundstation/cli.py parses the flags before the heavy modules are imported."""
    code = ("import sys, groundstation.cli; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('pymavlink', 'textual')]; "
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


def test_bad_profile_csv_names_the_line(tmp_path, capsys):
    f = tmp_path / "bad.csv"
    f.write_text("t,yaw_ref\n0,0.5\n20,half\n")
    assert main(["experiment", "yaw", "--profile", str(f)]) == 2
    assert "line 3" in capsys.readouterr().err


def test_replay_of_a_file_that_is_not_a_tlog_exits_2_naming_it(tmp_path, capsys):
    f = tmp_path / "notes.txt"  # pymavlink reads text as BAD_DATA with garbage timestamps: a replay of years
    f.write_text("".join(f"line {i}: some text that is not MAVLink at all\n" for i in range(200)))
    assert main(["replay", str(f), "--exit-at-end", "--headless"]) == 2
    assert f"{f} holds no MAVLink records" in capsys.readouterr().err


def test_a_profile_that_starts_after_the_run_exits_2_naming_it(tmp_path, capsys):
    f = tmp_path / "late.csv"
    f.write_text("t,yaw_ref\n50,0.5\n")
    assert main(["experiment", "yaw", "--duration", "10", "--profile", str(f), "--out", str(tmp_path / "run")]) == 2
    assert f"--profile {f}: its first heading is at t = 50 s, not before the end of the run (--duration 10 s)" \
        in capsys.readouterr().err
    assert not (tmp_path / "run").exists()  # refused before the stack starts


def test_a_console_stuck_after_sighup_is_ended_by_its_on_stuck(monkeypatch):
    """A hung-up terminal: Textual's output thread died on EIO and its shutdown never returns
    (seen 2 of 3 times with the tmux server SIGKILLed under `--sitl 3`: console and stack ran on)."""
    import os
    import signal
    import threading

    from groundstation import cli

    class WedgedApp:  # app.exit is never run, app.run never returns by itself
        return_code = None
        released = threading.Event()

        def call_later(self, fn, *args):
            pass

        def exit(self, status):
            pass

        def run(self, headless):
            os.kill(os.getpid(), signal.SIGHUP)
            assert self.released.wait(60), "on_stuck was not called"

    monkeypatch.setattr(cli, "QUIT_GRACE_S", 0.05)
    app, got = WedgedApp(), []
    cli._run_app(app, True, None, on_stuck=lambda status: (got.append(status), app.released.set()))
    assert got == [128 + signal.SIGHUP]


def test_keygen_writes_a_private_key_and_refuses_to_overwrite(tmp_path, capsys):
    key = tmp_path / "gcs.key"
    assert main(["keygen", str(key)]) == 0
    text = key.read_text().strip()
    assert len(text) == 64 and int(text, 16) >= 0 and key.stat().st_mode & 0o777 == 0o600
    assert main(["keygen", str(key)]) == 2 and "exists" in capsys.readouterr().err
    assert main(["keygen", str(key), "--force"]) == 0 and key.read_text().strip() != text


def test_replay_exit_at_end_exits_0(tmp_path):
    path = tmp_path / "run.tlog"
    write_tlog(path, SyntheticFleet(3), 10.0)
    start = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "groundstation.cli", "replay", str(path), "--speed", "20",
                        "--exit-at-end", "--headless"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert time.monotonic() - start < 30


@pytest.mark.timing
@pytest.mark.skipif(shutil.which("tmux") is None, reason="tmux is not installed")
def test_real_terminal_smoke_under_tmux(tmp_path):
    """The console in a real 120x40 terminal: it draws the panels and quits on q."""
    path = tmp_path / "run.tlog"
    write_tlog(path, SyntheticFleet(3), 30.0)
    session = f"gcs-test-{time.monotonic_ns()}"
    cmd = f"{sys.executable} -m groundstation.cli replay {path} --speed 2; echo EXITED=$? > {tmp_path}/rc"
    subprocess.run(["tmux", "new-session", "-d", "-s", session, "-x", "120", "-y", "40", "-c", str(ROOT), cmd],
                   check=True)
    try:
        screen = ""
        end = time.monotonic() + 30
        while time.monotonic() < end:
            screen = subprocess.run(["tmux", "capture-pane", "-p", "-t", session], capture_output=True,
                                    text=True).stdout
            if "follower" in screen and "replay" in screen:
                break
            time.sleep(0.3)
        assert "fleet" in screen and "formation" in screen and "follower" in screen, screen
        subprocess.run(["tmux", "send-keys", "-t", session, "f1"], check=True)
        time.sleep(1.0)
        help_screen = subprocess.run(["tmux", "capture-pane", "-p", "-t", session], capture_output=True,
                                     text=True).stdout
        assert "Ground station keys" in help_screen
        subprocess.run(["tmux", "send-keys", "-t", session, "Escape"], check=True)
        time.sleep(0.5)
        subprocess.run(["tmux", "send-keys", "-t", session, "q"], check=True)
        rc_file = tmp_path / "rc"
        end = time.monotonic() + 15
        while not rc_file.exists() and time.monotonic() < end:
            time.sleep(0.2)
        assert rc_file.read_text().strip() == "EXITED=0"
    finally:
        subprocess.run(["tmux", "kill-session", "-t", session], capture_output=True)


def _experiment_dir(tmp_path: Path) -> Path:
    """The layout `groundstation experiment yaw` leaves: experiment.tlog beside sitl/endpoints.json."""
    import json

    d = tmp_path / "yaw"
    (d / "sitl").mkdir(parents=True)
    write_tlog(d / "experiment.tlog", SyntheticFleet(2), 5.0)
    argv = [sys.executable, "-m", "sim_bridge.cli", "serve", "--vehicles", "2", "--scenario", "yaw-experiment",
            "--set", "reference.yaw_steps.amplitude=0.0", "--lockstep", "--out", str(d / "sitl")]
    (d / "sitl" / "endpoints.json").write_text(json.dumps([{"role": "bridge", "sysid": None, "pid": 1, "argv": argv}]))
    return d


@pytest.mark.sitl
def test_replay_takes_the_scenario_from_the_run_directory(tmp_path, monkeypatch, capsys):
    from groundstation import app as app_module
    from groundstation.cli import run_dir_scenario

    d = _experiment_dir(tmp_path)
    assert run_dir_scenario(d / "experiment.tlog") == (
        "yaw-experiment", ["vehicles.count=2", "reference.yaw_steps.amplitude=0.0"], d / "sitl" / "endpoints.json")
    lone = tmp_path / "lone.tlog"
    write_tlog(lone, SyntheticFleet(2), 1.0)
    assert run_dir_scenario(lone) is None
    # the console's own default tlog, runs/gcs-<time>.tlog, beside its --sitl runs/gcs-<time>-sitl
    own = tmp_path / "gcs-20261225-081500.tlog"
    write_tlog(own, SyntheticFleet(2), 1.0)
    (tmp_path / "gcs-20261225-081500-sitl").mkdir()
    (d / "sitl" / "endpoints.json").rename(tmp_path / "gcs-20261225-081500-sitl" / "endpoints.json")
    assert run_dir_scenario(own) == ("yaw-experiment", ["vehicles.count=2", "reference.yaw_steps.amplitude=0.0"],
                                     tmp_path / "gcs-20261225-081500-sitl" / "endpoints.json")
    (tmp_path / "gcs-20261225-081500-sitl" / "endpoints.json").rename(d / "sitl" / "endpoints.json")
    seen = []

    class _App:  # stands in for the console: records what replay built it with
        return_code = 0

        def __init__(self, src, **kw):
            seen.append(kw)

        def run(self, headless=False):
            pass

    monkeypatch.setattr(app_module, "make_app", _App)
    assert main(["replay", str(d / "experiment.tlog")]) == 0
    assert "scenario yaw-experiment" in capsys.readouterr().out
    assert main(["--set", "vehicles.count=2", "replay", str(d / "experiment.tlog"), "--scenario", "line-x"]) == 0
    assert main(["--set", "vehicles.count=3", "replay", str(lone)]) == 0
    assert [(k["scenario"], k["overrides"]) for k in seen] == [
        ("yaw-experiment", ("vehicles.count=2", "reference.yaw_steps.amplitude=0.0")),
        ("line-x", ("vehicles.count=2",)),  # an explicit --scenario wins
        ("paper-cyclic", ("vehicles.count=3",)),  # no run directory: the default
    ]


def test_replay_of_an_experiment_tlog_shows_no_refusal(tmp_path):
    """The formation panel of the yaw experiment's replay: OK with the run's scenario, where
    the default (the paper's triangle of 3) refused the 2 vehicles heard."""
    from textual.widgets import Static

    from groundstation.app import make_app
    from groundstation.cli import run_dir_scenario
    from groundstation.source import ReplaySource
    from groundstation.widgets import FormationPanel

    from gcs_support import run_async, wait_until

    d = _experiment_dir(tmp_path)
    scenario, sets, _ = run_dir_scenario(d / "experiment.tlog")

    @run_async
    async def verdict(scenario, overrides):
        app = make_app(ReplaySource(d / "experiment.tlog", speed=1000.0), scenario=scenario, overrides=overrides)
        async with app.run_test(size=(120, 40)) as pilot:
            await wait_until(pilot, lambda: len(app.model.vehicles) == 2, timeout_s=20, what="2 vehicles")
            await pilot.pause(0.5)
            app.refresh_views()
            await pilot.pause()
            return str(app.screen.query_one(FormationPanel).query_one("#fp-verdict", Static).render())

    ok = verdict(scenario, tuple(sets))
    assert ok.startswith("OK") and "REFUSED" not in ok, ok
    assert "REFUSED" in verdict("paper-cyclic", ())


def test_closing_lines_to_a_terminal_that_has_gone_raise_nothing(monkeypatch):
    """After SIGHUP the terminal is gone: the console's last lines must not turn a clean
    stop into a traceback and status 1 (print raised OSError EIO)."""
    import errno
    import io

    from groundstation import cli as gcli

    class Gone(io.TextIOBase):
        def write(self, s):
            raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(sys, "stdout", Gone())
    gcli._say("groundstation: SITL stack stopped (status 0)")  # no exception
