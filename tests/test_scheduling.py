"""The scheduling policy of a run's processes: SCHED_BATCH in lockstep (sim-bridge up --sched)."""

import subprocess
import sys

import pytest

from flightcore.errors import UsageError
from mavio.loop import batch_policy_available, scheduling_policy
from sim_bridge import launcher
from sim_bridge.supervise import spawn

linux_only = pytest.mark.skipif(not batch_policy_available(), reason="SCHED_BATCH is Linux's")


def test_lockstep_defaults_to_batch_real_time_to_normal_and_the_flag_wins():
    assert launcher.sched_batch(None, lockstep=True) is batch_policy_available()
    assert launcher.sched_batch(None, lockstep=False) is False
    assert launcher.sched_batch("normal", lockstep=True) is False
    if batch_policy_available():
        assert launcher.sched_batch("batch", lockstep=False) is True


def test_batch_asked_for_where_there_is_none_is_refused_by_name(monkeypatch):
    monkeypatch.setattr(launcher, "batch_policy_available", lambda: False)
    with pytest.raises(UsageError, match=r"--sched batch: .*no SCHED_BATCH"):
        launcher.sched_batch("batch", lockstep=True)
    assert launcher.sched_batch(None, lockstep=True) is False  # the default falls back quietly


@linux_only
@pytest.mark.parametrize("batch", [True, False])
def test_a_spawned_child_runs_under_the_policy_asked_for(batch):
    probe = [sys.executable, "-c", "from mavio.loop import scheduling_policy; print(scheduling_policy())"]
    p = spawn(probe, stdout=subprocess.PIPE, batch_policy=batch)
    out, _ = p.communicate(timeout=30)
    assert p.returncode == 0
    # without the flag the child keeps this process's policy (what a CI runner gave it)
    assert out.strip() == (b"batch" if batch else scheduling_policy().encode())
