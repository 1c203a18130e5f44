"""``sim-bridge up``: one bridge (``sim-bridge serve`` with the hosted radio) and N companion
processes on loopback, torn down together.

Children run in their own sessions (so a terminal's Ctrl-C reaches only the launcher, which
then stops them in order: bridge first, so it writes its files, then the companions) and,
on Linux, with a parent-death signal so they cannot outlive a killed launcher. Any child
that exits while the bridge is still running is an error: the rest are stopped and the
launcher exits 1 naming it. Every stop is SIGTERM, then SIGKILL after a timeout.

``DIR/endpoints.json`` lists every process started: role, sysid, pid, command line, the
endpoints it listens on and the ones it sends to, and its log file.
"""

from __future__ import annotations

import atexit
import ctypes
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from flightcore.errors import FormationError

from .radio import RadioConfig, RadioError
from .serve import (DEFAULT_BASE_PORT, DEFAULT_GCS_URL, DEFAULT_RADIO_BASE_PORT, EXIT_FAIL, EXIT_OK,
                    EXIT_USAGE, UsageError, load_mission)
from .udp import EndpointError, parse_udp_url, pick_port_block

HOST = "127.0.0.1"
TERM_TIMEOUT_S = 5.0  # SIGTERM -> SIGKILL
BRIDGE_STOP_TIMEOUT_S = 15.0  # a stopping bridge writes its files first
POLL_S = 0.1
PR_SET_PDEATHSIG = 1


def add_up_arguments(p) -> None:
    p.add_argument("--vehicles", type=int, help="number of vehicles (default: the scenario's vehicles.count)")
    p.add_argument("--scenario", required=True, help="built-in name (paper-cyclic, ...) or a .toml file")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", default=[],
                   help="override a scenario key for the bridge and every companion (repeatable)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", dest="lockstep", action="store_true", default=True, help="lockstep (default)")
    mode.add_argument("--realtime", dest="lockstep", action="store_false", help="tick by the wall clock")
    p.add_argument("--duration", type=float, help="simulated seconds (default: the scenario's)")
    p.add_argument("--out", default="runs/sitl", help="run directory (default runs/sitl)")
    p.add_argument("--base-port", type=int, default=DEFAULT_BASE_PORT,
                   help=f"FC links on base + i; a busy block moves up (default {DEFAULT_BASE_PORT})")
    p.add_argument("--radio-base-port", type=int, default=DEFAULT_RADIO_BASE_PORT,
                   help=f"radio links on base + i; a busy block moves up (default {DEFAULT_RADIO_BASE_PORT})")
    p.add_argument("--gcs-url", default=DEFAULT_GCS_URL, help=f"ground-station node (default {DEFAULT_GCS_URL})")
    p.add_argument("--failsafe-timeout", type=float, default=2.0, help="passed to the bridge (default 2 s)")
    p.add_argument("--seed", type=int, help="passed to the bridge")
    p.add_argument("--companion-command", metavar="CMD",
                   help="command that starts a companion, before its --sysid ... flags "
                        "(default: the `companion` console script)")


@dataclass
class ProcessSpec:
    """A process to start: ``argv`` plus what endpoints.json says about it."""

    role: str  # "bridge" or "companion"
    sysid: int | None
    argv: list[str]
    listens: list[str] = field(default_factory=list)
    sends_to: list[str] = field(default_factory=list)
    log: Path | None = None  # None: inherit the launcher's stdout/stderr

    @property
    def name(self) -> str:
        return self.role if self.sysid is None else f"{self.role} {self.sysid}"


@dataclass
class Child:
    spec: ProcessSpec
    proc: subprocess.Popen
    log_fh: object = None
    started_wall: float = 0.0


def _set_pdeathsig() -> None:  # runs in the child between fork and exec
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:  # pragma: no cover - not glibc: the launcher's atexit still cleans up
        pass


def companion_command() -> list[str]:
    """The companion's console script next to this interpreter, or ``python -c`` into it."""
    script = Path(sys.executable).with_name("companion")
    if script.is_file() and os.access(script, os.X_OK):
        return [str(script)]
    return [sys.executable, "-c", "import sys; from companion.cli import main; sys.exit(main())"]


def build_specs(args, n: int, fc_base: int, radio_base: int, out: Path) -> list[ProcessSpec]:
    common = ["--scenario", args.scenario]
    sets = [x for kv in args.set for x in ("--set", kv)]
    # the bridge takes the fleet size as --vehicles; a companion as a scenario override
    companion_sets = sets + (["--set", f"vehicles.count={n}"] if args.vehicles is not None else [])
    bridge = [sys.executable, "-m", "sim_bridge.cli", "serve", "--vehicles", str(n), *common, *sets,
              "--lockstep" if args.lockstep else "--realtime", "--out", str(out),
              "--base-port", str(fc_base), "--radio-base-port", str(radio_base),
              "--gcs-url", args.gcs_url, "--failsafe-timeout", repr(args.failsafe_timeout)]
    if args.duration is not None:
        bridge += ["--duration", repr(args.duration)]
    if args.seed is not None:
        bridge += ["--seed", str(args.seed)]
    gcs = [] if args.gcs_url.lower() == "none" else [args.gcs_url]
    cmd = shlex.split(args.companion_command) if args.companion_command else companion_command()
    specs = [ProcessSpec("bridge", None, bridge,
                         listens=[f"udpin:{HOST}:{fc_base + i}" for i in range(1, n + 1)]
                         + [f"udpin:{HOST}:{radio_base + i}" for i in range(1, n + 1)],
                         sends_to=gcs)]
    for i in range(1, n + 1):
        ap, radio = f"udpout:{HOST}:{fc_base + i}", f"udpout:{HOST}:{radio_base + i}"
        specs.append(ProcessSpec("companion", i, cmd + [
            "--sysid", str(i), "--autopilot", ap, "--radio", radio, *common, *companion_sets],
            listens=[], sends_to=[ap, radio], log=out / f"companion-{i}.log"))
    return specs


class Launcher:
    """Starts processes, watches them, and always stops every one it started."""

    def __init__(self, log=None):
        self.children: list[Child] = []
        self.log = log or (lambda msg: print(f"sim-bridge up: {msg}", file=sys.stderr, flush=True))
        self.stop_signal: int | None = None
        atexit.register(self.stop_all)

    def start(self, spec: ProcessSpec) -> Child:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        fh = None
        if spec.log is not None:
            spec.log.parent.mkdir(parents=True, exist_ok=True)
            fh = open(spec.log, "wb")
        proc = subprocess.Popen(spec.argv, stdin=subprocess.DEVNULL, stdout=fh, stderr=subprocess.STDOUT if fh else None,
                                env=env, start_new_session=True,
                                preexec_fn=_set_pdeathsig if sys.platform.startswith("linux") else None)
        child = Child(spec, proc, fh, time.monotonic())
        self.children.append(child)
        return child

    def request_stop(self, signum, frame=None) -> None:
        self.stop_signal = signum

    def watch(self, bridge: Child) -> int:
        """Wait until the bridge ends, a child dies, or a stop is requested; return the exit code."""
        while True:
            if self.stop_signal is not None:
                self.log(f"stopping on signal {signal.Signals(self.stop_signal).name}")
                self._stop(bridge, BRIDGE_STOP_TIMEOUT_S)
                return 128 + self.stop_signal
            rc = bridge.proc.poll()
            if rc is not None:
                if rc == 0:
                    return EXIT_OK
                self.log(f"the bridge (pid {bridge.proc.pid}) exited with status {rc}; stopping the companions")
                return EXIT_FAIL
            for c in self.children:
                if c is not bridge and c.proc.poll() is not None:
                    self.log(f"{c.spec.name} (pid {c.proc.pid}) exited with status {c.proc.returncode} "
                             f"after {time.monotonic() - c.started_wall:.1f} s; stopping the rest"
                             + _tail(c.spec.log))
                    return EXIT_FAIL
            time.sleep(POLL_S)

    def _stop(self, child: Child, timeout_s: float = TERM_TIMEOUT_S) -> None:
        p = child.proc
        if p.poll() is None:
            _signal_group(p, signal.SIGTERM)
            try:
                p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.log(f"{child.spec.name} (pid {p.pid}) ignored SIGTERM for {timeout_s:g} s; killing it")
                _signal_group(p, signal.SIGKILL)
                p.wait(TERM_TIMEOUT_S)
        if child.log_fh is not None:
            child.log_fh.close()
            child.log_fh = None

    def stop_all(self) -> None:
        """Stop every child still running: the bridge first (it writes its files), then the rest."""
        order = sorted(self.children, key=lambda c: c.spec.role != "bridge")
        for c in order:
            try:
                self._stop(c, BRIDGE_STOP_TIMEOUT_S if c.spec.role == "bridge" else TERM_TIMEOUT_S)
            except Exception as exc:  # noqa: BLE001 - keep stopping the others
                self.log(f"could not stop {c.spec.name} (pid {c.proc.pid}): {exc}")


def _signal_group(p: subprocess.Popen, sig: int) -> None:
    """Signal a running child's process group (start_new_session: its id is the child's pid)."""
    try:
        os.killpg(p.pid, sig)
    except ProcessLookupError:
        pass
    except PermissionError:  # pragma: no cover
        p.send_signal(sig)


def _tail(path: Path | None, lines: int = 12) -> str:
    if path is None or not path.exists():
        return ""
    text = path.read_text(errors="replace").rstrip().splitlines()[-lines:]
    return f". Last lines of {path}:\n    " + "\n    ".join(text) if text else f" ({path} is empty)"


def _endpoint_record(c: Child) -> dict:
    s = c.spec
    return {"role": s.role, "sysid": s.sysid, "pid": c.proc.pid, "argv": s.argv, "command": shlex.join(s.argv),
            "listens": s.listens, "sends_to": s.sends_to, "log": str(s.log) if s.log else None}


def cmd_up(args) -> int:
    try:
        if args.vehicles is not None and args.vehicles < 1:
            raise UsageError(f"--vehicles {args.vehicles} must be at least 1")
        sc, mission = load_mission(args.scenario, args.set, args.vehicles, args.duration, args.seed)
        RadioConfig.from_dict(sc.radio)
        if args.gcs_url.lower() != "none":
            parse_udp_url(args.gcs_url)
        n = mission.n
        offsets = range(1, n + 1)
        fc_base = pick_port_block(HOST, args.base_port, offsets)
        radio_base = pick_port_block(HOST, args.radio_base_port, offsets,
                                     avoid={fc_base + i for i in offsets})
    except (FormationError, RadioError, UsageError, EndpointError, ValueError) as exc:
        print(f"sim-bridge up: error: {exc}", file=sys.stderr, flush=True)
        return EXIT_USAGE
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    launcher = Launcher()
    old = {s: signal.signal(s, launcher.request_stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        specs = build_specs(args, n, fc_base, radio_base, out)
        bridge = launcher.start(specs[0])
        for spec in specs[1:]:
            launcher.start(spec)
        records = [_endpoint_record(c) for c in launcher.children]
        tmp = out / "endpoints.json.part"
        tmp.write_text(json.dumps(records, indent=2))
        tmp.replace(out / "endpoints.json")
        if fc_base != args.base_port or radio_base != args.radio_base_port:
            launcher.log(f"default ports busy: FC links on {fc_base}+i, radio on {radio_base}+i")
        gcs = args.gcs_url
        if gcs.lower() != "none":
            mode, host, port = parse_udp_url(gcs)
            hint = (f"connect MAVProxy with mavproxy.py --master udpin:{host}:{port}" if mode == "out"
                    else f"connect MAVProxy with mavproxy.py --master udpout:{host}:{port}")
            print(f"sim-bridge up: {n} vehicles ({'lockstep' if args.lockstep else 'real time'}); ground station "
                  f"endpoint udp {host}:{port}: {hint}; processes in {out / 'endpoints.json'}", flush=True)
        rc = launcher.watch(bridge)
    finally:
        launcher.stop_all()
        for s, h in old.items():
            signal.signal(s, h)
    if rc == EXIT_OK:
        print(f"sim-bridge up: done; run directory {out}", flush=True)
    return rc
