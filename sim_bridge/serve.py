"""``sim-bridge serve`` and ``sim-bridge radio``: open the links, run the loops, write the run.

``serve`` plays every vehicle's flight controller (:class:`~sim_bridge.bridge.Bridge`) and,
unless ``--no-radio``, hosts the radio (:class:`~sim_bridge.hub.RadioHub` on simulated
time). ``radio`` runs the same hub alone on the wall clock, for a bench where the bridge,
the companions and the ground station run on different hosts.

Files written to ``--out``: ``trajectory.csv``, ``inputs.csv``, ``summary.json`` (the batch
writers, run 0 = this run, plus a ``sitl`` section), and ``radio.tlog``. ``trajectory.csv``
is also streamed during the run (flushed every second), so a killed bridge leaves it.

Signing (``--key FILE`` / ``--passphrase``): the FC links sign what they send and take
only signed frames (HIL_ACTUATOR_CONTROLS, HEARTBEAT); the hosted radio forwards every
frame as bytes and uses the key only to authenticate which address is a node's peer.
Exit status: 0 at the end of the duration, 2 for a bad flag/scenario/value
(:class:`~flightcore.errors.UsageError`), 1 for a run-time failure (a port in use, in
lockstep a companion that never said HEARTBEAT, diverged states:
:class:`~flightcore.errors.RunError`), 128 + signal number when stopped by SIGINT/SIGTERM
(after writing the files). The errors are mapped to statuses by :func:`mavio.cli.run_command`.
"""

from __future__ import annotations

import math
import select
import signal
import socket
import sys
import time
from pathlib import Path

from flightcore import scenario as scen
from flightcore.errors import EXIT_OK, RunError, UsageError
from mavio import argtypes
from mavio.loop import MAX_SPIN_S, cpu_latency_hint, hold_cpu_latency, scheduling_policy, spin_window_ok
from mavio.link import MAV_COMP_ID_AUTOPILOT1, LinkError, LinkInUseError, open_link
from mavio.signing import Signer, fingerprint, key_file_warning, resolve_key
from mavio.tlog import TlogWriter

from . import hil, output, verdict
from .bridge import Bridge, BridgeOptions, silence_reason
from .fleet import FleetSim
from .hub import GCS_NODE, RadioHub
from .radio import RadioConfig, RadioMedium
from .udp import EndpointAddressError, EndpointError, EndpointOpenError, open_udp, parse_udp_url

DEFAULT_FC_TEMPLATE = "udpin:127.0.0.1:{port}"
DEFAULT_BASE_PORT = 14600
DEFAULT_RADIO_BASE_PORT = 14700
DEFAULT_GCS_URL = "udpout:127.0.0.1:14550"


# ------------------------------------------------------------------ flags

def add_run_arguments(p, set_help: str, lockstep_help: str) -> None:
    """The flags ``serve`` and ``up`` share: the fleet, the scenario, the clock, the run directory."""
    p.add_argument("--vehicles", type=int, help="number of vehicles (default: the scenario's vehicles.count)")
    p.add_argument("--scenario", required=True, type=argtypes.scenario_ref,
                   help="built-in name (paper-cyclic, ...) or a .toml file")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", default=[], help=set_help)
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", dest="lockstep", action="store_true", default=True, help=lockstep_help)
    mode.add_argument("--realtime", dest="lockstep", action="store_false", help="tick by the wall clock")
    p.add_argument("--duration", type=float, help="simulated seconds (default: the scenario's)")
    p.add_argument("--out", default="runs/sitl", type=argtypes.output_dir, help="run directory (default runs/sitl)")
    p.add_argument("--stagger-start", type=float, default=0.0, metavar="S",
                   help="real time: vehicle i's flight controller boots (i-1) x S wall seconds after the run "
                        "starts: no state before, then its own time_boot_ms from 0, as vehicles powered on "
                        "one after another (default 0: all at once; docs/radio.md, Slot synchronisation)")
    p.add_argument("--cpu-latency", type=argtypes.cpu_latency_us, metavar="US",
                   help="hold a Linux PM QoS request that no CPU take longer than US microseconds to wake "
                        "(/dev/cpu_dma_latency, root only) for the whole run: 0 makes idle CPUs poll "
                        "instead of halting, so the processes woken every control period find them running "
                        "(default: no request; refused where it cannot be held; docs/sitl.md, CPU wake-up latency)")


def check_stagger(stagger_s: float, lockstep: bool) -> None:
    """``--stagger-start``: a finite number of seconds >= 0, and only in real time."""
    if not (math.isfinite(stagger_s) and stagger_s >= 0):
        raise UsageError(f"--stagger-start {stagger_s:g} must be a number of wall seconds >= 0")
    if stagger_s > 0 and lockstep:
        raise UsageError(f"--stagger-start {stagger_s:g} needs --realtime (a lockstep run starts every "
                         "flight controller at its first tick)")


def add_serve_arguments(p) -> None:
    add_run_arguments(p, "override a scenario key, e.g. radio.loss=0.3 (repeatable)",
                      "advance only when every live companion has answered (default)")
    p.add_argument("--fc-url-template", default=DEFAULT_FC_TEMPLATE,
                   help="flight-controller link of vehicle i; {port} = base port + i, {sysid} = i "
                        f"(default {DEFAULT_FC_TEMPLATE})")
    p.add_argument("--base-port", type=argtypes.port_number, default=DEFAULT_BASE_PORT,
                   help=f"vehicle i's FC link is on base + i (default {DEFAULT_BASE_PORT})")
    add_radio_socket_arguments(p)
    p.add_argument("--no-radio", action="store_true", help="do not host the radio (run `sim-bridge radio` instead)")
    p.add_argument("--failsafe-timeout", type=argtypes.positive_number("wall seconds"), default=2.0,
                   help="wall seconds of companion silence before its vehicle flies the failsafe (default 2)")
    p.add_argument("--startup-timeout", type=float, default=30.0,
                   help="wall seconds to wait for every companion's first HEARTBEAT and first answer (default 30)")
    p.add_argument("--seed", type=argtypes.seed_number, help="seed of the radio medium and noise (default: sim.seed)")
    p.add_argument("--spin-wait", type=float, default=BridgeOptions.spin_s, metavar="S",
                   help="lockstep: wall seconds to poll for the companions' answers before sleeping "
                        f"(default {BridgeOptions.spin_s:g}; 0: always sleep; docs/performance.md)")
    add_gcs_lockstep_argument(p)
    add_signing_arguments(p)
    hil.add_serial_arguments(p)  # --fc-link, --fc-baud, --radio-link, --baud, --xbee (sim_bridge/hil.py)


def check_spin_wait(spin_s: float | None) -> None:
    """``--spin-wait`` of ``serve`` and ``up`` (None: not given); UsageError naming it."""
    if spin_s is not None and not spin_window_ok(spin_s):
        raise UsageError(f"--spin-wait {spin_s:g} must be in [0, {MAX_SPIN_S:g}] wall seconds")


def add_gcs_lockstep_argument(p) -> None:
    p.add_argument("--gcs-lockstep", action="store_true",
                   help="lockstep: the ground station is part of the lockstep: after each tick's radio "
                        "deliveries to it the bridge sends it TIMESYNC (ts1 = simulated ns) and waits for "
                        "its answer, so what it sends goes on the air at that tick (for a ground station "
                        "that answers TIMESYNC: `groundstation experiment yaw`)")


def add_signing_arguments(p) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--key", metavar="FILE",
                   help="MAVLink 2 signing key file (32 raw bytes or 64 hex characters; "
                        "`python -m mavio.signing keygen FILE` makes one)")
    g.add_argument("--passphrase", metavar="TEXT", help="signing key = SHA-256 of TEXT (MAVProxy convention)")


def signing_key(args) -> bytes | None:
    """The key of ``--key`` / ``--passphrase``, None without either; SigningKeyError (a
    UsageError) if unusable."""
    return resolve_key(getattr(args, "key", None), getattr(args, "passphrase", None))


def add_radio_socket_arguments(p) -> None:
    p.add_argument("--radio-base-port", type=argtypes.port_number, default=DEFAULT_RADIO_BASE_PORT,
                   help=f"companion i's radio link is udpin on base + i (default {DEFAULT_RADIO_BASE_PORT})")
    p.add_argument("--radio-host", default="127.0.0.1", help="address the radio sockets bind (default 127.0.0.1)")
    p.add_argument("--gcs-url", default=DEFAULT_GCS_URL,
                   help=f"the ground-station node (sysid {GCS_NODE}): udpout:HOST:PORT or udpin:HOST:PORT, "
                        f"'none' for no ground station (default {DEFAULT_GCS_URL})")


def add_radio_arguments(p) -> None:
    p.add_argument("--nodes", required=True, help="comma-separated companion sysids, e.g. 1,2,3")
    p.add_argument("--scenario", type=argtypes.scenario_ref,
                   help="take the [radio] table of this scenario (default: radio defaults)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", default=[],
                   help="override a scenario key, e.g. radio.loss=0.3 (repeatable)")
    add_radio_socket_arguments(p)
    p.add_argument("--duration", type=float, help="wall seconds to run (default: until Ctrl-C)")
    p.add_argument("--out", type=argtypes.output_dir, help="directory for radio.tlog (default: no log)")
    p.add_argument("--seed", type=argtypes.seed_number, default=0, help="seed of the radio medium (default 0)")
    add_signing_arguments(p)
    hil.add_serial_arguments(p, fc=False)  # --radio-link, --baud, --xbee (sim_bridge/hil.py)


# ------------------------------------------------------------------ helpers

def load_mission(name: str, overrides: list[str], vehicles: int | None = None,
                 duration: float | None = None, seed: int | None = None):
    """Scenario + resolved Mission with the bridge's flags applied as overrides."""
    extra = []
    if vehicles is not None:
        extra.append(f"vehicles.count={vehicles}")
    if duration is not None:
        extra.append(f"duration={duration!r}")
    if seed is not None:
        extra.append(f"sim.seed={seed}")
    sc = load_scenario(name, list(overrides) + extra)
    sc.check_one_run("the SITL")
    return sc, sc.resolve()


def load_scenario(name: str | None, overrides: list[str]):
    """:func:`flightcore.scenario.load`, or the defaults with ``overrides`` when ``name`` is None."""
    if name is None:
        sc = scen.from_table(scen.apply_overrides({}, overrides))
        scen.refuse_ignored(sc, scen.own_keys("", overrides))
        return sc
    return scen.load_checked(name, overrides)


def fc_urls(template: str, base_port: int, n: int) -> dict[int, str]:
    """Vehicle sysid -> FC connection string from the template."""
    try:
        return {i: template.format(port=base_port + i, sysid=i) for i in range(1, n + 1)}
    except (KeyError, IndexError, ValueError) as exc:
        raise UsageError(f"--fc-url-template {template!r} may use only {{port}} and {{sysid}}: {exc}") from None


def radio_node_urls(nodes, host: str, base_port: int) -> dict[int, str]:
    return {i: f"udpin:{host}:{base_port + i}" for i in nodes}


def open_radio_hub(nodes, host: str, base_port: int, gcs_url: str | None, config: RadioConfig,
                   seed: int, tlog_path: Path | None, key: bytes | None = None, log=None,
                   serial_nodes=()) -> RadioHub:
    """Open one udpin socket per node on base_port + node, the ground-station socket, the
    tlog (truncated), and the medium; returns the hub (anchored at now). ``key``: signing
    key that authenticates the nodes' peers (frames are forwarded either way); ``log``
    takes one-line warnings (a tlog write error, also sent as STATUSTEXT by the radio).
    ``serial_nodes``: the nodes :func:`sim_bridge.hil.open_serial_radio` adds next (on the
    medium already, so a radio of serial nodes only, ``up --serial --gcs-url none``, has one)."""
    urls = radio_node_urls(nodes, host, base_port)
    if gcs_url:
        urls[GCS_NODE] = gcs_url
    endpoints = {}
    try:
        for node, url in urls.items():
            endpoints[node] = open_udp(url)
    except EndpointError:
        for ep in endpoints.values():
            ep.close()
        raise
    medium = RadioMedium(config, sorted(set(endpoints) | set(serial_nodes)), seed)
    tlog = None
    if tlog_path is not None:
        tlog_path.parent.mkdir(parents=True, exist_ok=True)
        tlog_path.unlink(missing_ok=True)
        tlog = TlogWriter(tlog_path)
    hub = RadioHub(medium, endpoints, tlog, time.time(), signer=Signer(key) if key is not None else None)
    if log is not None:
        hub.on_duplicate = lambda text: log(f"error: {text}")
    if tlog is not None:
        def tlog_failed(text: str) -> None:
            if log is not None:
                log(f"warning: {text}")
            hub.warn(f"radio.tlog: {(tlog.last_error or text).rsplit(': ', 1)[-1]}"[:50])
        tlog.on_error = tlog_failed
    return hub


def fc_banner(urls: dict[int, str], overridden: bool) -> str:
    """The FC links 1..n: first .. last from the template, each one when ``--fc-link`` replaced some."""
    n = max(urls)
    if not overridden:
        return f"FC links {urls[1]} .. {urls[n]}"
    return "FC links " + ", ".join(f"{i}={urls[i]}" for i in sorted(urls))


def radio_banner(n: int, host: str, base_port: int, serial_links: dict[int, str], baud: int) -> str:
    """Where the radio nodes 1..n are: the UDP ones by port, the serial ones by URL (only the
    links in use: under ``up --serial`` every node is serial and no UDP radio port is open)."""
    udp = [i for i in range(1, n + 1) if i not in serial_links]
    parts = []
    if udp == list(range(1, n + 1)):
        parts.append(f"radio udpin:{host}:{base_port + 1} .. {base_port + n}")
    elif udp:
        parts.append("radio " + ", ".join(f"{i}=udpin:{host}:{base_port + i}" for i in udp))
    if serial_links:
        parts.append(("radio " if not udp else "") + "XBee-emulated serial "
                     + ", ".join(f"{i}={serial_links[i]}" for i in sorted(serial_links)) + f" ({baud} baud)")
    return ", ".join(parts)


def _gcs(url: str) -> str | None:
    if url.lower() == "none":
        return None
    check_gcs_url(url)
    return url


def check_gcs_url(url: str) -> None:
    """``--gcs-url`` (not ``none``): well formed and its host resolves (EndpointAddressError
    naming it), so a bad one is refused before any link or process is opened."""
    _, host, port = parse_udp_url(url)
    try:
        socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
    except (socket.gaierror, UnicodeError) as exc:
        raise EndpointAddressError(f"--gcs-url {url}: host {host!r} does not resolve "
                                   f"({getattr(exc, 'strerror', None) or exc})") from None


def check_port_block(flag: str, base: int, n: int) -> None:
    """``--base-port`` / ``--radio-base-port``: vehicle i's port base + i must exist for 1..n."""
    if not (0 < base and base + n <= 65535):
        raise UsageError(f"{flag} {base} leaves no room for {n} vehicles' ports (base + 1 .. base + {n}) "
                         "below 65536")


class _Stopper:
    """SIGINT/SIGTERM handler: remembers the signal and tells the running loop."""

    def __init__(self):
        self.signum: int | None = None
        self.target = None

    def __call__(self, signum, frame):
        self.signum = signum
        if self.target is not None:
            self.target.request_stop(signum)

    def install(self) -> None:
        signal.signal(signal.SIGINT, self)
        signal.signal(signal.SIGTERM, self)


def _note(cmd: str):
    def log(msg: str) -> None:
        print(f"sim-bridge {cmd}: {msg}", file=sys.stderr, flush=True)
    return log


# ------------------------------------------------------------------ serve

def cmd_serve(args) -> int:
    stopper = _Stopper()
    stopper.install()
    if args.vehicles is not None and args.vehicles < 1:
        raise UsageError(f"--vehicles {args.vehicles} must be at least 1")
    for flag, v in (("--failsafe-timeout", args.failsafe_timeout), ("--startup-timeout", args.startup_timeout)):
        if not (v > 0 and math.isfinite(v)):
            raise UsageError(f"{flag} {v:g} must be a positive number of wall seconds")
    check_spin_wait(args.spin_wait)
    sc, mission = load_mission(args.scenario, args.set, args.vehicles, args.duration, args.seed)
    seed = sc.sim.seed
    if args.gcs_lockstep and not args.lockstep:
        raise UsageError("--gcs-lockstep needs --lockstep (a real-time run has no ticks to wait at)")
    check_stagger(args.stagger_start, args.lockstep)
    if args.gcs_lockstep and (args.no_radio or args.gcs_url.lower() == "none"):
        raise UsageError("--gcs-lockstep needs the hosted radio and a ground station (--gcs-url)")
    opts = BridgeOptions(lockstep=args.lockstep, duration_s=sc.duration,
                         failsafe_timeout_s=args.failsafe_timeout, startup_timeout_s=args.startup_timeout,
                         spin_s=args.spin_wait, gcs_lockstep=args.gcs_lockstep,
                         stagger_start_s=args.stagger_start)
    radio_cfg = None if args.no_radio else RadioConfig.from_dict(sc.radio)
    if sc.sim.link == "ideal":
        raise UsageError("sim.link='ideal' is the batch engine's perfect link; the SITL always flies "
                         "the radio (leave sim.link out, or set it to 'radio')")
    silencing = [f.kind for f in sc.faults if f.kind != "motor-off"]
    if args.no_radio and silencing:
        raise UsageError(f"faults of kind {silencing[0]} need the bridge's radio to silence the vehicle; "
                         "--no-radio leaves the radio outside the bridge")
    fleet = FleetSim(mission, seed)
    period_ms = fleet.tick_s * 1000.0
    if args.lockstep and abs(period_ms - round(period_ms)) > 1e-6:
        raise UsageError(f"sim.control_rate_hz={sc.sim.control_rate_hz} gives a control period of "
                         f"{period_ms:g} ms; lockstep stamps states in whole milliseconds "
                         "(time_boot_ms), so use a rate like 50, 100, 200 or 250 Hz")
    urls = fc_urls(args.fc_url_template, args.base_port, mission.n)
    urls.update(hil.link_flags(args.fc_link, mission.n, "--fc-link"))
    radio_links = hil.radio_link_flags(args.radio_link, mission.n)
    hil.check_serial_flags(args, radio_links, urls)
    xbee_cfg = hil.modem_config(args)
    gcs_url = None if args.no_radio else _gcs(args.gcs_url)
    check_port_block("--base-port", args.base_port, mission.n)
    check_port_block("--radio-base-port", args.radio_base_port, mission.n)
    key = signing_key(args)
    hil.check_fc_baud(urls, args.fc_baud, sc.sim.control_rate_hz, signed=key is not None)
    log = _note("serve")
    warning = key_file_warning(getattr(args, "key", None))
    if warning:  # a key copied to this machine without its mode (as the companion warns)
        log(f"warning: {warning}")
    out = Path(args.out)
    links, hub, stream = {}, None, None
    qos = None
    try:
        qos = hold_cpu_latency(args.cpu_latency, lambda us, path: log(
            f"holding a CPU wake-up latency request of {us} us for the run ({path})"))
        for i, url in urls.items():
            try:
                links[i] = open_link(url, i, MAV_COMP_ID_AUTOPILOT1, baud=args.fc_baud, whole_datagrams=True,
                                     signer=Signer(key, unsigned_ok=()) if key is not None else None)
            except LinkInUseError as exc:
                raise EndpointOpenError(f"FC link of vehicle {i}: {exc}; another bridge? pick another "
                                        "--base-port") from None
            except LinkError as exc:  # LinkAddressError (usage) or LinkOpenError (run): which vehicle's
                raise type(exc)(f"FC link of vehicle {i}: {exc}") from None
            # real-time deadlines: the kernel's arrival times (lockstep has none to score)
            stamped = not args.lockstep and links[i].enable_rx_timestamps()
            if not stamped and not args.lockstep and i == 1:
                log("note: no kernel receive times on the FC links; real-time deadlines include "
                    "the bridge's own reading delay")
        if radio_cfg is not None:
            hub = open_radio_hub([i for i in range(1, mission.n + 1) if i not in radio_links],
                                 args.radio_host, args.radio_base_port,
                                 gcs_url, radio_cfg, seed, out / "radio.tlog", key=key, log=log,
                                 serial_nodes=radio_links)
            if radio_links:  # serial radio nodes behind emulated XBee modems
                hub = hil.open_serial_radio(hub, radio_links, xbee_cfg, seed)
        # the links are open first, so a companion's first HEARTBEAT (it may be up before this
        # check ends) is kept, not lost to a closed port until its next one a second later
        check = verdict.simulated_check(mission)  # warns, never refuses (sim_bridge/verdict.py)
        print(f"sim-bridge serve: topology: {mission.stability.reason}\nsim-bridge serve: {check.text}", flush=True)
        if check.warning:
            log(f"warning: {check.warning}")
        fleet.warm_up()
        bridge = Bridge(fleet, links, hub, opts, log=log)
        stream = bridge.sample_sink = output.TrajectoryStream(out / "trajectory.csv",
                                                              on_error=lambda text: log(f"warning: {text}"))
        stopper.target = bridge
        if stopper.signum is not None:
            bridge.request_stop(stopper.signum)
        mode = "lockstep" if opts.lockstep else "real time"
        print(f"sim-bridge serve: {sc.name}, {mission.n} vehicles, {mode}, {sc.duration:g} s; "
              f"{fc_banner(urls, bool(args.fc_link))}"
              + (f"; {radio_banner(mission.n, args.radio_host, args.radio_base_port, radio_links, args.baud)}"
                 + (f", ground station {gcs_url}" if gcs_url else ", no ground station") if hub else "; no radio")
              + (f"; signing on (key {fingerprint(key)})" if key is not None else "; signing off"),
              flush=True)
        # both clocks start once every companion is there (real time: no vehicle flies its
        # first second on the failsafe because its companion was still loading)
        missing = bridge.wait_for_companions()
        if missing and bridge.stop_signal is None:
            where = (f"no HEARTBEAT from companion(s) {', '.join(map(str, missing))} within "
                     f"{opts.startup_timeout_s:g} s on {', '.join(urls[i] for i in missing)} "
                     f"({'; '.join(silence_reason(bridge.fc[i]) for i in missing)})")
            if opts.lockstep:
                raise RunError(f"{where}; is `companion --sysid N --autopilot udpout:HOST:PORT` running?")
            log(f"{where}; starting the clock anyway: those vehicles fly the failsafe until they answer")
        reason = bridge.run() if bridge.stop_signal is None else "signal"
        bridge.announce_end()  # the companions take what follows for the end, not a lost autopilot
        stream.close()
        try:
            summ = _write_outputs(out, fleet, bridge, hub, mode, reason, check,
                                  None if qos is None else qos.max_us)
        except OSError as exc:
            raise RunError(f"could not write the run files to {out}: {exc.strerror or exc} "
                           f"(trajectory.csv as streamed during the run is kept)") from exc
        _print_summary(sc, mission, bridge, summ, mode, out)
        hint = cpu_latency_hint(args.lockstep, None if qos is None else qos.max_us)
        if hint is not None and reason == "duration":
            print(f"  {hint}", flush=True)
        if reason == "signal":
            return 128 + (bridge.stop_signal or signal.SIGTERM)
        if not summ["finite"]:
            raise RunError("the simulation diverged (non-finite states)")
        return EXIT_OK
    finally:
        if stream is not None:
            stream.close()
        for link in links.values():
            link.close()
        if hub is not None:
            hub.close()
        if qos is not None:
            qos.close()


def _write_outputs(out: Path, fleet, bridge, hub, mode: str, reason: str, check=None,
                   cpu_latency_us: int | None = None) -> dict:
    extra = {"sitl": {"mode": mode, "stop": reason, "ticks": fleet.tick, "wall_s": bridge.wall_s,
                      "bridge_cpu_s": bridge.cpu_s, "scheduling": scheduling_policy(),
                      "cpu_latency_us": cpu_latency_us,
                      "sim_speed": bridge.sim_speed if math.isfinite(bridge.sim_speed) else None,
                      "failsafe_timeout_s": bridge.opt.failsafe_timeout_s, "schedule_slips": bridge.slips,
                      "schedule_late_ticks": bridge.late_ticks, "schedule_max_late_s": bridge.max_late_s,
                      "gcs_lockstep": bridge.opt.gcs_lockstep, "gcs_left_lockstep_at_s": bridge.gcs_left_at,
                      "vehicles": bridge.report(), "radio": hub.stats() if hub else None,
                      "serial": hil.serial_report({i: v.link for i, v in bridge.fc.items()}, hub, fleet.t_s)}}
    if check is not None:
        extra["simulated_check"] = check.as_dict()
    return output.write_run(out, fleet.result(bridge.inputs, bridge.wall_s), extra)


def _print_summary(sc, mission, bridge, summ, mode, out) -> None:
    print(f"{sc.name}: {mission.n} vehicles, {bridge.fleet.t_s:.1f} s simulated in {bridge.wall_s:.2f} s "
          f"({mode}, {bridge.sim_speed:.2f} x real time)")
    for c in summ["checkpoints"]:
        print(f"  t={c['t']:7.2f} s  CM=({c['cm'][0]:.3f}, {c['cm'][1]:.3f}) m  CM error {c['cm_error_m']:.4f} m  "
              f"distance error {c['distance_error_m']:.4f} m")
    for i, v in summ["sitl"]["vehicles"].items():
        if v["events"] or v["failsafe_ticks"]:
            print(f"  vehicle {i}: {v['failsafe_ticks']} failsafe ticks, events {v['events']}")
    print(f"  wrote {out}/trajectory.csv, inputs.csv, summary.json" + (", radio.tlog" if bridge.hub else ""),
          flush=True)


# ------------------------------------------------------------------ radio

def parse_nodes(text: str) -> list[int]:
    try:
        nodes = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise UsageError(f"--nodes {text!r} must be comma-separated sysids like 1,2,3") from None
    if not nodes or len(set(nodes)) != len(nodes) or not all(1 <= n <= 250 for n in nodes):
        raise UsageError(f"--nodes {text!r} must list distinct sysids in 1..250")
    return nodes


def cmd_radio(args) -> int:
    stopper = _Stopper()
    stopper.install()
    nodes = parse_nodes(args.nodes)
    sc = load_scenario(args.scenario, args.set)
    cfg = RadioConfig.from_dict(sc.radio)
    gcs_url = _gcs(args.gcs_url)
    if args.duration is not None and not args.duration > 0:
        raise UsageError(f"--duration {args.duration} must be positive")
    key = signing_key(args)
    radio_links = hil.radio_links_for_nodes(args.radio_link, nodes)
    hil.check_serial_flags(args, radio_links)
    xbee_cfg = hil.modem_config(args)
    hub = open_radio_hub([n for n in nodes if n not in radio_links], args.radio_host, args.radio_base_port,
                         gcs_url, cfg, args.seed, Path(args.out) / "radio.tlog" if args.out else None, key=key,
                         log=_note("radio"), serial_nodes=radio_links)
    if radio_links:  # serial nodes behind emulated XBee modems, on the wall clock
        try:
            hub = hil.open_serial_radio(hub, radio_links, xbee_cfg, args.seed)
        except EndpointError:
            hub.close()
            raise
    where = {n: radio_links.get(n, f"udpin:{args.radio_host}:{args.radio_base_port + n}") for n in nodes}
    print(f"sim-bridge radio: nodes {', '.join(f'{n}@{where[n]}' for n in nodes)}"
          + (f"; ground station {gcs_url}" if gcs_url else "; no ground station"), flush=True)
    try:
        run_hub_realtime(hub, args.duration, lambda: stopper.signum is not None)
        st = hub.stats()
        print(f"sim-bridge radio: {st['frames_on_air']} frames on the air, {st['deliveries']} delivered, "
              f"{st['frames_refused']} refused", flush=True)
    finally:
        hub.close()
    return 128 + stopper.signum if stopper.signum is not None else EXIT_OK


def run_hub_realtime(hub: RadioHub, duration_s: float | None, stopped, tick_s: float = 0.002,
                     clock=time.monotonic) -> None:
    """Drive ``hub`` by the wall clock: times are seconds since the call; the anchor is now."""
    t0 = clock()
    hub.time_anchor_s = time.time()
    fds = hub.fds()
    while not stopped():
        t = clock() - t0
        if duration_s is not None and t >= duration_s:
            break
        select.select(fds, [], [], tick_s)
        t = max(clock() - t0, hub.medium.now_s)
        hub.read()
        hub.submit(t)
        hub.deliver(t)
        hub.maybe_flush()
