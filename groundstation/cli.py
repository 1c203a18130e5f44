"""``groundstation``: the Textual ground station for the formation (docs/groundstation.md).

    groundstation [--connect URL]                  attach to a running system (udpin:127.0.0.1:14550)
    groundstation --sitl N [--scenario S]          start sim-bridge up with N vehicles, attach, stop it on exit
    groundstation replay FILE.tlog [--speed X]     drive the console from a log
    groundstation experiment yaw [--duration D]    the paper's Fig. 13 experiment, headless
    groundstation keygen FILE                      a fresh MAVLink 2 signing key

Exit status: 0 on success, 2 for a bad flag or value (the message names it), 1 when a run
fails at run time (one line each: flightcore/errors.py); an internal error exits 1 with its
traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import signal
import sys
import threading
import time
from pathlib import Path

from flightcore.errors import EXIT_OK, UsageError
from mavio.argtypes import checked, output_dir, output_file, positive_number, scenario_ref
from mavio.cli import Parser, run_command

from .replay_speed import MAX_SPEED, MIN_SPEED

DEFAULT_CONNECT = "udpin:127.0.0.1:14550"
DEFAULT_SCENARIO = "paper-cyclic"
INTERACTIVE_SITL_DURATION_S = 86_400.0  # an interactive SITL runs until the console quits
QUIT_GRACE_S = 10.0  # after SIGTERM / SIGHUP, a console still not out of Textual is ended (_run_app)


_positive = positive_number
_replay_speed = checked(float, lambda v: MIN_SPEED <= v <= MAX_SPEED, "{text!r} is not a speed factor",
                        f"{{text!r}} must be in 1/{1 / MIN_SPEED:g} .. {MAX_SPEED:g} (x real time)")
_vehicles = checked(int, lambda v: 1 <= v <= 250, "{text!r} is not a whole number of vehicles",
                    "{v} vehicles: must be in 1..250")


def _timestamp() -> str:
    return time.strftime("%Y%m%d-%H%M%S")


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog="groundstation", description=__doc__.splitlines()[0],
                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog="\n".join(__doc__.splitlines()[2:8]))
    where = ap.add_mutually_exclusive_group()
    where.add_argument("--connect", metavar="URL",
                       help=f"pymavlink connection string to listen on (default {DEFAULT_CONNECT})")
    where.add_argument("--sitl", type=_vehicles, metavar="N", help="start `sim-bridge up` with N vehicles and attach")
    ap.add_argument("--scenario", metavar="NAME|FILE", type=scenario_ref,
                    help=f"scenario of the fleet (verdicts, leader; --sitl runs it) (default {DEFAULT_SCENARIO}; "
                         "replay: the run directory's, see replay --help)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a scenario key (repeatable; passed to the SITL stack too)")
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", dest="lockstep", action="store_true", default=False, help="--sitl in lockstep")
    mode.add_argument("--realtime", dest="lockstep", action="store_false", help="--sitl in real time (default)")
    ap.add_argument("--duration", type=_positive("seconds"), metavar="S",
                    help="--sitl: simulated seconds (default: until quit)")
    ap.add_argument("--out", metavar="DIR", type=output_dir,
                    help="--sitl: run directory (default runs/gcs-<time>-sitl)")
    ap.add_argument("--tlog", metavar="PATH", type=output_file,
                    help="record everything to PATH (default runs/gcs-<time>.tlog)")
    sig = ap.add_mutually_exclusive_group()
    sig.add_argument("--key", metavar="FILE", help="MAVLink 2 signing key file (32 bytes or 64 hex); "
                                                   "--sitl default: a fresh key in the run directory")
    sig.add_argument("--passphrase", metavar="TEXT", help="signing key = SHA-256 of TEXT (MAVProxy convention)")
    sig.add_argument("--no-signing", action="store_true", help="--sitl: run the stack without signing")
    ap.add_argument("--stale", type=_positive("seconds"), default=2.0, metavar="S",
                    help="age at which a vehicle turns red (2)")
    ap.add_argument("--sim-command", metavar="CMD", help=argparse.SUPPRESS)  # tests: a fake `sim-bridge up`
    ap.add_argument("--headless", action="store_true", help=argparse.SUPPRESS)  # tests: no terminal
    ap.add_argument("--exit-after", type=_positive("seconds"), help=argparse.SUPPRESS)  # tests: quit after S
    sub = ap.add_subparsers(dest="command", parser_class=Parser, metavar="{replay,experiment,keygen}")

    r = sub.add_parser("replay", help="drive the console from a tlog (space pause, left/right seek, +/- speed)")
    r.add_argument("file", metavar="FILE.tlog")
    r.add_argument("--speed", type=_replay_speed, default=1.0, metavar="X", help="replay speed factor (1)")
    r.add_argument("--exit-at-end", action="store_true", help="quit (status 0) when the log ends")
    r.add_argument("--scenario", dest="replay_scenario", metavar="NAME|FILE", type=scenario_ref,
                   help="scenario of the logged fleet (default: the one the run was flown with when the tlog "
                        "is in a run directory: DIR/endpoints.json, DIR/sitl/endpoints.json, or "
                        "NAME-sitl/endpoints.json beside NAME.tlog; "
                        f"else {DEFAULT_SCENARIO})")
    r.add_argument("--headless", dest="replay_headless", action="store_true", help=argparse.SUPPRESS)

    e = sub.add_parser("experiment", help="headless experiments (yaw: the paper's Fig. 13)")
    e.add_argument("name", choices=["yaw"], help="which experiment")
    e.add_argument("--duration", dest="exp_duration", type=_positive("seconds"), default=100.0, metavar="S",
                   help="simulated seconds (100)")
    e.add_argument("--profile", default="steps", metavar="steps|FILE",
                   help="leader heading profile: 'steps' (+-0.5 rad held 20 s) or a CSV t,yaw_ref")
    e.add_argument("--from-tlog", metavar="FILE", help="replay the heading commands a GCS sent in FILE")
    e.add_argument("--out", dest="exp_out", metavar="DIR", type=output_dir,
                   help="output directory (default runs/yaw-<time>)")
    e.add_argument("--no-signing", dest="exp_no_signing", action="store_true",
                   help="run the stack without MAVLink 2 signing (default: a fresh key for the run)")
    e.add_argument("--sim-command", dest="exp_sim_command", metavar="CMD", help=argparse.SUPPRESS)

    k = sub.add_parser("keygen", help="write a fresh MAVLink 2 signing key (64 hex characters, mode 0600)")
    k.add_argument("file", metavar="FILE", type=output_file)
    k.add_argument("--force", action="store_true", help="replace an existing file")
    return ap


# ---------------------------------------------------------------------- checks

def _check_scenario(name: str, sets: list[str], vehicles: int | None = None):
    from flightcore import scenario as scen
    from flightcore.errors import FormationError

    try:
        over = list(sets) + ([f"vehicles.count={vehicles}"] if vehicles else [])
        return scen.load(name, over).resolve()
    except FormationError as exc:  # named after the flag that chose the scenario
        raise UsageError(f"--scenario {name}: {exc}") from None


def _tlog_path(args, stamp: str | None = None) -> Path:
    """``--tlog``, else ``runs/gcs-<stamp>.tlog`` (beside ``--sitl``'s ``runs/gcs-<stamp>-sitl``)."""
    return Path(args.tlog) if args.tlog else Path("runs") / f"gcs-{stamp or _timestamp()}.tlog"


# ---------------------------------------------------------------------- commands

def _run_app(app, headless: bool, exit_after: float | None, on_stuck=None) -> int:
    """Run ``app``; SIGTERM / SIGHUP quit it like ``q`` so every finally runs. If ``app.run``
    has not returned ``QUIT_GRACE_S`` after the signal, ``on_stuck(128 + signum)`` is called
    on a timer thread to end the process: when the terminal hangs up, Textual's output thread
    dies on the failed write (EIO) and its shutdown then waits for it forever."""
    stuck: list[threading.Timer] = []

    def _quit(signum, frame):
        app.call_later(app.exit, 128 + signum)
        if on_stuck is not None and not stuck:
            stuck.append(threading.Timer(QUIT_GRACE_S, on_stuck, (128 + signum,)))
            stuck[0].daemon = True
            stuck[0].start()

    old = {s: signal.signal(s, _quit) for s in (signal.SIGTERM, signal.SIGHUP)}
    try:
        if exit_after:
            app.call_after_refresh(lambda: app.set_timer(exit_after, lambda: app.exit(0)))
        app.run(headless=headless)
    finally:
        for t in stuck:
            t.cancel()
        for s, h in old.items():
            signal.signal(s, h)
    rc = app.return_code
    return EXIT_OK if rc is None else rc


def _key(args) -> bytes | None:
    from mavio.signing import resolve_key

    return resolve_key(args.key, args.passphrase)  # SigningKeyError: a UsageError


def _key_warnings(args) -> tuple[str, ...]:
    """A ``--key`` file other users may read (as the bridge and the companions warn of it)."""
    from mavio.signing import key_file_warning

    warning = key_file_warning(getattr(args, "key", None))
    return (warning,) if warning else ()


def _write_key(path: Path, key: bytes) -> Path:
    from mavio.signing import write_key

    path.parent.mkdir(parents=True, exist_ok=True)
    return write_key(path, key, force=True)


def run_dir_scenario(tlog: Path) -> tuple[str, list[str], Path] | None:
    """(scenario, overrides, endpoints.json) of the run a tlog was recorded in: ``radio.tlog``
    of a SITL run sits beside its ``endpoints.json``, ``experiment.tlog`` of the yaw
    experiment beside ``sitl/endpoints.json``, the console's own ``gcs-<time>.tlog`` beside
    its ``--sitl`` run directory ``gcs-<time>-sitl``. The bridge's command line there names the
    scenario, its ``--set`` overrides and ``--vehicles``. None if there is no run directory."""
    for ep in (tlog.parent / "endpoints.json", tlog.parent / "sitl" / "endpoints.json",
               tlog.with_name(f"{tlog.stem}-sitl") / "endpoints.json"):
        try:
            records = json.loads(ep.read_text())
            argv = next(r["argv"] for r in records if r.get("role") == "bridge")
        except (OSError, json.JSONDecodeError, KeyError, TypeError, StopIteration):
            continue
        scenario, sets = None, []
        for flag, value in zip(argv, argv[1:]):
            if flag == "--scenario":
                scenario = value
            elif flag == "--set":
                sets.append(value)
            elif flag == "--vehicles":
                sets.append(f"vehicles.count={value}")
        if scenario is not None:
            return scenario, sets, ep
    return None


def cmd_console(args) -> int:
    from mavio.link import GCS_SYSID, LinkError, open_link

    from .app import make_app
    from .sitl import SitlStack, pick_udp_port
    from .widgets.status_bar import SITL_NOTHING_HEARD_S
    from .source import GCS_COMPID, LinkSource, sign_link

    stack = None
    args.scenario = args.scenario or DEFAULT_SCENARIO
    _check_scenario(args.scenario, args.set, args.sitl)
    if args.no_signing and not args.sitl:
        raise UsageError("--no-signing applies to --sitl only (without --key the console does not sign)")
    given = [f for f, on in (("--lockstep", args.lockstep), ("--duration", args.duration is not None),
                             ("--out", args.out is not None)) if on]
    if given and not args.sitl:  # they set up the stack --sitl starts: without it they would be ignored
        raise UsageError(f"{given[0]} applies to --sitl only")
    key = _key(args)
    url = args.connect or DEFAULT_CONNECT
    stamp = _timestamp()  # one for the tlog and the run directory: replay finds one from the other
    try:
        if args.sitl:
            port = pick_udp_port()  # never 14550: other stacks on this host may send there
            out = Path(args.out) if args.out else Path("runs") / f"gcs-{stamp}-sitl"
            key_path = Path(args.key).resolve() if args.key else (
                _write_key(out / "signing.key", key) if key is not None else None)
            stack = SitlStack(args.sitl, args.scenario, out, port, lockstep=args.lockstep,
                              duration_s=args.duration or INTERACTIVE_SITL_DURATION_S, sets=tuple(args.set),
                              command=shlex.split(args.sim_command) if args.sim_command else None,
                              signing=not args.no_signing, key_path=key_path)
            url = stack.gcs_url
            key = stack.key()
        try:
            link = open_link(url, GCS_SYSID, GCS_COMPID, whole_datagrams=url.startswith("udp"))
        except LinkError as exc:  # LinkAddressError (usage) or LinkOpenError (run), named by the flag
            raise type(exc)(f"--connect: {exc}") from None
        sign_link(link, key)
        if stack is not None:
            stack.start()
        tlog = _tlog_path(args, stamp)
        warnings = _key_warnings(args)
        for text in warnings:  # (also after the screen is gone: the terminal keeps it)
            print(f"groundstation: warning: {text}", file=sys.stderr)
        # --sitl: the stack is the console's own and takes a few seconds to start (longer on a
        # slow host): its silence is said later, pointing at its logs, not at an address
        quiet = None if stack is None else (SITL_NOTHING_HEARD_S, f"the SITL stack sends nothing: see its logs "
                                                                  f"in {stack.out}")
        app = make_app(LinkSource(link), scenario=args.scenario, overrides=tuple(args.set),
                       vehicles=args.sitl or None, tlog_path=tlog, stale_s=args.stale, warnings=warnings,
                       nothing_heard=quiet)

        def stuck(status: int) -> None:  # the terminal is gone: stop the stack and end here
            try:
                app.link.close()  # the tlog's last second too (it is flushed once a second)
            except Exception:  # noqa: BLE001 - ending matters more
                pass
            try:
                if stack is not None:
                    stack.stop()
            finally:
                os._exit(status)

        rc = _run_app(app, args.headless, args.exit_after, on_stuck=stuck)
        _say(f"groundstation: {app.model.messages} messages from {len(app.model.vehicles)} vehicles; "
             f"tlog {tlog} ({app.link.sent} frames sent)")
        return rc
    finally:
        if stack is not None:
            src = stack.stop()
            _say(f"groundstation: SITL stack stopped (status {src}); its files are in {stack.out}")


def _say(text: str) -> None:
    """A closing line on stdout; a terminal that has gone (SIGHUP, EIO) does not turn the
    end of a run that went well into a traceback."""
    try:
        print(text, flush=True)
    except OSError:
        pass


def cmd_replay(args) -> int:
    from .app import make_app
    from .source import ReplaySource

    path = Path(args.file)
    if path.is_dir():
        raise UsageError(f"replay: {str(path)!r} is a directory, not a tlog")
    if not path.is_file():
        raise UsageError(f"replay: {str(path)!r} does not exist")
    scenario, sets = args.replay_scenario or args.scenario, list(args.set)
    if scenario is None:
        found = run_dir_scenario(path)
        if found is not None:
            scenario, run_sets, where = found
            sets = run_sets + sets
            print(f"groundstation replay: scenario {scenario} {' '.join('--set ' + kv for kv in run_sets)} "
                  f"(from {where})".replace("  ", " "), flush=True)
        else:
            scenario = DEFAULT_SCENARIO
    _check_scenario(scenario, sets)
    try:
        src = ReplaySource(path, speed=args.speed)
    except UsageError as exc:  # a tlog without records
        raise UsageError(f"replay: {exc}") from None
    app = make_app(src, scenario=scenario, overrides=tuple(sets), exit_at_end=args.exit_at_end,
                   stale_s=args.stale)
    return _run_app(app, args.replay_headless or args.headless, args.exit_after, on_stuck=os._exit)


def cmd_experiment(args) -> int:
    from .experiment import profile as prof
    from .experiment.yaw import YawExperiment, run

    if args.from_tlog and args.profile != "steps":
        raise UsageError(f"--from-tlog {args.from_tlog} and --profile {args.profile} exclude each other")
    if args.from_tlog:  # ProfileError, a UsageError, names a bad profile
        profile = prof.from_tlog(args.from_tlog)
    elif args.profile == "steps":
        profile = prof.steps(args.exp_duration)
    else:
        profile = prof.from_csv(args.profile)
    if profile.times[0] >= args.exp_duration:  # no heading would be sent: every row's reference nan, 0 samples
        flag = f"--from-tlog {args.from_tlog}" if args.from_tlog else f"--profile {args.profile}"
        raise UsageError(f"{flag}: its first heading is at t = {profile.times[0]:g} s, not before the end of the "
                         f"run (--duration {args.exp_duration:g} s)")
    out = Path(args.exp_out) if args.exp_out else Path("runs") / f"yaw-{_timestamp()}"
    cmd = shlex.split(args.exp_sim_command) if args.exp_sim_command else None
    return run(YawExperiment(out, args.exp_duration, profile, command=cmd, signing=not args.exp_no_signing),
               log=lambda s: print(s, flush=True))


def cmd_keygen(args) -> int:
    from mavio.signing import fingerprint, keygen, load_key

    try:
        Path(args.file).parent.mkdir(parents=True, exist_ok=True)  # checked when parsed (argtypes.output_file)
        path = keygen(args.file, force=args.force)
    except FileExistsError as exc:
        raise UsageError(str(exc)) from None
    except OSError as exc:
        raise UsageError(f"keygen: cannot write {args.file!r}: {exc.strerror or exc}") from None
    print(f"groundstation keygen: wrote {path} (key {fingerprint(load_key(path))}, mode 0600); give it to "
          f"`sim-bridge up --key {path}` and `groundstation --key {path}`")
    return EXIT_OK


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    handler = {"replay": cmd_replay, "experiment": cmd_experiment, "keygen": cmd_keygen}.get(args.command,
                                                                                               cmd_console)
    return run_command("groundstation", handler, args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
