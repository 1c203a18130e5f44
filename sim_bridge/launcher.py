"""``sim-bridge up``: one bridge (``sim-bridge serve`` with the hosted radio) and N companion
processes on loopback (or on ``--host``), torn down together; with ``--netns`` each part in a
Linux network namespace of its own on a private subnet (:mod:`sim_bridge.netns`), the
namespaces deleted with the run.

Children run in their own sessions (so a terminal's Ctrl-C reaches only the launcher, which
then stops them in order: bridge first, so it writes its files, then the companions) and,
on Linux, with a parent-death signal so they cannot outlive a killed launcher. Any child
that exits while the bridge is still running is an error: the rest are stopped and the
launcher exits 1 naming it. Every stop is SIGTERM, then SIGKILL after a timeout.

``DIR/endpoints.json`` lists every process started: role, sysid, pid, command line, the
endpoints it listens on and the ones it sends to, its log file, the signing key file, and
the network namespace and address it runs in (``netns`` null on the launcher's own host).

``--gcs-command CMD`` starts a ground station with the run (role ``gcs``; ``{gcs_url}`` in
CMD becomes the connection string it opens); its exit is logged and the run goes on.

Signing is on by default: a fresh 32-byte key for the run is written to ``DIR/signing.key``
(mode 0600) and given to the bridge and every companion with ``--key``; ``--key FILE``
uses a given key, ``--passphrase TEXT`` derives one (written to ``DIR/signing.key`` so no
child has it on its command line), ``--no-signing`` turns signing off.

``--companion-exit``: what a companion's exit does while the bridge runs: ``stop`` (the
default: stop everything, exit 1), ``continue`` (log it; its vehicle flies the bridge's
failsafe) or ``restart`` (start it again after ``RESTART_DELAY_S``; it rejoins).
"""

from __future__ import annotations

import atexit
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from typing import IO
from pathlib import Path

from flightcore.errors import EXIT_FAIL, EXIT_OK, RunError, UsageError
from mavio import argtypes
from mavio.loop import POLICIES, CpuLatencyRequest, batch_policy_available, cpu_latency_refused, scheduling_policy
from mavio.signing import fingerprint, key_from_passphrase, keygen, load_key, write_key

from . import hil, netns, ptys
from .output import dumps_summary
from .radio import RadioConfig
from .serve import (DEFAULT_BASE_PORT, DEFAULT_GCS_URL, DEFAULT_RADIO_BASE_PORT, add_run_arguments, check_gcs_url,
                    check_port_block, check_spin_wait, check_stagger, load_mission)
from .supervise import WRITING_MAX_S, output_progress, spawn, terminate, terminate_all
from .udp import parse_udp_url, pick_port_block, udp_port_free

HOST = "127.0.0.1"
TERM_TIMEOUT_S = 5.0  # SIGTERM -> SIGKILL
BRIDGE_STOP_TIMEOUT_S = 15.0  # a stopping bridge writes its files first: killed once it wrote nothing this long
POLL_S = 0.1
RESTART_DELAY_S = 1.0
MAX_RESTARTS = 10  # per companion and run; then the run stops as for `stop`
COMPANION_EXIT = ("stop", "continue", "restart")
KEY_FILE = "signing.key"


def add_up_arguments(p) -> None:
    add_run_arguments(p, "override a scenario key for the bridge and every companion (repeatable)",
                      "lockstep (default)")
    p.add_argument("--base-port", type=argtypes.port_number, default=DEFAULT_BASE_PORT,
                   help=f"FC links on base + i; a busy block moves up (default {DEFAULT_BASE_PORT})")
    p.add_argument("--radio-base-port", type=argtypes.port_number, default=DEFAULT_RADIO_BASE_PORT,
                   help=f"radio links on base + i; a busy block moves up (default {DEFAULT_RADIO_BASE_PORT})")
    p.add_argument("--gcs-url", default=DEFAULT_GCS_URL, help=f"ground-station node (default {DEFAULT_GCS_URL})")
    p.add_argument("--failsafe-timeout", type=argtypes.positive_number("wall seconds"), default=2.0,
                   help="passed to the bridge (default 2 s)")
    p.add_argument("--gcs-lockstep", action="store_true",
                   help="passed to the bridge: the ground station answers TIMESYNC at every tick the radio "
                        "delivers to it and the clock waits for it (lockstep only; docs/sitl.md, Determinism)")
    p.add_argument("--seed", type=argtypes.seed_number, help="passed to the bridge")
    p.add_argument("--spin-wait", type=float, metavar="S",
                   help="passed to the bridge and every companion: lockstep polling window before "
                        "sleeping, wall seconds (default: theirs, 0: always sleep; e.g. 0.002)")
    p.add_argument("--sched", choices=POLICIES,
                   help="Linux scheduling policy of every process the run starts: batch (SCHED_BATCH: a "
                        "woken process does not preempt the running one; default in lockstep, which it "
                        "runs faster) or normal (SCHED_OTHER; default with --realtime, where a companion "
                        "must run as soon as its state arrives). Elsewhere than Linux the processes keep "
                        "this one's and --sched is refused (docs/sitl.md, Scheduling)")
    p.add_argument("--companion-command", metavar="CMD",
                   help="command that starts a companion, before its --sysid ... flags "
                        "(default: the `companion` console script)")
    p.add_argument("--companion-exit", choices=COMPANION_EXIT, default="stop",
                   help="when a companion exits mid-run: stop everything (default), continue without "
                        "it (its vehicle flies the failsafe), or restart it (it rejoins)")
    sig = p.add_mutually_exclusive_group()
    sig.add_argument("--key", metavar="FILE", help="signing key file for every link (default: a fresh key "
                                                   f"in DIR/{KEY_FILE})")
    sig.add_argument("--passphrase", metavar="TEXT", help="signing key = SHA-256 of TEXT (MAVProxy convention)")
    sig.add_argument("--no-signing", action="store_true", help="run without MAVLink 2 signing")
    hil.add_up_serial_arguments(p)  # --serial, --baud, --fc-baud, --xbee (sim_bridge/hil.py, ptys.py)
    p.add_argument("--host", default=HOST, metavar="ADDR",
                   help="address of this host that the bridge binds its FC and radio sockets to and the "
                        f"companions send to (default {HOST}; --netns gives every part its own)")
    p.add_argument("--netns", action="store_true",
                   help="run the bridge + radio, each companion and the ground station in Linux network "
                        f"namespaces of their own, joined by veth links on {netns.SUBNET} (needs root; "
                        "docs/sitl.md, Separate hosts)")
    p.add_argument("--gcs-command", metavar="CMD",
                   help="start a ground station with the run (--netns: in the ground station's namespace); "
                        "{gcs_url} in CMD is replaced by the connection string it should open; its exit "
                        "is logged and the run goes on")


@dataclass
class ProcessSpec:
    """A process to start: ``argv`` plus what endpoints.json says about it."""

    role: str  # "bridge" or "companion"
    sysid: int | None
    argv: list[str]
    listens: list[str] = field(default_factory=list)
    sends_to: list[str] = field(default_factory=list)
    log: Path | None = None  # None: inherit the launcher's stdout/stderr
    pass_fds: tuple = ()  # descriptors the child inherits (--serial: the bridge's pty masters)
    netns: str | None = None  # the network namespace it runs in (argv starts `ip netns exec NAME`)
    address: str | None = None  # its address on the run's network

    @property
    def name(self) -> str:
        if self.role == "gcs":
            return "ground station"
        return self.role if self.sysid is None else f"{self.role} {self.sysid}"


@dataclass
class Child:
    spec: ProcessSpec
    proc: subprocess.Popen
    log_fh: IO | None = None
    started_wall: float = 0.0


def companion_command() -> list[str]:
    """The companion's console script next to this interpreter, or ``python -c`` into it."""
    script = Path(sys.executable).with_name("companion")
    if script.is_file() and os.access(script, os.X_OK):
        return [str(script)]
    return [sys.executable, "-c", "from companion.cli import entry; entry()"]


def gcs_urls(gcs_url: str, net: netns.NetnsRun | None) -> tuple[str, str]:
    """(the bridge's ``--gcs-url``, the connection string the ground station opens). Under
    ``--netns`` the host is the run's: the ground station's address for ``udpout`` (the
    bridge sends to it), the bridge's for ``udpin`` (the ground station sends to it)."""
    mode, host, port = parse_udp_url(gcs_url)
    if net is not None:
        host = netns.GCS_ADDRESS if mode == "out" else netns.BRIDGE_ADDRESS
    return f"udp{mode}:{host}:{port}", f"udp{'in' if mode == 'out' else 'out'}:{host}:{port}"


def build_specs(args, n: int, fc_base: int, radio_base: int, out: Path,
                key_path: Path | None = None, net: netns.NetnsRun | None = None) -> list[ProcessSpec]:
    """The bridge, the companions and (``--gcs-command``) the ground station, on ``args.host``
    or, with ``net``, each in its namespace at its address."""
    host = net.bridge.address if net is not None else getattr(args, "host", HOST)
    gcs_arg = args.gcs_url if args.gcs_url.lower() == "none" else gcs_urls(args.gcs_url, net)[0]
    common = ["--scenario", args.scenario]
    keys = ["--key", str(key_path)] if key_path is not None else []
    sets = [x for kv in args.set for x in ("--set", kv)]
    # the bridge takes the fleet size as --vehicles; a companion as a scenario override
    companion_sets = sets + (["--set", f"vehicles.count={n}"] if args.vehicles is not None else [])
    bridge = [sys.executable, "-m", "sim_bridge.cli", "serve", "--vehicles", str(n), *common, *sets,
              "--lockstep" if args.lockstep else "--realtime", "--out", str(out),
              "--base-port", str(fc_base), "--radio-base-port", str(radio_base),
              "--gcs-url", gcs_arg, "--failsafe-timeout", repr(args.failsafe_timeout), *keys]
    if host != HOST:  # serve's defaults are loopback
        bridge += ["--fc-url-template", f"udpin:{host}:{{port}}", "--radio-host", host]
    if args.duration is not None:
        bridge += ["--duration", repr(args.duration)]
    if getattr(args, "stagger_start", 0.0):
        bridge += ["--stagger-start", repr(args.stagger_start)]
    if args.seed is not None:
        bridge += ["--seed", str(args.seed)]
    if getattr(args, "gcs_lockstep", False):
        bridge += ["--gcs-lockstep"]
    if getattr(args, "cpu_latency", None) is not None:  # the bridge holds it for the whole host
        bridge += ["--cpu-latency", str(args.cpu_latency)]
    spin_wait = getattr(args, "spin_wait", None)
    spin = [] if spin_wait is None else ["--spin-wait", repr(spin_wait)]
    bridge += spin
    gcs_in = gcs_arg.lower() != "none" and gcs_arg.startswith("udpin:")
    cmd = shlex.split(args.companion_command) if args.companion_command else companion_command()
    specs = [ProcessSpec("bridge", None, bridge,
                         listens=[f"udpin:{host}:{fc_base + i}" for i in range(1, n + 1)]
                         + [f"udpin:{host}:{radio_base + i}" for i in range(1, n + 1)] + ([gcs_arg] if gcs_in else []),
                         sends_to=[] if gcs_arg.lower() == "none" or gcs_in else [gcs_arg],
                         netns=net.bridge.netns if net else None, address=host)]
    for i in range(1, n + 1):
        ap, radio = f"udpout:{host}:{fc_base + i}", f"udpout:{host}:{radio_base + i}"
        specs.append(ProcessSpec("companion", i, cmd + [
            "--sysid", str(i), "--autopilot", ap, "--radio", radio, *common, *companion_sets, *keys, *spin],
            listens=[], sends_to=[ap, radio], log=out / f"companion-{i}.log",
            netns=net.companions[i].netns if net else None, address=net.companions[i].address if net else host))
    gcs_command = getattr(args, "gcs_command", None)
    if gcs_command:
        url = gcs_urls(args.gcs_url, net)[1]
        specs.append(ProcessSpec("gcs", None, shlex.split(gcs_command.replace("{gcs_url}", url)),
                                 listens=[url] if url.startswith("udpin:") else [],
                                 sends_to=[url] if url.startswith("udpout:") else [], log=out / "gcs.log",
                                 netns=net.ground.netns if net and net.ground else None,
                                 address=net.ground.address if net and net.ground else host))
    if net is not None:
        for spec in specs:
            part = {"bridge": net.bridge, "gcs": net.ground}.get(spec.role) or net.companions[spec.sysid or 0]
            spec.argv = net.exec_prefix(part) + spec.argv
    return specs


class Launcher:
    """Starts processes, watches them, and always stops every one it started."""

    def __init__(self, log=None, companion_exit: str = "stop", on_restart=None, policy: str | None = None,
                 run_dir: Path | None = None):
        self.children: list[Child] = []
        self.run_dir = run_dir  # where the bridge writes its files as it stops (its stop waits while it does)
        self.policy = policy  # the children's scheduling policy (mavio.loop.set_policy; None: this one's)
        self.log = log or (lambda msg: print(f"sim-bridge up: {msg}", file=sys.stderr, flush=True))
        self.stop_signal: int | None = None
        self.companion_exit = companion_exit
        self.on_restart = on_restart  # called after a companion was restarted (endpoints.json)
        self.restarts: dict[str, int] = {}
        self.exits: list[tuple[str, int, int]] = []  # (name, pid, status) of companions that exited
        self.stopped_by: str | None = None  # why the launcher stopped the run (None: the bridge ended it)
        self._restart_at: dict[int, float] = {}  # id(child) -> monotonic time to restart it
        atexit.register(self.stop_all)

    def start(self, spec: ProcessSpec, append_log: bool = False) -> Child:
        fh = None
        if spec.log is not None:
            spec.log.parent.mkdir(parents=True, exist_ok=True)
            fh = open(spec.log, "ab" if append_log else "wb")
        proc = spawn(spec.argv, stdout=fh, stderr=subprocess.STDOUT if fh else None, pass_fds=spec.pass_fds,
                     policy=self.policy)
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
                self.stopped_by = f"{signal.Signals(self.stop_signal).name} to sim-bridge up"
                self._stop_bridge(bridge)
                return 128 + self.stop_signal
            rc = bridge.proc.poll()
            if rc is not None:
                if rc == 0:
                    return EXIT_OK
                self.log(f"the bridge (pid {bridge.proc.pid}) exited with status {rc}; stopping the companions")
                return EXIT_FAIL
            for c in list(self.children):
                if c is bridge or c.proc.poll() is None:
                    continue
                if c.spec.role == "gcs":
                    self._gcs_exited(c)
                elif self._companion_exited(c):
                    return EXIT_FAIL
            time.sleep(POLL_S)

    def _gcs_exited(self, c: Child) -> None:
        """A ground station that exits does not stop the fleet: logged once."""
        if (c.spec.name, c.proc.pid, c.proc.returncode) not in self.exits:
            self.exits.append((c.spec.name, c.proc.pid, c.proc.returncode))
            self.log(f"{c.spec.name} (pid {c.proc.pid}) exited with status {c.proc.returncode} after "
                     f"{time.monotonic() - c.started_wall:.1f} s; the run goes on" + _tail(c.spec.log, 4))

    def _companion_exited(self, c: Child) -> bool:
        """Handle a companion that exited; True if the run must stop."""
        if id(c) not in self._restart_at and (c.spec.name, c.proc.pid, c.proc.returncode) not in self.exits:
            self.exits.append((c.spec.name, c.proc.pid, c.proc.returncode))
            n = self.restarts.get(c.spec.name, 0)
            policy = self.companion_exit
            if policy == "restart" and n >= MAX_RESTARTS:
                self.log(f"{c.spec.name} exited {n + 1} times; stopping the rest")
                self.stopped_by = f"{c.spec.name} exited {n + 1} times (last status {c.proc.returncode})"
                return True
            what = {"stop": "stopping the rest", "continue": "going on without it (its vehicle flies the failsafe)",
                    "restart": f"restarting it in {RESTART_DELAY_S:g} s"}[policy]
            self.log(f"{c.spec.name} (pid {c.proc.pid}) exited with status {c.proc.returncode} "
                     f"after {time.monotonic() - c.started_wall:.1f} s; {what}"
                     + (_tail(c.spec.log) if policy == "stop" else ""))
            if policy == "stop":
                self.stopped_by = f"{c.spec.name} (pid {c.proc.pid}) exited with status {c.proc.returncode}"
                return True
            if policy == "restart":
                self._restart_at[id(c)] = time.monotonic() + RESTART_DELAY_S
            return False
        due = self._restart_at.get(id(c))
        if due is not None and time.monotonic() >= due:
            del self._restart_at[id(c)]
            if c.log_fh is not None:
                c.log_fh.close()
                c.log_fh = None
            self.children.remove(c)
            new = self.start(c.spec, append_log=True)
            self.restarts[c.spec.name] = self.restarts.get(c.spec.name, 0) + 1
            self.log(f"{c.spec.name} restarted (pid {new.proc.pid})")
            if self.on_restart is not None:
                self.on_restart()
        return False

    def _stop(self, child: Child, timeout_s: float = TERM_TIMEOUT_S) -> None:
        p = child.proc
        terminate(p, timeout_s, TERM_TIMEOUT_S, on_kill=lambda: self.log(
            f"{child.spec.name} (pid {p.pid}) ignored SIGTERM for {timeout_s:g} s; killing it"))
        self._close_log(child)

    def _stop_bridge(self, child: Child) -> None:
        """SIGTERM, then wait while the bridge writes its run files (``run_dir``): killed
        once nothing moved there for BRIDGE_STOP_TIMEOUT_S, or WRITING_MAX_S after the signal
        (a 20-vehicle hour's files take ~11 s); without a run directory, BRIDGE_STOP_TIMEOUT_S in all."""
        p, run_dir = child.proc, self.run_dir
        if run_dir is None:
            self._stop(child, BRIDGE_STOP_TIMEOUT_S)
            return
        start = time.monotonic()

        def killing() -> None:
            after = time.monotonic() - start
            why = (f"still running {after:.0f} s after SIGTERM" if after >= WRITING_MAX_S else
                   f"wrote nothing in {run_dir} for {BRIDGE_STOP_TIMEOUT_S:g} s ({after:.0f} s after SIGTERM)")
            self.log(f"{child.spec.name} (pid {p.pid}) {why}; killing it")

        terminate(p, BRIDGE_STOP_TIMEOUT_S, TERM_TIMEOUT_S, progress=lambda: output_progress(run_dir),
                  on_kill=killing)
        self._close_log(child)

    @staticmethod
    def _close_log(child: Child) -> None:
        if child.log_fh is not None:
            child.log_fh.close()
            child.log_fh = None

    def stop_all(self) -> None:
        """Stop every child still running: the bridge first (it writes its files), then the
        rest together (signalled at once, so the stop takes the slowest one's time)."""
        for c in [c for c in self.children if c.spec.role == "bridge"]:
            try:
                self._stop_bridge(c)
            except Exception as exc:  # noqa: BLE001 - keep stopping the others
                self.log(f"could not stop {c.spec.name} (pid {c.proc.pid}): {exc}")
        rest = [c for c in self.children if c.spec.role != "bridge"]
        names = {c.proc.pid: c.spec.name for c in rest}
        try:
            terminate_all([c.proc for c in rest], TERM_TIMEOUT_S, TERM_TIMEOUT_S, on_kill=lambda p: self.log(
                f"{names[p.pid]} (pid {p.pid}) ignored SIGTERM for {TERM_TIMEOUT_S:g} s; killing it"))
        except Exception as exc:  # noqa: BLE001 - close the logs anyway
            self.log(f"could not stop {', '.join(names.values())}: {exc}")
        for c in rest:
            if c.log_fh is not None:
                c.log_fh.close()
                c.log_fh = None


def _tail(path: Path | None, lines: int = 12) -> str:
    if path is None or not path.exists():
        return ""
    text = path.read_text(errors="replace").rstrip().splitlines()[-lines:]
    return f". Last lines of {path}:\n    " + "\n    ".join(text) if text else f" ({path} is empty)"


def _endpoint_record(c: Child, key_path: Path | None = None) -> dict:
    s = c.spec
    return {"role": s.role, "sysid": s.sysid, "pid": c.proc.pid, "argv": s.argv, "command": shlex.join(s.argv),
            "listens": s.listens, "sends_to": s.sends_to, "log": str(s.log) if s.log else None,
            "signing_key": str(key_path) if key_path is not None else None,
            "netns": s.netns, "address": s.address}


def _note_stop(out: Path, why: str, log, since: float) -> None:
    """Add why the launcher stopped the run to the bridge's summary.json (``sitl.stopped_by``:
    the bridge itself only saw a signal), rewritten whole through a temporary file; only a
    summary written since ``since`` (UNIX time: this run's, not a reused --out's older one)."""
    path = out / "summary.json"
    try:
        if path.stat().st_mtime < since:
            log(f"summary.json is an earlier run's (the bridge wrote none): not amended with the stop's cause "
                f"({why})")
            return
        summ = json.loads(path.read_text())
        summ.setdefault("sitl", {})["stopped_by"] = why
        tmp = path.with_name(path.name + ".part")
        tmp.write_text(dumps_summary(summ))
        tmp.replace(path)
    except (OSError, ValueError, AttributeError) as exc:  # no summary (the bridge died first), or not ours
        log(f"summary.json not amended with the stop's cause ({why}): {exc}")


def _write_endpoints(out: Path, children: list[Child], key_path: Path | None) -> None:
    records = [_endpoint_record(c, key_path) for c in children]
    tmp = out / "endpoints.json.part"
    tmp.write_text(json.dumps(records, indent=2))
    tmp.replace(out / "endpoints.json")


def run_key(args, out: Path) -> Path | None:
    """The key file every process of the run uses (see the module docstring), or None."""
    if args.no_signing:
        return None
    if args.key:
        load_key(args.key)  # a bad file is a usage error now, not a dead child later
        return Path(args.key).resolve()
    path = (out / KEY_FILE).resolve()
    if args.passphrase is not None:
        return write_key(path, key_from_passphrase(args.passphrase), force=True)
    return keygen(path, force=True)


def check_network_flags(args) -> None:
    """``--host``, ``--netns`` and ``--gcs-command`` against the rest (UsageError naming the flag)."""
    if args.gcs_command and args.gcs_url.lower() == "none":
        raise UsageError("--gcs-command needs a ground-station node (--gcs-url none has none)")
    if args.netns:
        if args.host != HOST:
            raise UsageError(f"--host {args.host}: --netns gives every part its own address on {netns.SUBNET}")
        if args.serial:
            raise UsageError("--netns puts every link on IP between namespaces, --serial on pseudo-terminals: "
                             "choose one")
        if args.gcs_url.lower() != "none":
            mode, host, _ = parse_udp_url(args.gcs_url)
            ours = netns.GCS_ADDRESS if mode == "out" else netns.BRIDGE_ADDRESS
            if host not in (HOST, ours):
                raise UsageError(f"--gcs-url {args.gcs_url}: with --netns the ground station is in the run's "
                                 f"namespace (udp{mode}:{ours}:PORT); give udp{mode}:{HOST}:PORT or that")
        netns.check_allowed()
        return
    host = args.host
    if host in ("0.0.0.0", "", "*"):
        raise UsageError(f"--host {host!r}: the companions need an address to send to; give one of this "
                         "host's addresses")
    if not udp_port_free(host, 0):
        raise UsageError(f"--host {host}: not an address of this host (cannot bind a UDP socket to it)")


def command_argv(flag: str, text: str) -> list[str]:
    """The argv of ``--companion-command`` / ``--gcs-command`` TEXT, its program checked to
    exist and be executable (UsageError naming it), so a bad one is refused before anything
    starts rather than as a failed start among running processes."""
    try:
        argv = shlex.split(text)
    except ValueError as exc:
        raise UsageError(f"{flag} {text!r}: {exc}") from None
    if not argv:
        raise UsageError(f"{flag} {text!r}: no command")
    prog = argv[0]
    if os.sep in prog:
        if os.path.isdir(prog):
            raise UsageError(f"{flag} {text!r}: {prog} is a directory, not a program")
        if not os.path.isfile(prog):
            raise UsageError(f"{flag} {text!r}: {prog} does not exist")
        if not os.access(prog, os.X_OK):
            raise UsageError(f"{flag} {text!r}: {prog} is not executable")
    elif shutil.which(prog) is None:
        raise UsageError(f"{flag} {text!r}: no program {prog!r} on PATH")
    return argv


def check_commands(args) -> None:
    """``--companion-command`` and ``--gcs-command``, when given (:func:`command_argv`)."""
    if args.companion_command:  # (empty: the default companion)
        command_argv("--companion-command", args.companion_command)
    if getattr(args, "gcs_command", None):
        command_argv("--gcs-command", args.gcs_command.replace("{gcs_url}", "udpin:127.0.0.1:1"))


def netns_banner(net: netns.NetnsRun) -> str:
    c1, cn = net.companions[1], net.companions[net.n]
    comps = c1.netns + (f" .. {cn.netns}" if net.n > 1 else "")
    addrs = c1.address + (f" .. {cn.address}" if net.n > 1 else "")
    gcs = f", ground station {net.ground.address} in {net.ground.netns}" if net.ground else ""
    return (f"network namespaces on {netns.SUBNET} (switch br0 in {net.hub}): bridge and radio "
            f"{net.bridge.address} in {net.bridge.netns}, companions {addrs} in {comps}{gcs}")


def gcs_hint(gcs_url: str, net: netns.NetnsRun | None, key_path: Path | None) -> str:
    """What ``up`` prints for the ground station: the MAVProxy and console command lines to
    paste, in the ground station's namespace under ``--netns``, the console's with the key."""
    where = f"ip netns exec {net.ground.netns} " if net is not None and net.ground is not None else ""
    key = f" --key {shlex.quote(str(key_path))}" if key_path is not None else ""
    return (f"connect MAVProxy with {where}mavproxy.py --master {gcs_url}"
            f" (not installed with this project: pip install MAVProxy), or the console with "
            f"{where}groundstation --connect {gcs_url}{key}")


def sched_policy(sched: str | None, lockstep: bool) -> str | None:
    """``--sched``: the children's scheduling policy, "batch" by default in lockstep and
    "normal" in real time; None (they keep this process's) where the platform has none, and
    a usage error if one was asked for there."""
    if not batch_policy_available():
        if sched is not None:
            raise UsageError(f"--sched {sched}: this platform has no SCHED_BATCH / SCHED_OTHER policies to "
                             "choose from (Linux only); leave --sched out")
        return None
    return sched if sched is not None else ("batch" if lockstep else "normal")


def check_policy(child: Child, policy: str | None, asked: bool, log) -> bool:
    """The run's first child, just started (``Popen`` returns once it has exec'd), got
    ``policy``? If not (a sandbox refused the call), a run error when ``--sched`` asked for
    it, else a log line; True when it did."""
    if policy is None:
        return True
    try:
        got = scheduling_policy(child.proc.pid)
    except OSError:  # it has exited already: the watch reports its exit
        got = "unknown"
    if got == policy:
        return True
    msg = f"the kernel refused the {policy} scheduling policy: {child.spec.name} runs under {got}"
    if asked:
        raise RunError(f"--sched {policy}: {msg}")
    log(f"{msg}; the run goes on")
    return False


def cmd_up(args) -> int:
    if args.vehicles is not None and args.vehicles < 1:
        raise UsageError(f"--vehicles {args.vehicles} must be at least 1")
    check_spin_wait(args.spin_wait)
    check_stagger(args.stagger_start, args.lockstep)
    if args.gcs_lockstep and not args.lockstep:
        raise UsageError("--gcs-lockstep needs --lockstep (a real-time run has no ticks to wait at)")
    if args.gcs_lockstep and args.gcs_url.lower() == "none":
        raise UsageError("--gcs-lockstep needs a ground station (--gcs-url)")
    policy = sched_policy(args.sched, args.lockstep)
    if args.cpu_latency is not None:  # refused before anything starts (the bridge holds it)
        why = CpuLatencyRequest.available()
        if why is not None:
            raise cpu_latency_refused(args.cpu_latency, why)
    sc, mission = load_mission(args.scenario, args.set, args.vehicles, args.duration, args.seed)
    RadioConfig.from_dict(sc.radio)
    if sc.sim.link == "ideal":  # what the bridge refuses, refused before it is started
        raise UsageError("sim.link='ideal' is the batch engine's perfect link; the SITL always flies "
                         "the radio (leave sim.link out, or set it to 'radio')")
    if args.gcs_url.lower() != "none":
        check_gcs_url(args.gcs_url)
    check_network_flags(args)
    n = mission.n
    check_port_block("--base-port", args.base_port, n)
    check_port_block("--radio-base-port", args.radio_base_port, n)
    hil.check_up_serial(args, sc.sim.control_rate_hz, signed=not args.no_signing)
    check_commands(args)
    if args.key:  # a bad key file is refused before the run directory is made
        load_key(args.key)
    offsets = range(1, n + 1)
    net = netns.NetnsRun(n, gcs=args.gcs_url.lower() != "none") if args.netns else None
    if net is not None:  # fresh namespaces: every port is free
        fc_base, radio_base = args.base_port, args.radio_base_port
    else:
        fc_base = pick_port_block(args.host, args.base_port, offsets)
        radio_base = pick_port_block(args.host, args.radio_base_port, offsets,
                                     avoid={fc_base + i for i in offsets})
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        key_path = run_key(args, out)  # a bad key file: SigningKeyError, a UsageError
    except OSError as exc:  # the run directory takes no key file
        raise UsageError(str(exc)) from exc
    launcher: Launcher = Launcher(companion_exit=args.companion_exit,
                                  on_restart=lambda: _write_endpoints(out, launcher.children, key_path),
                                  policy=policy, run_dir=out)
    old = {s: signal.signal(s, launcher.request_stop) for s in (signal.SIGINT, signal.SIGTERM)}
    pty_set = None
    try:
        if net is not None:
            netns.sweep_stale(launcher.log)
            atexit.register(net.delete)
            net.create()
            launcher.log(netns_banner(net))
        specs = build_specs(args, n, fc_base, radio_base, out, key_path, net)
        if args.serial:  # every companion link over a pseudo-terminal pair (sim_bridge/ptys.py)
            pty_set = ptys.open_ptys(n)
            ptys.apply_serial(specs, pty_set, args.baud, args.fc_baud)
            specs[0].argv += [x for kv in args.xbee for x in ("--xbee", kv)]
            launcher.log(hil.budget_note(n, hil.modem_config(args), sc.companion, signed=key_path is not None))
        # --serial: the launcher keeps its copies of the pty masters until the companions are
        # stopped, so the bridge's exit at the end of a run is not a hang-up ("link lost")
        # on every companion's ports (sim_bridge/ptys.py)
        started = time.time()  # (a summary.json older than this is a reused --out's)
        bridge = launcher.start(specs[0])
        policy_ok = check_policy(bridge, policy, args.sched is not None, launcher.log)
        for spec in specs[1:]:
            launcher.start(spec)
        _write_endpoints(out, launcher.children, key_path)
        if key_path is not None:
            launcher.log(f"MAVLink 2 signing on: key {key_path} (id {fingerprint(load_key(key_path))}); "
                         "a ground station needs it (endpoints.json: signing_key)")
        else:
            launcher.log("MAVLink 2 signing off (--no-signing)")
        if policy == "batch" and policy_ok:
            launcher.log("every process under SCHED_BATCH (no wake-up preemption; --sched normal turns it off)")
        if fc_base != args.base_port or radio_base != args.radio_base_port:
            launcher.log(f"default ports busy: FC links on {fc_base}+i, radio on {radio_base}+i")
        if args.gcs_url.lower() != "none":
            _, gcs_url = gcs_urls(args.gcs_url, net)
            _, host, port = parse_udp_url(gcs_url)
            hint = gcs_hint(gcs_url, net, key_path)
            print(f"sim-bridge up: {n} vehicles ({'lockstep' if args.lockstep else 'real time'}); ground station "
                  f"endpoint udp {host}:{port}: {hint}; processes in {out / 'endpoints.json'}"
                  + (f"; signing key {key_path}" if key_path is not None else "; signing off"), flush=True)
        rc = launcher.watch(bridge)
    finally:
        launcher.stop_all()
        if launcher.stopped_by is not None:
            _note_stop(out, launcher.stopped_by, launcher.log, started)
        if pty_set is not None:
            pty_set.close()
        if net is not None:
            for err in net.delete():
                launcher.log(f"error: {err}")
        for s, h in old.items():
            signal.signal(s, h)
    if rc == EXIT_OK:
        print(f"sim-bridge up: done; run directory {out}", flush=True)
    return rc
