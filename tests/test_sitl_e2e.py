"""End to end: ``sim-bridge up`` with the real companion processes, lockstep, paper Fig. 4.

The acceptance run is ``sim-bridge up --vehicles 3 --scenario paper-cyclic --lockstep
--duration 120 --out DIR``: at t = 60 s and t = 120 s the centre of mass is within 0.05 m
of (3, 0) and (10, 0) and every pairwise distance within 0.05 m of sqrt(3) (triangle of
radius 1); radio.tlog holds every vehicle's HEARTBEAT and LOCAL_POSITION_NED and the
radio's RADIO_STATUS; no process is left. With 30 % frame loss the formation still closes
to 0.1 m.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mavio.loop import scheduling_policy
from sim_bridge.udp import pick_port_block
import procs  # noqa: E402
from procs import alive  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


pytestmark = [pytest.mark.sitl, pytest.mark.lockstep]
HOST = "127.0.0.1"
SIDE = math.sqrt(3.0)  # triangle of circumradius 1 m




def run_up(out: Path, *args, timeout_s: float = 400.0) -> tuple[subprocess.CompletedProcess, float]:
    """``sim-bridge up`` on free ports; kills it and every pid it recorded if anything fails."""
    base = pick_port_block(HOST, 27000 + (os.getpid() % 200) * 40, range(1, 4))
    radio = pick_port_block(HOST, base + 10, range(0, 4), avoid={base + 1, base + 2, base + 3})
    cmd = [sys.executable, "-m", "sim_bridge.cli", "up", "--vehicles", "3", "--scenario", "paper-cyclic",
           "--lockstep", "--out", str(out), "--base-port", str(base), "--radio-base-port", str(radio + 1),
           "--gcs-url", f"udpout:{HOST}:{radio}", *args]
    start = time.monotonic()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        stdout, stderr = p.communicate(timeout=timeout_s)
    finally:
        procs.stop_run(p, out)
    return subprocess.CompletedProcess(cmd, p.returncode, stdout, stderr), time.monotonic() - start


def positions_at(out: Path, t: float) -> np.ndarray:
    """(3, 3) positions of vehicles 1..3 at the trajectory sample nearest ``t``."""
    return procs.positions_at(out, t, n=3)


def pairwise(p: np.ndarray) -> list[float]:
    return [float(np.linalg.norm(p[i, :2] - p[j, :2])) for i, j in ((0, 1), (1, 2), (0, 2))]


def tlog_sources(path: Path) -> set[tuple[str, int]]:
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(path))
    seen = set()
    while (m := log.recv_match()) is not None:
        seen.add((m.get_type(), m.get_srcSystem()))
    return seen


def _check_clean_exit(out: Path, proc) -> None:
    assert proc.returncode == 0, f"stdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
    recs = json.loads((out / "endpoints.json").read_text())
    assert sorted(r["sysid"] or 0 for r in recs) == [0, 1, 2, 3]
    assert not [r for r in recs if alive(r["pid"])], "a process outlived `sim-bridge up`"


def test_short_lockstep_flight_takes_off_and_talks_over_the_radio(tmp_path):
    proc, wall = run_up(tmp_path, "--duration", "15")
    _check_clean_exit(tmp_path, proc)
    p = positions_at(tmp_path, 15.0)
    assert np.all(np.abs(p[:, 2] - 1.0) < 0.1), f"altitudes {p[:, 2]}"
    seen = tlog_sources(tmp_path / "radio.tlog")
    for i in (1, 2, 3):
        assert ("HEARTBEAT", i) in seen and ("LOCAL_POSITION_NED", i) in seen
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["sitl"]["mode"] == "lockstep" and summary["sitl"]["stop"] == "duration"
    assert all(v["failsafe_ticks"] == 0 for v in summary["sitl"]["vehicles"].values())
    # the CPU the run cost, the shared-host figure of docs/performance.md: the bridge's over its
    # run (one thread: at most its wall time, plus a clock tick), each companion's over its steps
    sitl = summary["sitl"]
    assert 0 < sitl["bridge_cpu_s"] <= sitl["wall_s"] + 0.05, sitl
    # lockstep: every process under SCHED_BATCH where there is one (sim-bridge up --sched)
    want = "batch" if procs.batch_allowed() else scheduling_policy()
    assert sitl["scheduling"] == want
    for i in (1, 2, 3):
        assert f"scheduling {want})" in (tmp_path / f"companion-{i}.log").read_text()
    for i in (1, 2, 3):
        line = [ln for ln in (tmp_path / f"companion-{i}.log").read_text().splitlines() if "stopping after" in ln]
        cpu = float(line[-1].split("CPU ", 1)[1].split(" s", 1)[0])
        assert 0 < cpu <= wall, (i, line[-1])


@pytest.mark.slow
@pytest.mark.xdist_group("paper-cyclic-acceptance")  # one stack for the class (make test: --dist loadgroup)
class TestPaperCyclicAcceptance:
    """The acceptance command, run once for the class."""

    @pytest.fixture(scope="class")
    def run(self, tmp_path_factory):
        out = tmp_path_factory.mktemp("paper-cyclic-lockstep")
        proc, wall = run_up(out, "--duration", "120")
        return out, proc, wall

    def test_exits_0_and_leaves_no_process(self, run):
        out, proc, wall = run
        _check_clean_exit(out, proc)

    @pytest.mark.parametrize("t, cm_ref", [(60.0, (3.0, 0.0)), (120.0, (10.0, 0.0))])
    def test_centre_of_mass_and_triangle(self, run, t, cm_ref):
        out, proc, _ = run
        assert proc.returncode == 0, proc.stderr
        p = positions_at(out, t)
        cm = p[:, :2].mean(axis=0)
        assert np.hypot(*(cm - np.array(cm_ref))) < 0.05, f"CM {cm} at t={t}"
        assert np.all(np.abs(np.array(pairwise(p)) - SIDE) < 0.05), f"distances {pairwise(p)} at t={t}"

    def test_radio_tlog_has_every_vehicle_and_the_radio(self, run):
        out, proc, _ = run
        seen = tlog_sources(out / "radio.tlog")
        for i in (1, 2, 3):
            assert ("HEARTBEAT", i) in seen and ("LOCAL_POSITION_NED", i) in seen, sorted(seen)
        assert ("RADIO_STATUS", 51) in seen

    def test_lockstep_speed_is_reported(self, run):
        out, proc, wall = run
        summary = json.loads((out / "summary.json").read_text())
        print(f"\nlockstep paper-cyclic: 120 s simulated, bridge wall {summary['sitl']['wall_s']:.1f} s "
              f"({summary['sitl']['sim_speed']:.2f} x real time), `up` wall {wall:.1f} s")
        assert summary["sitl"]["sim_speed"] > 0.5


@pytest.mark.slow
def test_lockstep_runs_are_deterministic_even_with_frame_loss(tmp_path):
    """Same scenario and seed: the same trajectory, bit for bit (docs/protocol.md, Lockstep),
    whether the processes sleep between frames (the default) or poll (``--spin-wait``)."""
    runs = []
    for k, waiting in enumerate(([], ["--spin-wait", "0.002"])):
        out = tmp_path / f"run{k}"
        proc, _ = run_up(out, "--duration", "30", "--set", "radio.loss=0.3", *waiting)
        _check_clean_exit(out, proc)
        runs.append((out / "trajectory.csv").read_bytes())
    assert runs[0] == runs[1]
