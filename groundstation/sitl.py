"""Starting and stopping the SITL stack (``sim-bridge up``) from the ground station.

:class:`SitlStack` runs ``sim-bridge up`` in its own session (so its process group can be
signalled as a whole) with a parent-death signal (so it cannot outlive a killed ground
station), its output in a log file. :meth:`SitlStack.stop` sends SIGTERM to the group, then
SIGKILL after a timeout, and finally kills any process still alive that the launcher listed
in ``endpoints.json`` (the launcher starts each child in a session of its own). Use it as a
context manager, or call ``stop()`` in a ``finally``.

MAVLink 2 signing: ``sim-bridge up`` signs every link by default. With ``signing`` (the
default) the stack is given ``--key KEY`` where KEY is ``key_path`` or, if None, a fresh key
written to ``OUT/signing.key`` (mode 0600) before the stack starts, so the ground station
holds the run's key from the first frame (:meth:`SitlStack.key`). ``signing=False`` passes
``--no-signing``.
"""

from __future__ import annotations

import json
import os
import shlex
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from sim_bridge.supervise import WRITING_MAX_S, output_progress, signal_group, spawn, terminate

HOST = "127.0.0.1"
STOP_TIMEOUT_S = 20.0  # the launcher stops the bridge (which writes its files) then the companions: killed
# once the run directory's files stood still this long (sim_bridge.supervise.output_progress)
KILL_WAIT_S = 10.0


def pick_udp_port(host: str = HOST) -> int:
    """A UDP port nobody uses now, picked by the OS."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((host, 0))
    port = s.getsockname()[1]
    s.close()
    return port


def default_command() -> list[str]:
    """``sim-bridge up`` run by this interpreter."""
    return [sys.executable, "-m", "sim_bridge.cli", "up"]


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except (ProcessLookupError, PermissionError):
        return False
    stat = Path(f"/proc/{pid}/stat")
    try:
        return stat.read_text().rsplit(")", 1)[-1].split()[0] != "Z"
    except OSError:
        return not stat.parent.exists()


@dataclass
class SitlStack:
    """``sim-bridge up`` with the ground station at ``udpout:127.0.0.1:gcs_port``.

    ``duration_s`` None: the scenario's. ``sets``: ``--set KEY=VALUE`` overrides.
    ``command``: the program to run instead of ``sim-bridge up`` (tests use a fake).
    ``gcs_lockstep``: ``--gcs-lockstep`` (the ground station answers TIMESYNC each tick the
    radio delivers to it, and the lockstep clock waits for it)."""

    vehicles: int
    scenario: str
    out: Path
    gcs_port: int
    lockstep: bool = False
    duration_s: float | None = None
    sets: tuple[str, ...] = ()
    command: list[str] | None = None
    signing: bool = True
    key_path: Path | None = None
    gcs_lockstep: bool = False
    proc: subprocess.Popen | None = field(default=None, init=False)
    log_path: Path | None = field(default=None, init=False)

    @property
    def gcs_url(self) -> str:
        """Where the GCS listens: the stack sends to it and takes replies from it."""
        return f"udpin:{HOST}:{self.gcs_port}"

    def argv(self) -> list[str]:
        cmd = list(self.command) if self.command else default_command()
        cmd += ["--vehicles", str(self.vehicles), "--scenario", self.scenario,
                "--lockstep" if self.lockstep else "--realtime", "--out", str(self.out),
                "--gcs-url", f"udpout:{HOST}:{self.gcs_port}"]
        if self.duration_s is not None:
            cmd += ["--duration", repr(float(self.duration_s))]
        for kv in self.sets:
            cmd += ["--set", kv]
        if self.gcs_lockstep:
            cmd += ["--gcs-lockstep"]
        if not self.signing:
            cmd += ["--no-signing"]
        elif self.key_path is not None:
            cmd += ["--key", str(self.key_path)]
        return cmd

    def ensure_key(self) -> Path | None:
        """The run's key file (written now if the stack is to sign and none was given)."""
        if self.signing and self.key_path is None:
            from mavio.signing import keygen

            self.out.mkdir(parents=True, exist_ok=True)
            self.key_path = keygen(self.out / "signing.key", force=True).resolve()
        return self.key_path if self.signing else None

    def key(self) -> bytes | None:
        """The 32-byte signing key of the run, or None without signing."""
        path = self.ensure_key()
        if path is None:
            return None
        from mavio.signing import load_key

        return load_key(path)

    def start(self) -> "SitlStack":
        self.out.mkdir(parents=True, exist_ok=True)
        self.ensure_key()
        self.log_path = self.out / "sim-bridge-up.log"
        with open(self.log_path, "wb") as log:
            log.write(f"$ {shlex.join(self.argv())}\n".encode())
            log.flush()
            self.proc = spawn(self.argv(), stdout=log, stderr=subprocess.STDOUT)
        return self

    def poll(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def wait(self, timeout_s: float) -> int | None:
        if self.proc is None:
            return None
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def recorded_pids(self) -> list[int]:
        ep = self.out / "endpoints.json"
        try:
            return [int(r["pid"]) for r in json.loads(ep.read_text()) if r.get("pid")]
        except (OSError, ValueError, KeyError, TypeError):
            return []

    def tail(self, lines: int = 15) -> str:
        if self.log_path is None or not self.log_path.exists():
            return ""
        return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> int | None:
        """Stop the stack and everything it started; returns the launcher's exit status."""
        if self.proc is None:
            return None
        p = self.proc
        out = self.out  # a long run's files take their time: the wait lasts while they are written
        terminate(p, timeout_s, KILL_WAIT_S, progress=lambda: output_progress(out), max_s=WRITING_MAX_S + timeout_s)
        deadline = time.monotonic() + 5.0
        for pid in self.recorded_pids():
            while alive(pid) and time.monotonic() < deadline:
                time.sleep(0.05)
            if alive(pid):
                signal_group(pid, signal.SIGKILL)
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                end = time.monotonic() + 2.0
                while alive(pid) and time.monotonic() < end:
                    time.sleep(0.02)
        return p.returncode

    def __enter__(self) -> "SitlStack":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
