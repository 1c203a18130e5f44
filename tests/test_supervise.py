"""Stopping a child that writes its files on the way out (sim_bridge/supervise.py): the wait
lasts while its run files move, and a child that stands still is killed as before."""

from __future__ import annotations

import os
import signal
import sys
import textwrap
import time

import pytest

from sim_bridge.supervise import output_progress, spawn, terminate

# a child that ignores SIGTERM, then appends to OUT every 0.1 s for WRITE_S seconds (0: never) and exits 0
CHILD = textwrap.dedent("""
    import signal, sys, time
    signal.signal(signal.SIGTERM, lambda *a: setattr(sys.modules[__name__], "stopping", True))
    stopping = False
    open(sys.argv[3], "w").close()
    while not stopping:
        time.sleep(0.01)
    end = time.monotonic() + float(sys.argv[2])
    while time.monotonic() < end:
        with open(sys.argv[1], "a") as fh:
            fh.write("x" * 1000)
        time.sleep(0.1)
    if float(sys.argv[2]) == 0:
        time.sleep(60)
""")


def _child(tmp_path, write_s: float):
    ready = tmp_path / "ready"
    p = spawn([sys.executable, "-c", CHILD, str(tmp_path / "trajectory.csv.part"), str(write_s), str(ready)])
    deadline = time.monotonic() + 20
    while not ready.exists():
        assert time.monotonic() < deadline and p.poll() is None, "the child did not start"
        time.sleep(0.02)
    return p


def test_part_files_move_the_progress_and_logs_and_finished_files_do_not(tmp_path):
    assert output_progress(tmp_path / "missing") == ()
    (tmp_path / "companion-1.log").write_text("a line")
    (tmp_path / "trajectory.csv").write_text("t,vehicle\n")  # a flying bridge appends here every second
    base = output_progress(tmp_path)
    assert base == ()
    (tmp_path / "companion-1.log").write_text("a line\nanother")
    (tmp_path / "trajectory.csv").write_text("t,vehicle\n0.0,1\n")
    assert output_progress(tmp_path) == base
    (tmp_path / "inputs.csv.part").write_bytes(b"t,vehicle\n")
    grown = output_progress(tmp_path)
    assert [name for name, _, _ in grown] == ["inputs.csv.part"] and grown[0][1] == 10
    (tmp_path / "inputs.csv.part").replace(tmp_path / "inputs.csv")
    assert output_progress(tmp_path) == () != grown  # the file done: a change too


def _stopped(tmp_path, write_s: float, **kw) -> tuple:
    """A :func:`_child` writing for ``write_s`` after SIGTERM, stopped with a 1 s quiet limit:
    (its exit status, whether on_kill was told, seconds the stop took)."""
    p = _child(tmp_path, write_s)
    killed = []
    t0 = time.monotonic()
    terminate(p, 1.0, 5.0, on_kill=lambda: killed.append(True), progress=lambda: output_progress(tmp_path), **kw)
    return p.returncode, bool(killed), time.monotonic() - t0


@pytest.mark.timing
def test_a_child_still_writing_is_waited_for_past_the_timeout(tmp_path):
    rc, killed, took = _stopped(tmp_path, write_s=3.0)
    assert rc == 0 and not killed, (rc, killed)
    assert 2.8 <= took < 15.0, took
    assert os.path.getsize(tmp_path / "trajectory.csv.part") >= 20 * 1000  # it wrote throughout


@pytest.mark.timing
def test_a_child_that_writes_nothing_is_killed_after_the_timeout(tmp_path):
    rc, killed, took = _stopped(tmp_path, write_s=0.0)
    assert killed and rc == -signal.SIGKILL
    assert 0.9 <= took < 10.0, took


@pytest.mark.timing
def test_a_child_that_writes_for_ever_is_killed_at_max_s(tmp_path):
    rc, killed, took = _stopped(tmp_path, write_s=60.0, max_s=2.0)
    assert killed and rc == -signal.SIGKILL
    assert 1.9 <= took < 10.0, took


@pytest.mark.timing
def test_up_waits_for_a_bridge_writing_its_files_and_kills_a_silent_one(tmp_path, monkeypatch):
    """``sim-bridge up`` stopped (Ctrl-C, the console's q) stops the bridge first: one still
    writing its run files 1.5 s past BRIDGE_STOP_TIMEOUT_S (shortened to 1 s here) is waited
    for; one that writes nothing is killed, and the log says why."""
    from sim_bridge import launcher

    monkeypatch.setattr(launcher, "BRIDGE_STOP_TIMEOUT_S", 1.0)
    for write_s, survives in ((2.5, True), (0.0, False)):
        run = tmp_path / f"run-{write_s}"
        run.mkdir()
        ready = run / "ready"
        lines: list[str] = []
        la = launcher.Launcher(log=lines.append, run_dir=run)
        bridge = la.start(launcher.ProcessSpec("bridge", None, [sys.executable, "-c", CHILD,
                                                                str(run / "summary.json.part"), str(write_s),
                                                                str(ready)]))
        deadline = time.monotonic() + 20
        while not ready.exists():
            assert time.monotonic() < deadline and bridge.proc.poll() is None
            time.sleep(0.02)
        la.stop_all()
        if survives:
            assert bridge.proc.returncode == 0 and not lines, lines
        else:
            assert bridge.proc.returncode == -signal.SIGKILL
            assert len(lines) == 1 and f"wrote nothing in {run} for 1 s" in lines[0], lines
