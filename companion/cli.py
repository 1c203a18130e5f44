"""``companion``: vehicle N's companion process (runs the formation law over MAVLink 2).

Exit status: 0 after SIGINT/SIGTERM or, with ``--exit-after-silent S``, once the autopilot
link has been silent for S wall seconds; 2 for a bad flag, scenario, value or connection
string (the message names it); 1 when a well-formed link cannot be opened (its port in
use, its device absent). One line each (flightcore/errors.py); an internal error exits 1
with its traceback.

Example, vehicle 2 of the paper's cyclic scenario against a bridge on loopback::

    companion --sysid 2 --autopilot udpout:127.0.0.1:14602 --radio udpout:127.0.0.1:14702 \\
        --scenario paper-cyclic
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from typing import NoReturn

from mavio.argtypes import checked, cpu_latency_us, positive_number, scenario_ref, spin_seconds
from mavio.cli import Parser, leave, run_command

LOG_LEVELS = ("debug", "info", "warning", "error")
DEFAULT_SPIN_S = 0.0  # the companion's polling window: always sleep (docs/performance.md, Lockstep speed)

_positive_seconds = positive_number("seconds")
_sysid = checked(int, lambda v: 1 <= v <= 254, "{text!r} is not a whole number 1..254",
                 "{v} must be in 1..254 (255 is the ground station)")


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog="companion", description=__doc__.splitlines()[0],
                 formatter_class=argparse.RawDescriptionHelpFormatter,
                 epilog="URLs are pymavlink connection strings: udpin:HOST:PORT, udpout:HOST:PORT, "
                        "tcp:HOST:PORT, a serial DEVICE,BAUD (/dev/ttyUSB0,57600) or a pyserial URL "
                        "(socket://HOST:PORT, rfc2217://HOST:PORT, loop://); serial ports reconnect.")
    ap.add_argument("--sysid", type=_sysid, required=True, help="this vehicle's MAVLink system id (1..N)")
    ap.add_argument("--autopilot", required=True, metavar="URL", help="link to the flight controller / bridge")
    ap.add_argument("--radio", required=True, metavar="URL", help="link to the broadcast radio")
    ap.add_argument("--gcs", metavar="URL", help="optional direct link to a ground station")
    ap.add_argument("--scenario", default="paper-cyclic", metavar="NAME|FILE", type=scenario_ref,
                    help="built-in scenario name or a .toml file (default: paper-cyclic)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a scenario key, e.g. formation.radius=2 (repeatable)")
    ap.add_argument("--failsafe-timeout", type=_positive_seconds, default=2.0, metavar="S",
                    help="wall seconds without a state before the companion reports the autopilot lost (2)")
    ap.add_argument("--exit-after-silent", type=_positive_seconds, metavar="S",
                    help="exit (status 0) once the autopilot link has been silent for S wall seconds: "
                         "no state since the last one, or since start (default: run until SIGINT/SIGTERM)")
    ap.add_argument("--spin-wait", type=spin_seconds, default=DEFAULT_SPIN_S, metavar="S",
                    help="while states arrive sooner than S wall seconds after each answer (lockstep "
                         "SITL), poll for the next one for up to S instead of sleeping "
                         f"(default {DEFAULT_SPIN_S:g}; 0: always sleep)")
    ap.add_argument("--cpu-latency", type=cpu_latency_us, metavar="US",
                    help="hold a Linux PM QoS request that no CPU of this host take longer than US "
                         "microseconds to wake (/dev/cpu_dma_latency, root only) while the companion runs: "
                         "0 keeps idle CPUs polling, so each state finds one running (a companion computer "
                         "of its own; `sim-bridge up` holds it for the host with its own --cpu-latency). "
                         "Default: no request; refused where it cannot be held")
    ap.add_argument("--no-autostart", action="store_true",
                    help="start disarmed and wait for ARM + TAKEOFF (default: companion.autostart)")
    ap.add_argument("--no-lockstep", action="store_true",
                    help="do not set the lockstep flag in HIL_ACTUATOR_CONTROLS (real flight controller)")
    sig = ap.add_mutually_exclusive_group()
    sig.add_argument("--key", metavar="FILE",
                     help="MAVLink 2 signing key file (32 raw bytes or 64 hex characters): sign every "
                          "frame and drop unsigned, badly signed and replayed ones on every link")
    sig.add_argument("--passphrase", metavar="TEXT",
                     help="signing key = SHA-256 of TEXT (MAVProxy `signing setup`); visible in ps, "
                          "prefer --key")
    ap.add_argument("--log-level", default="info", type=str.lower, choices=LOG_LEVELS)
    return ap


# link ids stamped in our signatures, one per link (MAVLink 2 signing streams)
LINK_IDS = {"--autopilot": 0, "--radio": 1, "--gcs": 2}


def _signer(key: bytes | None, flag: str):
    """The signer of one link: RADIO_STATUS may come unsigned from the radio modem the radio
    or GCS link is wired to (and from nowhere else: :meth:`mavio.link.Link.restrict_unsigned_to_modem`);
    the autopilot link accepts only signed frames."""
    if key is None:
        return None
    from mavio.signing import DEFAULT_UNSIGNED_OK, Signer

    return Signer(key, LINK_IDS[flag], unsigned_ok=() if flag == "--autopilot" else DEFAULT_UNSIGNED_OK)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level.upper()), stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    return run_command("companion", _run, args)


def entry() -> NoReturn:
    """The ``companion`` program: :func:`main`, then out without the interpreter's teardown
    (:func:`mavio.cli.leave`: a fleet's companions stop together)."""
    leave(main())


def radio_baud(url: str | None) -> int | None:
    """The bit rate of a serial radio connection string (the link's default when it gives
    none), or None for a network link (UDP, TCP), no radio, or a malformed serial string
    (opening the link reports that one, naming the flag)."""
    from mavio.link import DEFAULT_BAUD
    from mavio.serialport import SerialOpenError, parse_serial_url

    try:
        spec = parse_serial_url(url) if url is not None else None
    except SerialOpenError:
        return None
    return None if spec is None else (spec.baud or DEFAULT_BAUD)


def _run(args) -> int:
    from mavio.link import MAV_COMP_ID_ONBOARD_COMPUTER, Link, LinkAddressError, LinkError, check_url, open_link
    from mavio.serialport import SerialOpenError
    from mavio.loop import hold_cpu_latency
    from mavio.signing import fingerprint, key_file_warning, resolve_key

    from .ratecontrol import state_burst_latency_ms
    from .runner import Runner
    from .vehicle import Companion

    links_given = (("--autopilot", args.autopilot), ("--radio", args.radio), ("--gcs", args.gcs))
    for flag, url in links_given:  # a malformed one is refused before the scenario is loaded
        try:
            if url is not None:
                check_url(url)
        except (LinkAddressError, SerialOpenError) as exc:
            raise LinkAddressError(f"{flag}: {exc}") from None
    overrides = list(args.set)
    if args.no_autostart:
        overrides.append("companion.autostart=false")
    if args.no_lockstep:
        overrides.append("companion.lockstep=false")
    comp = Companion.from_scenario(args.sysid, args.scenario, overrides)  # FormationError: a usage error
    key = resolve_key(args.key, args.passphrase)  # SigningKeyError: a usage error
    log = logging.getLogger("companion")
    if key is not None:
        log.info("vehicle %d: MAVLink 2 signing on (key %s)", args.sysid, fingerprint(key))
        warning = key_file_warning(args.key)
        if warning:
            log.warning("vehicle %d: %s", args.sysid, warning)
    baud = radio_baud(args.radio)
    if baud is not None:  # the slot lock takes the modems' latency off each arrival
        comp.schedule.set_radio_latency(state_burst_latency_ms(baud, signed=key is not None))
        if comp.config.slot_sync:
            lat = comp.config.slot_sync_latency_ms
            log.info("vehicle %d: broadcast slots locked with %s", args.sysid,
                     f"a radio latency of {lat:g} ms (companion.slot_sync_latency_ms)" if lat >= 0 else
                     f"an estimated radio latency of {comp.schedule.radio_latency_ms:.1f} ms (two transparent "
                     f"modems at {baud} baud; companion.slot_sync_latency_ms sets another)")
    links: dict[str, Link | None] = {}
    qos = None
    try:
        qos = hold_cpu_latency(args.cpu_latency, lambda us, path: log.info(
            "vehicle %d: holding a CPU wake-up latency request of %d us (%s)", args.sysid, us, path))
        for flag, url in links_given:
            try:
                link = links[flag] = None if url is None else open_link(
                    url, args.sysid, MAV_COMP_ID_ONBOARD_COMPUTER, whole_datagrams=True, signer=_signer(key, flag))
                if link is not None and link.signer is not None and link.signer.unsigned_ok:
                    link.restrict_unsigned_to_modem()  # an unsigned RADIO_STATUS: its own modem's only
            except LinkError as exc:  # LinkAddressError (usage) or LinkOpenError (run), named by the flag
                raise type(exc)(f"{flag}: {exc}") from None
        runner = Runner(comp, links["--autopilot"], links["--radio"], links["--gcs"],
                        failsafe_timeout_s=args.failsafe_timeout, spin_s=args.spin_wait,
                        exit_after_silent_s=args.exit_after_silent)

        def _stop(signum, frame):
            runner.stop()

        signal.signal(signal.SIGINT, _stop)
        signal.signal(signal.SIGTERM, _stop)
        return runner.run()
    finally:
        for link in links.values():
            if link is not None:
                link.close()
        if qos is not None:
            qos.close()


if __name__ == "__main__":  # pragma: no cover
    entry()
