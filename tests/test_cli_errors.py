"""The error taxonomy (flightcore/errors.py) and its CLI edge (mavio/cli.py).

Every error the packages raise on purpose is a usage error (exit 2) or a run failure
(exit 1), printed as one line; anything else keeps its traceback.
"""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import pytest

from flightcore.errors import (EXIT_FAIL, EXIT_USAGE, ConfigError, FormationError, GeofenceError,
                               QuadformationError, RunError, UsageError)
from mavio.cli import run_command
from mavio.link import LinkAddressError, LinkError, LinkOpenError, open_link
from mavio.signing import SigningKeyError
from sim_bridge.plotting import RunDirError
from sim_bridge.radio import RadioConfigError, RadioError
from sim_bridge.sweep import SpecError
from sim_bridge.sweep_exec import SweepRunError
from sim_bridge.udp import EndpointAddressError, EndpointError, EndpointOpenError, open_udp, parse_udp_url
from sim_bridge.xbee import XBeeConfigError

BIN = Path(sys.executable).parent
USAGE = (FormationError, ConfigError, GeofenceError, SigningKeyError, LinkAddressError, EndpointAddressError,
         RadioConfigError, XBeeConfigError, RunDirError, SpecError)
RUN = (LinkOpenError, EndpointOpenError, SweepRunError)


def test_every_declared_error_is_of_exactly_one_kind():
    from groundstation.experiment.profile import ProfileError

    for cls in USAGE + (ProfileError,):
        assert issubclass(cls, UsageError) and not issubclass(cls, RunError), cls
        assert issubclass(cls, ValueError), cls  # callers may still catch the built-in
    for cls in RUN:
        assert issubclass(cls, RunError) and not issubclass(cls, UsageError), cls
    for base in (LinkError, EndpointError, RadioError):  # families: which kind is the subclass's
        assert issubclass(base, QuadformationError)
        assert not issubclass(base, (UsageError, RunError)), base
    assert issubclass(LinkError, OSError)


def _line(prog, exc):
    def command():
        raise exc
    return run_command(prog, command)


def test_the_edge_maps_usage_to_2_and_run_failures_to_1_with_one_line(capsys):
    assert _line("prog", ConfigError("formation.radius=-1 must be positive")) == EXIT_USAGE
    assert capsys.readouterr().err == "prog: error: formation.radius=-1 must be positive\n"
    assert _line("prog sub", RunError("the simulation diverged")) == EXIT_FAIL
    assert capsys.readouterr().err == "prog sub: error: the simulation diverged\n"
    assert run_command("prog", lambda a: a + 1, 41) == 42


def test_a_bug_keeps_its_traceback():
    with pytest.raises(ValueError, match="a bug"):
        _line("prog", ValueError("a bug"))
    with pytest.raises(QuadformationError):  # declared without a kind: a bug in the declaration
        _line("prog", QuadformationError("neither"))


def test_a_bad_address_is_usage_and_a_busy_port_a_run_failure():
    with pytest.raises(EndpointAddressError, match="port 'x' is not a number"):
        parse_udp_url("udpin:127.0.0.1:x")
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    try:
        with pytest.raises(EndpointOpenError, match="in use"):
            open_udp(f"udpin:127.0.0.1:{s.getsockname()[1]}")
    finally:
        s.close()
    with pytest.raises(LinkAddressError, match="notaport"):
        open_link("udpin:127.0.0.1:notaport", 1, 191)
    with pytest.raises(LinkAddressError, match="baud"):
        open_link("/dev/ttyUSB0,fast", 1, 191)
    with pytest.raises(LinkOpenError, match="/dev/does-not-exist"):
        open_link("/dev/does-not-exist,57600", 1, 191)


def test_a_port_in_use_exits_1_with_one_line(tmp_path):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    try:
        p = subprocess.run([str(BIN / "sim-bridge"), "radio", "--nodes", "1", "--radio-base-port", str(port - 1),
                            "--gcs-url", "none", "--duration", "1"], capture_output=True, text=True, timeout=60,
                           cwd=tmp_path)
    finally:
        s.close()
    assert p.returncode == EXIT_FAIL, p.stderr
    assert p.stderr.strip().splitlines() == [f"sim-bridge radio: error: cannot open 'udpin:127.0.0.1:{port}': "
                                             "Address already in use"]


LEAVE_PROBE = """
import logging, sys
from mavio.cli import leave
logging.basicConfig(stream=sys.stderr, format="%(levelname)s %(message)s")
print("x" * 100_000)  # a pipe: block-buffered, its last bytes still in the buffer
logging.getLogger("probe").warning("last words")
leave({status})
"""


@pytest.mark.parametrize("status", [0, 1, 3])
def test_leave_flushes_the_streams_and_the_log_then_exits_with_the_status(status):
    """mavio.cli.leave (the companion's, serve's and batch's way out, without the
    interpreter's teardown) loses nothing buffered on a pipe and keeps the exit status."""
    p = subprocess.run([sys.executable, "-c", LEAVE_PROBE.format(status=status)], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == status, p.stderr
    assert p.stdout == "x" * 100_000 + "\n"
    assert p.stderr == "WARNING last words\n"


def test_the_programs_leave_with_every_file_written(tmp_path):
    """sim-bridge batch through its console script (which leaves without the teardown):
    exit 0, its last line printed, and the run files whole."""
    import json

    out = tmp_path / "run"
    p = subprocess.run([str(BIN / "sim-bridge"), "batch", "--scenario", "paper-cyclic", "--duration", "2",
                        "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.rstrip().endswith(f"wrote {out}/trajectory.csv, inputs.csv, summary.json"), p.stdout
    summ = json.loads((out / "summary.json").read_text())
    rows = (out / "trajectory.csv").read_text().splitlines()
    assert summ["duration"] == pytest.approx(2.0) and len(rows) > 3 * 20
    assert rows[-1].count(",") == rows[0].count(",")  # the last row whole


def test_a_profiled_program_ends_the_normal_way_and_the_profile_is_written(tmp_path):
    """Under a profiler (which writes at the interpreter's exit) leave() exits the normal way."""
    prof = tmp_path / "batch.prof"
    p = subprocess.run([sys.executable, "-m", "cProfile", "-o", str(prof), "-m", "sim_bridge.cli", "batch",
                        "--scenario", "paper-cyclic", "--duration", "0.5", "--out", str(tmp_path / "run")],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    assert prof.is_file() and prof.stat().st_size > 10_000
