"""The scheduling policy of a run's processes: SCHED_BATCH in lockstep, SCHED_OTHER in real
time (sim-bridge up --sched)."""

import struct
import subprocess
import sys

import pytest

from flightcore.errors import RunError, UsageError
from mavio.loop import CPU_LATENCY_DEVICE, CpuLatencyRequest, batch_policy_available, cpu_latency_hint
from sim_bridge import launcher
from sim_bridge.cli import build_parser
from sim_bridge.supervise import spawn
from procs import needs_cpu_latency, under_policy

linux_only = pytest.mark.skipif(not batch_policy_available(), reason="SCHED_BATCH is Linux's")
PROBE = [sys.executable, "-c", "from mavio.loop import scheduling_policy; print(scheduling_policy())"]


@linux_only
def test_lockstep_defaults_to_batch_real_time_to_normal_and_the_flag_wins():
    assert launcher.sched_policy(None, lockstep=True) == "batch"
    assert launcher.sched_policy(None, lockstep=False) == "normal"
    assert launcher.sched_policy("normal", lockstep=True) == "normal"
    assert launcher.sched_policy("batch", lockstep=False) == "batch"


def test_a_policy_asked_for_where_there_is_none_is_refused_by_name(monkeypatch):
    monkeypatch.setattr(launcher, "batch_policy_available", lambda: False)
    for asked in ("batch", "normal"):
        with pytest.raises(UsageError, match=rf"--sched {asked}: .*Linux only"):
            launcher.sched_policy(asked, lockstep=True)
    assert launcher.sched_policy(None, lockstep=True) is None  # the default: they keep this one's


@linux_only
@pytest.mark.parametrize("parent, asked", [("normal", "batch"), ("batch", "normal"), ("batch", None)])
def test_a_spawned_child_runs_under_the_policy_asked_for_whatever_its_parents(parent, asked):
    with under_policy(parent):
        p = spawn(PROBE, stdout=subprocess.PIPE, policy=asked)
    out, _ = p.communicate(timeout=30)
    assert p.returncode == 0
    assert out.decode().strip() == (asked or parent)  # None: the parent's


def test_an_unknown_policy_is_refused_naming_it():
    with pytest.raises(ValueError, match="'fifo'"):
        spawn(PROBE, policy="fifo")


def test_a_refused_policy_stops_a_run_that_asked_for_it_and_is_logged_otherwise(monkeypatch):
    spec = launcher.ProcessSpec("bridge", None, ["true"])
    child = launcher.Child(spec, proc=subprocess.Popen(["true"]))
    child.proc.wait()
    got = {"policy": "normal"}  # what a sandbox left
    monkeypatch.setattr(launcher, "scheduling_policy", lambda pid: got["policy"])
    with pytest.raises(RunError, match="--sched batch: the kernel refused the batch scheduling policy: "
                                       "bridge runs under normal"):
        launcher.check_policy(child, "batch", asked=True, log=print)
    logged: list[str] = []
    assert launcher.check_policy(child, "batch", asked=False, log=logged.append) is False
    assert logged == ["the kernel refused the batch scheduling policy: bridge runs under normal; the run goes on"]
    got["policy"] = "batch"
    assert launcher.check_policy(child, "batch", asked=True, log=print) is True
    assert launcher.check_policy(child, None, asked=False, log=print) is True


# ------------------------------------------------------------ --cpu-latency (PM QoS)

def _bound() -> int:
    """The host's effective CPU latency bound now, as the kernel reads it back (us)."""
    with open(CPU_LATENCY_DEVICE, "rb", buffering=0) as f:
        return struct.unpack("=i", f.read(4))[0]


def test_a_cpu_latency_request_writes_its_bound_and_holds_it_until_closed(tmp_path):
    dev = tmp_path / "cpu_dma_latency"  # a plain file stands in for the kernel's device
    dev.write_bytes(b"")
    req = CpuLatencyRequest(25, str(dev))
    assert not req.held
    with req as held:
        assert held is req and req.held
        assert struct.unpack("=i", dev.read_bytes()) == (25,)  # the binary s32 the kernel takes
    assert not req.held
    req.close()  # closing twice is harmless


@pytest.mark.parametrize("bad", [-1, 1.5, True, 2_000_000_001, "0"])
def test_a_cpu_latency_that_is_no_whole_number_of_microseconds_is_refused_naming_it(bad):
    with pytest.raises(ValueError, match=rf"--cpu-latency {bad!r} must be a whole number of microseconds"):
        CpuLatencyRequest(bad)


def test_a_cpu_latency_request_that_cannot_be_held_names_the_device(tmp_path):
    missing = str(tmp_path / "no-such-device")
    assert CpuLatencyRequest.available(missing) == f"{missing}: No such file or directory"
    with pytest.raises(OSError, match=f"{missing}: No such file or directory"):
        CpuLatencyRequest(0, missing).open()


def test_a_lockstep_run_without_a_cpu_latency_request_is_told_of_one_only_where_it_could_hold_it(tmp_path):
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")  # a writable "device": the request could be held
    hint = cpu_latency_hint(True, None, str(dev))
    assert hint is not None and "`--cpu-latency 0` may run lockstep faster" in hint
    assert cpu_latency_hint(True, 0, str(dev)) is None  # held already
    assert cpu_latency_hint(False, None, str(dev)) is None  # real time: its own choice (docs/sitl.md)
    assert cpu_latency_hint(True, None, str(tmp_path / "missing")) is None  # not here: no advice to act on


@pytest.mark.parametrize("text, why", [("-1", "'-1' must be in"), ("0.5", "'0.5' is not a whole number")])
def test_serve_and_up_refuse_a_bad_cpu_latency_flag_naming_it(capsys, text, why):
    parser = build_parser()
    for cmd in ("serve", "up"):
        with pytest.raises(SystemExit) as exc:
            parser.parse_args([cmd, "--scenario", "paper-cyclic", "--cpu-latency", text])
        assert exc.value.code == 2
        assert f"argument --cpu-latency: {why}" in capsys.readouterr().err


def test_up_refuses_a_cpu_latency_it_cannot_hold_before_it_starts_anything(tmp_path, monkeypatch):
    monkeypatch.setattr(launcher.CpuLatencyRequest, "available", staticmethod(lambda: "/dev/x: Permission denied"))
    monkeypatch.setattr(launcher, "Launcher", None)  # nothing may be started
    args = build_parser().parse_args(["up", "--scenario", "paper-cyclic", "--cpu-latency", "0",
                                      "--out", str(tmp_path / "run")])
    with pytest.raises(RunError, match=r"--cpu-latency 0: cannot hold a CPU wake-up latency request: "
                                       r"/dev/x: Permission denied \(Linux, root only"):
        launcher.cmd_up(args)
    assert not (tmp_path / "run").exists()


@needs_cpu_latency
def test_the_kernel_takes_the_request_while_it_is_held_and_drops_it_after():
    before = _bound()
    with CpuLatencyRequest(0):
        assert _bound() == 0
    assert _bound() == before


def test_a_companion_refuses_a_cpu_latency_it_cannot_hold_naming_the_flag(monkeypatch, capsys):
    from companion import cli as companion_cli

    def refuse(self):
        raise OSError(13, f"{self.path}: Permission denied")

    monkeypatch.setattr(CpuLatencyRequest, "open", refuse)
    rc = companion_cli.main(["--sysid", "1", "--autopilot", "udpout:127.0.0.1:9", "--radio", "udpout:127.0.0.1:9",
                             "--cpu-latency", "0"])
    assert rc == 1
    assert (f"companion: error: --cpu-latency 0: cannot hold a CPU wake-up latency request: {CPU_LATENCY_DEVICE}: "
            "Permission denied (Linux, root only; leave --cpu-latency out)") in capsys.readouterr().err
    with pytest.raises(SystemExit):
        companion_cli.build_parser().parse_args(["--sysid", "1", "--autopilot", "x", "--radio", "y",
                                                 "--cpu-latency", "-5"])
    assert "argument --cpu-latency: '-5' must be in [0, 2000000000] microseconds" in capsys.readouterr().err


@needs_cpu_latency
def test_a_companion_holds_the_cpu_latency_while_it_runs():
    p = subprocess.run([sys.executable, "-m", "companion.cli", "--sysid", "1", "--autopilot", "udpout:127.0.0.1:9",
                        "--radio", "udpout:127.0.0.1:9", "--cpu-latency", "0", "--exit-after-silent", "0.3"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert f"vehicle 1: holding a CPU wake-up latency request of 0 us ({CPU_LATENCY_DEVICE})" in p.stderr
