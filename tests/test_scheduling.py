"""The scheduling policy of a run's processes: SCHED_BATCH in lockstep, SCHED_OTHER in real
time (sim-bridge up --sched)."""

import subprocess
import sys

import pytest

from flightcore.errors import RunError, UsageError
from mavio.loop import batch_policy_available
from sim_bridge import launcher
from sim_bridge.supervise import spawn
from procs import under_policy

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
