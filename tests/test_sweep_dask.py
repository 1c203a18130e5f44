"""Sweeps on Dask: a real scheduler and workers on 127.0.0.1 (the `dask` CLIs as
subprocesses), a local cluster, and an unreachable scheduler."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from procs import stop_groups

pytest.importorskip("distributed")

SPEC = """
scenario = "paper-cyclic"
seeds = 3
[set]
duration = 3.0
"output.rate_hz" = 10
"noise.position_m" = 0.02
[grid]
"radio.loss" = [0.0, 0.5]
"law.cm_gain_k" = [1.0, 1.5]
"""
START_TIMEOUT_S = 90.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def dask_exe() -> list[str]:
    exe = Path(sys.executable).with_name("dask")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "distributed.cli.dask_spec"]


def run_cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "sim_bridge.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def stop(procs) -> None:
    """SIGTERM, then SIGKILL after 5 s, each process this test started (its own session):
    the workers first, then the scheduler (procs[0]). A worker told to stop while the
    scheduler closes can hang in distributed's own close (CancelledError in
    ``Worker.close``, seen in its log) until the SIGKILL."""
    stop_groups(procs[1:], wait_s=5.0)
    stop_groups(procs[:1], wait_s=5.0)


@pytest.fixture
def cluster(tmp_path):
    """A scheduler and two single-threaded workers, all on 127.0.0.1; stopped afterwards."""
    from distributed import Client

    port = free_port()
    addr = f"tcp://127.0.0.1:{port}"
    procs = []
    logs = []
    try:
        log = open(tmp_path / "scheduler.log", "w")
        logs.append(log)
        procs.append(subprocess.Popen(dask_exe() + ["scheduler", "--host", "127.0.0.1", "--port", str(port),
                                                    "--no-dashboard"], stdout=log, stderr=subprocess.STDOUT,
                                      start_new_session=True))
        for k in range(2):
            log = open(tmp_path / f"worker{k}.log", "w")
            logs.append(log)
            procs.append(subprocess.Popen(dask_exe() + ["worker", addr, "--host", "127.0.0.1", "--nthreads", "1",
                                                        "--no-nanny", "--no-dashboard", "--death-timeout", "60",
                                                        "--local-directory", str(tmp_path / f"w{k}")],
                                          stdout=log, stderr=subprocess.STDOUT, start_new_session=True))
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            try:
                with Client(addr, timeout=5) as c:
                    c.wait_for_workers(2, timeout=max(1.0, deadline - time.monotonic()))
                break
            except (OSError, TimeoutError):
                if time.monotonic() > deadline or any(p.poll() is not None for p in procs):
                    raise RuntimeError("the dask cluster did not start: " + "".join(
                        (tmp_path / n).read_text()[-2000:] for n in ("scheduler.log", "worker0.log")))
                time.sleep(0.5)
        yield addr
    finally:
        stop(procs)
        for log in logs:
            log.close()


@pytest.mark.slow
def test_rows_through_a_scheduler_equal_a_local_run(tmp_path, cluster):
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC)
    local = run_cli("sweep", str(spec), "--out", str(tmp_path / "local"), "--workers", "0")
    assert local.returncode == 0, local.stderr
    remote = run_cli("sweep", str(spec), "--out", str(tmp_path / "remote"), "--scheduler", cluster,
                     "--connect-timeout", "20", "--timeout", "240")
    assert remote.returncode == 0, remote.stderr
    a = (tmp_path / "local" / "runs.csv").read_text()
    b = (tmp_path / "remote" / "runs.csv").read_text()
    assert len(a.splitlines()) == 1 + 2 * 2 * 3
    assert a == b
    assert '"kind": "scheduler"' in (tmp_path / "remote" / "sweep.json").read_text()


@pytest.mark.slow
def test_rows_from_a_local_cluster_equal_a_local_run(tmp_path):
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC)
    local = run_cli("sweep", str(spec), "--out", str(tmp_path / "local"), "--workers", "0")
    dask = run_cli("sweep", str(spec), "--out", str(tmp_path / "dask"), "--workers", "2", "--connect-timeout", "60")
    assert local.returncode == 0 and dask.returncode == 0, dask.stderr
    assert (tmp_path / "local" / "runs.csv").read_text() == (tmp_path / "dask" / "runs.csv").read_text()
    assert '"kind": "local-dask"' in (tmp_path / "dask" / "sweep.json").read_text()


def test_an_unreachable_scheduler_is_one_line_and_exit_1_within_seconds(tmp_path):
    spec = tmp_path / "spec.toml"
    spec.write_text(SPEC)
    t0 = time.monotonic()
    r = run_cli("sweep", str(spec), "--out", str(tmp_path / "o"), "--scheduler",
                f"tcp://127.0.0.1:{free_port()}", "--connect-timeout", "2", timeout=60)
    took = time.monotonic() - t0
    assert r.returncode == 1, r.stderr
    err = r.stderr.strip().splitlines()
    assert err[-1].startswith("sim-bridge sweep: error: cannot reach the Dask scheduler at tcp://127.0.0.1:")
    assert "within 2 s" in err[-1]
    assert not any("Traceback" in line for line in err)
    assert took < 20, took
    assert not (tmp_path / "o" / "runs.csv").exists()


LONG_SPEC = """
scenario = "paper-cyclic"
seeds = 400
[set]
"sim.link" = "radio"
[grid]
"radio.loss" = [0.0, 0.3, 0.6]
"""


@pytest.mark.slow
def test_ctrl_c_on_a_local_cluster_keeps_the_finished_runs_with_no_worker_traceback(tmp_path):
    """A terminal's Ctrl-C (SIGINT to the sweep's whole process group, its Dask workers too)
    once some runs are done: exit 130, the finished runs written with sweep.json's complete
    false, one line about it, no worker's KeyboardInterrupt traceback, no process left."""
    import json
    import os
    import signal

    spec = tmp_path / "spec.toml"
    spec.write_text(LONG_SPEC)
    out = tmp_path / "o"
    p = subprocess.Popen([sys.executable, "-m", "sim_bridge.cli", "sweep", str(spec), "--out", str(out),
                          "--workers", "2", "--connect-timeout", "60"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    import queue
    import threading

    got: queue.Queue = queue.Queue()
    try:
        reader = threading.Thread(target=lambda: [got.put(ln) for ln in iter(p.stderr.readline, "")] + [got.put("")],
                                  daemon=True)
        reader.start()
        lines = []
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:  # until the first progress line: some runs are done
            try:
                line = got.get(timeout=max(0.1, deadline - time.monotonic()))
            except queue.Empty:
                break
            lines.append(line)
            if not line or line.startswith("sweep: ") and "/1200 runs" in line:
                break
        assert any("/1200 runs" in ln for ln in lines), "".join(lines)
        os.killpg(p.pid, signal.SIGINT)
        p.wait(60)
        reader.join(10)
    finally:
        stop_groups([p])
    rest = ""
    while not got.empty():
        rest += got.get()
    err = "".join(lines) + rest
    assert p.returncode == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    doc = json.loads((out / "sweep.json").read_text())
    assert doc["complete"] is False and doc["stopped"]["signal"] == "SIGINT"
    done = doc["n_runs_done"]
    assert 0 < done < 1200 and f"stopped by SIGINT after {done} of 1200 runs" in err, err
    assert len((out / "runs.csv").read_text().splitlines()) == 1 + done
    left = deadline = time.monotonic() + 15  # nothing of the sweep's group left (its Dask workers neither)
    while time.monotonic() < deadline:
        try:
            os.killpg(p.pid, 0)
        except ProcessLookupError:
            left = None
            break
        time.sleep(0.1)
    assert left is None, subprocess.run(["ps", "-o", "pid,pgid,args", "-g", str(p.pid)], capture_output=True,
                                        text=True).stdout
