"""Bad CLI input is refused at once: exit 2, one line naming the value, nothing written or started.

Output paths (``--out``, ``--json``, ``--tlog``, keygen's FILE), ports, seeds, scenario
references, ``sim-bridge up``'s commands and bridge settings are checked when the flags
are parsed or before anything is spawned (mavio/argtypes.py, sim_bridge/launcher.py).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from groundstation import cli as gcs_cli
from sim_bridge import cli as sb_cli

USAGE = 2


def _run(main, argv, capsys) -> tuple[int, str]:
    """``main(argv)``'s exit status (a parser's SystemExit included) and its stderr."""
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = exc.code
    return rc, capsys.readouterr().err


def _refused(main, argv, capsys, *names) -> str:
    rc, err = _run(main, argv, capsys)
    assert rc == USAGE, err
    last = err.strip().splitlines()[-1]
    assert "error:" in last and "Traceback" not in err, err
    for name in names:
        assert name in last, (name, last)
    return last


@pytest.fixture
def place(tmp_path, monkeypatch):
    """A working directory holding one file, ``afile``; the test checks nothing else appears."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "afile").write_text("keep me\n")
    return tmp_path


def _untouched(place: Path) -> None:
    assert sorted(p.name for p in place.iterdir()) == ["afile"]
    assert (place / "afile").read_text() == "keep me\n"


SWEEP_SPEC = 'scenario = "paper-chain"\nseeds = [1]\n'


@pytest.mark.parametrize("out", ["afile", "/dev/null/x", "/proc/nope"])
@pytest.mark.parametrize("cmd", [
    ["batch", "--scenario", "paper-chain", "--out"],
    ["up", "--scenario", "paper-chain", "--out"],
    ["serve", "--scenario", "paper-chain", "--out"],
    ["plot", "runs/x", "--out"],
])
def test_an_output_directory_that_cannot_be_one_is_refused_when_parsed(place, capsys, cmd, out):
    _refused(sb_cli.main, cmd + [out], capsys, "--out", repr(out))
    _untouched(place)


def test_sweep_refuses_its_output_before_any_run(place, capsys, tmp_path_factory):
    spec = tmp_path_factory.mktemp("spec") / "spec.toml"
    spec.write_text(SWEEP_SPEC)
    last = _refused(sb_cli.main, ["sweep", str(spec), "--out", "afile", "--workers", "0"], capsys, "'afile'")
    assert "not a directory" in last
    _untouched(place)


@pytest.mark.parametrize("path, why", [("afile/x.json", "'afile' is not a directory"),
                                       (".", "is a directory"), ("/proc/x.json", "cannot write")])
def test_preview_json_refused_when_parsed(place, capsys, path, why):
    last = _refused(sb_cli.main, ["preview", "--from-tlog", "none.tlog", "--json", path], capsys, "--json", why)
    assert "none.tlog" not in last  # refused before the tlog is looked at
    _untouched(place)


def test_preview_json_makes_its_missing_directory_and_leaves_no_partial_file(tmp_path, capsys):
    from groundstation.synthetic import SyntheticFleet, write_tlog

    tlog = tmp_path / "gcs.tlog"
    write_tlog(tlog, SyntheticFleet(3), 2.0)
    out = tmp_path / "nodir" / "deeper" / "p.json"
    rc, err = _run(sb_cli.main, ["preview", "--from-tlog", str(tlog), "--json", str(out)], capsys)
    assert rc in (0, 1), err
    assert json.loads(out.read_text())["vehicles"] == 3
    assert sorted(p.name for p in out.parent.iterdir()) == ["p.json"]


@pytest.mark.parametrize("argv, names", [
    (["--connect", "udpin:127.0.0.1:15500", "--tlog", "/dev/null/x.tlog"], ["--tlog", "/dev/null"]),
    (["--connect", "udpin:127.0.0.1:15500", "--tlog", "."], ["--tlog", "is a directory"]),
    (["--sitl", "2", "--out", "afile"], ["--out", "'afile'"]),
    (["experiment", "yaw", "--out", "afile"], ["--out", "'afile'"]),
    (["experiment", "yaw", "--out", "/proc/nope"], ["--out", "/proc"]),
    (["keygen", "."], ["is a directory"]),
    (["keygen", "afile/k.key"], ["'afile' is not a directory"]),
])
def test_groundstation_output_paths_refused_when_parsed(place, capsys, argv, names):
    _refused(gcs_cli.main, argv, capsys, *names)
    _untouched(place)


def test_keygen_makes_the_missing_directory_of_its_file(place, capsys):
    from mavio import signing

    rc, err = _run(gcs_cli.main, ["keygen", "keys/run.key"], capsys)
    assert rc == 0, err
    assert (place / "keys" / "run.key").stat().st_mode & 0o777 == 0o600
    # python -m mavio.signing keygen too (it named its temporary 'run.key.part' as missing)
    assert signing.main(["keygen", "more/keys/run.key"]) == 0
    assert (place / "more" / "keys" / "run.key").stat().st_mode & 0o777 == 0o600


@pytest.mark.parametrize("flag", ["--base-port", "--radio-base-port"])
@pytest.mark.parametrize("value", ["-5", "0", "70000", "x"])
def test_up_and_serve_refuse_ports_out_of_range_when_parsed(place, capsys, flag, value):
    for cmd in ("up", "serve"):
        _refused(sb_cli.main, [cmd, "--scenario", "paper-chain", "--out", "o", flag, value], capsys, flag,
                 repr(value))
    _untouched(place)


@pytest.mark.parametrize("flag", ["--base-port", "--radio-base-port"])
def test_up_refuses_a_port_block_that_does_not_fit_below_65536(place, capsys, flag):
    last = _refused(sb_cli.main, ["up", "--scenario", "paper-chain", "--out", "o", flag, "65534"], capsys,
                    f"{flag} 65534", "3 vehicles")
    assert "no free block" not in last
    _untouched(place)


@pytest.mark.parametrize("value", ["-1", "99999999999999999999999", "1.5"])
@pytest.mark.parametrize("cmd", [["up", "--scenario", "paper-chain", "--out", "o"],
                                 ["batch", "--scenario", "paper-chain", "--out", "o"],
                                 ["serve", "--scenario", "paper-chain", "--out", "o"]])
def test_seeds_out_of_range_are_refused_when_parsed(place, capsys, cmd, value):
    _refused(sb_cli.main, cmd + ["--seed", value], capsys, "--seed", repr(value))
    _untouched(place)


UP = ["up", "--scenario", "paper-chain", "--out", "o", "--no-signing"]


@pytest.mark.parametrize("extra, names", [
    (["--companion-command", "/nonexistent/companion"], ["--companion-command", "/nonexistent/companion"]),
    (["--companion-command", "no-such-companion-program"], ["--companion-command", "no-such-companion-program"]),
    (["--companion-command", "'unbalanced"], ["--companion-command"]),
    (["--companion-command", "/"], ["--companion-command", "is a directory"]),
    (["--gcs-command", "/nonexistent/gcs {gcs_url}"], ["--gcs-command", "/nonexistent/gcs"]),
    (["--failsafe-timeout", "-1"], ["--failsafe-timeout", "'-1'"]),
    (["--failsafe-timeout", "0"], ["--failsafe-timeout", "'0'"]),
    (["--gcs-url", "udpout:nosuchhost.invalid:14550"], ["--gcs-url", "nosuchhost.invalid"]),
    (["--set", "sim.link=ideal"], ["sim.link='ideal'"]),
    (["--xbee", "bogus"], ["--xbee bogus", "--serial"]),
    (["--xbee", "ro_chars=3"], ["--xbee ro_chars=3", "--serial"]),
    (["--baud", "9600"], ["--baud", "--serial"]),
    (["--fc-baud", "921600"], ["--fc-baud", "--serial"]),
    (["--serial", "--xbee", "bogus"], ["--xbee 'bogus'"]),
    (["--serial", "--xbee", "nosuchkey=3"], ["nosuchkey", "accepted: bits_per_char, ro_chars,", "is --baud"]),
    (["--serial", "--xbee", "baud=9600"], ["--xbee 'baud=9600'", "--baud"]),
    (["--scenario", "."], ["--scenario", "is a directory"]),
])
def test_up_refuses_before_anything_is_started_or_written(place, capsys, extra, names):
    _refused(sb_cli.main, UP + extra, capsys, *names)
    _untouched(place)


def test_serve_refuses_an_unresolvable_ground_station(place, capsys):
    _refused(sb_cli.main, ["serve", "--scenario", "paper-chain", "--out", "o", "--gcs-url",
                           "udpout:nosuchhost.invalid:14550"], capsys, "--gcs-url", "nosuchhost.invalid")
    _untouched(place)


@pytest.mark.parametrize("main, argv", [
    (sb_cli.main, ["up", "--scenario", ".", "--out", "o"]),
    (sb_cli.main, ["batch", "--scenario", ".", "--out", "o"]),
    (sb_cli.main, ["preview", "--from-tlog", "x.tlog", "--scenario", "."]),
    (gcs_cli.main, ["--scenario", ".", "--connect", "udpin:127.0.0.1:15500"]),
    (gcs_cli.main, ["replay", "."]),
    (gcs_cli.main, ["replay", "x.tlog", "--scenario", "."]),
])
def test_a_directory_is_named_as_one_not_as_missing(place, capsys, main, argv):
    last = _refused(main, argv, capsys, "'.'", "is a directory")
    assert "does not exist" not in last
    _untouched(place)


def test_the_programs_print_no_traceback(place):
    """The same refusals from the installed entry points, as a user sees them."""
    env = dict(os.environ)
    for argv, name in ((["-m", "sim_bridge.cli", "up", "--scenario", "paper-chain", "--out", "afile"], "'afile'"),
                       (["-m", "sim_bridge.cli", "up", "--scenario", "paper-chain", "--out", "o",
                         "--companion-command", "/nonexistent/companion"], "/nonexistent/companion"),
                       (["-m", "companion.cli", "--sysid", "1", "--autopilot", "udpin:127.0.0.1:15400",
                         "--radio", "udpin:127.0.0.1:15401", "--scenario", "."], "'.'")):
        p = subprocess.run([sys.executable, *argv], capture_output=True, text=True, timeout=60, env=env)
        assert p.returncode == USAGE, p.stderr
        assert "Traceback" not in p.stderr and name in p.stderr.strip().splitlines()[-1], p.stderr
    _untouched(place)


def test_up_refuses_a_bad_key_file_before_making_its_run_directory(place, capsys):
    (place / "afile").write_text("keep me\n")
    _refused(sb_cli.main, ["up", "--scenario", "paper-chain", "--out", "o", "--key", "afile"], capsys, "afile")
    _untouched(place)


SERVE = ["serve", "--scenario", "paper-cyclic", "--out", "o"]


@pytest.mark.parametrize("extra, names", [
    (["--fc-link", "1=/dev/ttyUSB0,57600"], ["FC link of vehicle 1 '/dev/ttyUSB0,57600'", "a 57600-baud UART",
                                             "/dev/ttyUSB0,921600"]),
    (["--fc-url-template", "/dev/ttyUSB{sysid},57600"], ["FC link of vehicle 1 '/dev/ttyUSB1,57600'"]),
    (["--fc-link", "1=loop://", "--fc-baud", "57600"], ["--fc-baud 57600", "use --fc-baud >= 93210"]),
])
def test_serve_refuses_a_serial_fc_link_too_slow_for_its_traffic(place, capsys, extra, names):
    """At the baud the link's own string gives (it was only --fc-baud that was checked), else --fc-baud."""
    _refused(sb_cli.main, SERVE + extra, capsys, *names)
    _untouched(place)


def test_serve_opens_a_serial_fc_link_without_a_baud_at_fc_baud(place, capsys, monkeypatch):
    from mavio.link import LinkOpenError
    from sim_bridge import serve

    opened = []

    def open_link(url, sysid, compid, baud=None, **kw):
        opened.append((url, baud))
        raise LinkOpenError(f"{url}: not opened in this test")

    monkeypatch.setattr(serve, "open_link", open_link)
    rc, err = _run(sb_cli.main, SERVE + ["--fc-link", "1=/dev/ttyUSB0", "--fc-baud", "460800"], capsys)
    assert rc == 1 and "not opened in this test" in err, err
    assert opened == [("/dev/ttyUSB0", 460800)]  # was opened at the 57600 default whatever --fc-baud said


def test_radio_names_a_serial_node_not_in_its_nodes(place, capsys):
    """It said "sysid 3 is not a vehicle (1..2)" for a node above the highest of --nodes."""
    last = _refused(sb_cli.main, ["radio", "--nodes", "1,2", "--radio-link", "3=loop://"], capsys,
                    "--radio-link for node(s) 3, not in --nodes 1,2")
    assert "not a vehicle" not in last
    _untouched(place)


@pytest.mark.parametrize("extra, names", [
    (["--fc-link", "2=/dev/does-not-exist,921600"], ["FC link of vehicle 2:", "/dev/does-not-exist"]),
    (["--radio-link", "3=/dev/does-not-exist,57600"], ["--radio-link 3=/dev/does-not-exist,57600:"]),
])
def test_serve_names_the_link_that_cannot_be_opened(place, capsys, extra, names):
    """It said only "cannot open serial port '/dev/does-not-exist,...'": which vehicle, which flag?"""
    rc, err = _run(sb_cli.main, SERVE + ["--base-port", "27600", "--radio-base-port", "27700", "--gcs-url", "none",
                                         *extra], capsys)
    last = err.strip().splitlines()[-1]
    assert rc == 1 and "error:" in last, err
    for name in names:
        assert name in last, (name, last)


@pytest.mark.parametrize("argv, names", [
    (SERVE + ["--baud", "9600"], ["--baud 9600: no --radio-link takes it"]),
    (SERVE + ["--xbee", "ro_chars=3"], ["--xbee ro_chars=3: no --radio-link takes it"]),
    (SERVE + ["--fc-baud", "921600"], ["--fc-baud 921600: no FC link takes it"]),
    (SERVE + ["--fc-link", "1=/dev/ttyUSB0,921600", "--fc-baud", "460800"], ["--fc-baud 460800: no FC link takes it"]),
    (["radio", "--nodes", "1,2", "--baud", "115200"], ["--baud 115200: no --radio-link takes it"]),
    (SERVE + ["--radio-link", "2=/dev/ttyUSB0,9600", "--baud", "57600"],
     ["--radio-link 2=/dev/ttyUSB0,9600: the port at 9600 baud, the emulated modem at --baud 57600",
      "/dev/ttyUSB0"]),
    (SERVE + ["--radio-link", "2=/dev/ttyUSB0,9600"],
     ["--radio-link 2=/dev/ttyUSB0,9600: the port at 9600 baud, the emulated modem at the default --baud 57600"]),
])
def test_serve_and_radio_refuse_serial_flags_nothing_takes(place, capsys, argv, names):
    """A serial flag the run would not honour is refused by name (it was accepted and ignored:
    every link UDP; a radio port opened at 9600 while its modem was modelled at 57600)."""
    _refused(sb_cli.main, argv, capsys, *names)
    _untouched(place)


def test_a_malformed_fc_link_is_named_not_fc_baud(place, capsys):
    """--fc-link 1=/dev/ttyUSB0,fast --fc-baud 921600: the link is the fault, not the flag."""
    last = _refused(sb_cli.main, SERVE + ["--fc-link", "1=/dev/ttyUSB0,fast", "--fc-baud", "921600"], capsys, "fast")
    assert "no FC link takes it" not in last
    _untouched(place)
