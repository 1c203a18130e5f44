"""Serial (hardware-in-the-loop) options of ``sim-bridge serve`` / ``radio``: per-vehicle serial
links, the XBee modem settings, the FC-link baud check and the bytes/s report.

``--fc-link SYSID=URL`` replaces vehicle SYSID's flight-controller link (any connection
string: ``fd:N`` from ``sim-bridge up --serial``, ``/dev/ttyUSB0,921600``, ``socket://...``).
``--radio-link SYSID=URL`` puts radio node SYSID on a serial port behind an emulated XBee
(:mod:`sim_bridge.modemhub`); ``--baud`` is that modem's UART rate and ``--xbee KEY=VALUE``
its other settings (:class:`sim_bridge.xbee.XBeeConfig`). ``--fc-baud`` is the rate of the
serial FC links: the FC link's bytes per control period must fit it (:func:`check_fc_baud`);
the pty transport itself is instantaneous and the FC link is not delayed in simulated time.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from flightcore.companion_settings import CompanionConfig
from flightcore.errors import UsageError
from mavio.argtypes import checked
from mavio.serialport import SerialOpenError, parse_serial_url

from .modemhub import ModemHub, open_serial_endpoint
from .udp import EndpointError
from .uart_budget import fc_link_bytes_per_s, fc_min_baud, uart_bytes_per_s
from .xbee import XBeeConfig

DEFAULT_BAUD = 57600  # radio modem UARTs (XBee BD=6)
XBEE_KEYS = tuple(f.name for f in dataclasses.fields(XBeeConfig) if f.name != "baud")  # --xbee KEY=VALUE
DEFAULT_FC_BAUD = 921600  # companion <-> flight controller UART (e.g. a Pixhawk TELEM2 at 921600)


_positive_baud = checked(int, lambda v: 300 <= v <= 10_000_000, "{text!r} is not a whole number of bit/s",
                         "{v} must be in 300..10000000 bit/s (e.g. 57600)")


def add_serial_arguments(p, fc: bool = True) -> None:
    """The serial flags (``fc``: also the flight-controller ones, for ``serve``)."""
    if fc:
        p.add_argument("--fc-link", action="append", default=[], metavar="SYSID=URL",
                       help="vehicle SYSID's FC link instead of the template: fd:N, DEVICE,BAUD or a "
                            "pyserial URL (repeatable)")
        p.add_argument("--fc-baud", type=_positive_baud, default=None,
                       help=f"baud of serial FC links whose string gives none; the FC traffic must fit every link's "
                            f"(default {DEFAULT_FC_BAUD})")
    p.add_argument("--radio-link", action="append", default=[], metavar="SYSID=URL",
                   help="radio node SYSID on a serial port behind an emulated XBee modem (repeatable)")
    p.add_argument("--baud", type=_positive_baud, default=None,
                   help=f"UART baud of the emulated XBee modems (default {DEFAULT_BAUD}, 8N1)")
    p.add_argument("--xbee", action="append", default=[], metavar="KEY=VALUE",
                   help="an XBee modem setting, e.g. ro_chars=3, di_buffer_bytes=202 (repeatable)")


def link_flags(values, n: int, flag: str) -> dict[int, str]:
    """``["2=fd:7", ...]`` -> {2: "fd:7"}; sysids in 1..n, each once."""
    out = {}
    for text in values or []:
        sysid, sep, url = text.partition("=")
        if not sep or not sysid.strip().isdigit() or not url:
            raise UsageError(f"{flag} {text!r} must look like SYSID=URL, e.g. {flag} 1=/dev/ttyUSB0,57600")
        i = int(sysid)
        if not 1 <= i <= n:
            raise UsageError(f"{flag} {text!r}: sysid {i} is not a vehicle (1..{n})")
        if i in out:
            raise UsageError(f"{flag} given twice for vehicle {i}")
        out[i] = url
    return out


def radio_link_flags(values, n: int) -> dict[int, str]:
    """Like :func:`link_flags`, and every URL must be a serial connection string."""
    links = link_flags(values, n, "--radio-link")
    for i, url in links.items():
        try:
            spec = parse_serial_url(url)
        except SerialOpenError as exc:
            raise UsageError(f"--radio-link {i}={url}: {exc}") from None
        if spec is None:
            raise UsageError(f"--radio-link {i}={url}: not a serial port; use fd:N, DEVICE,BAUD or a "
                                   "pyserial URL (UDP radio nodes are the default)")
    return links


def check_serial_flags(args, radio_links: dict[int, str], fc_urls: dict[int, str] | None = None) -> None:
    """``serve`` and ``radio``: ``--baud`` and ``--xbee`` only with a serial ``--radio-link``,
    ``--fc-baud`` only with a serial FC link whose string gives no baud of its own (refused by
    name otherwise: the run would not honour them); a radio link whose string gives a baud
    other than the modems' ``--baud`` is refused (the model would run the UART at one rate
    and the port at another). Then the defaults are filled in."""
    if not radio_links:
        given = ([f"--baud {args.baud}"] if args.baud is not None else []) + [f"--xbee {kv}" for kv in args.xbee or []]
        if given:
            raise UsageError(f"{given[0]}: no --radio-link takes it (the emulated XBee modems sit on serial radio "
                             "links; every radio node here is UDP)")
    baud = DEFAULT_BAUD if args.baud is None else args.baud
    for i, url in sorted(radio_links.items()):
        spec = parse_serial_url(url)  # (radio_link_flags checked that it is one)
        if spec is not None and spec.baud is not None and spec.baud != baud:
            raise UsageError(f"--radio-link {i}={url}: the port at {spec.baud} baud, the emulated modem at "
                             f"{'--baud ' if args.baud is not None else 'the default --baud '}{baud}: give one rate "
                             f"(leave it out of the link, {url.rsplit(',', 1)[0]}, to use --baud)")
    args.baud = baud
    if fc_urls is not None:
        if args.fc_baud is not None and not any(_takes_fc_baud(u) for u in fc_urls.values()):
            raise UsageError(f"--fc-baud {args.fc_baud}: no FC link takes it (it is the baud of serial FC links "
                             "whose string gives none; these are network links or give their own)")
        args.fc_baud = DEFAULT_FC_BAUD if args.fc_baud is None else args.fc_baud


def modem_config(args) -> XBeeConfig:
    """``--baud`` and ``--xbee KEY=VALUE`` as an XBeeConfig (unknown keys refused by name)."""
    table = {"baud": args.baud}
    for text in getattr(args, "xbee", []) or []:
        key, sep, value = text.partition("=")
        if not sep:
            raise UsageError(f"--xbee {text!r} must look like KEY=VALUE, e.g. --xbee ro_chars=3")
        if key.strip() == "baud":  # it would override --baud for the modems alone, not the report or the ptys
            raise UsageError(f"--xbee {text!r}: the modems' UART rate is --baud, e.g. --baud 9600")
        if key.strip() not in XBEE_KEYS:
            raise UsageError(f"--xbee {text!r}: {key.strip()!r} is not an XBee setting; accepted: "
                             f"{', '.join(XBEE_KEYS)} (the UART rate is --baud)")
        try:
            table[key.strip()] = int(value)
        except ValueError:
            raise UsageError(f"--xbee {text!r}: {value!r} is not a whole number") from None
    return XBeeConfig.from_dict(table)  # XBeeConfigError (a UsageError) names an unknown key


def check_fc_baud(urls: dict[int, str], fc_baud: int, control_rate_hz: float, signed: bool) -> None:
    """Refuse serial FC links whose UART cannot carry one control period's traffic, at the
    baud each one's string gives (``/dev/ttyUSB0,57600``), else at ``fc_baud``."""
    need = fc_min_baud(control_rate_hz, signed)
    for i, url in sorted(urls.items()):
        given, baud = _serial_baud(url, fc_baud)
        if baud is None or baud >= need:
            continue
        down, up = fc_link_bytes_per_s(control_rate_hz, signed)
        traffic = (f"the FC link at sim.control_rate_hz={control_rate_hz:g} carries {down:.0f} B/s down and "
                   f"{up:.0f} B/s up{' (signed)' if signed else ''}, more than the {uart_bytes_per_s(baud):.0f} B/s "
                   f"of a {baud}-baud UART (8N1)")
        if given is None:
            raise UsageError(f"--fc-baud {fc_baud}: {traffic}; use --fc-baud >= {need} (e.g. 921600) or a lower "
                             "control rate")
        raise UsageError(f"FC link of vehicle {i} {url!r}: {traffic}; give it a baud >= {need} "
                         f"(e.g. {url.rsplit(',', 1)[0]},921600) or a lower control rate")


def _fc_link(url: str) -> tuple[Literal["serial", "network", "malformed"], int | None]:
    """What an FC link string is: ("serial", the baud it gives or None), ("network", None),
    or ("malformed", None) for a serial string that does not parse (opening it names the fault)."""
    try:
        spec = parse_serial_url(url)
    except SerialOpenError:
        return "malformed", None
    if spec is None:
        return "network", None
    return "serial", spec.baud


def _takes_fc_baud(url: str) -> bool:
    """A serial FC link whose string gives no baud (or a malformed one: opening it names the fault)."""
    kind, given = _fc_link(url)
    return kind == "malformed" or (kind == "serial" and given is None)


def _serial_baud(url: str, fc_baud: int) -> tuple[int | None, int | None]:
    """(the baud a serial FC link's string gives, or None; the baud it runs at), or
    (None, None) for a network link or a malformed string (opening it names the fault)."""
    kind, given = _fc_link(url)
    if kind != "serial":
        return None, None
    return given, given or fc_baud


def open_serial_radio(hub, radio_links: dict[int, str], config: XBeeConfig, seed: int) -> ModemHub:
    """Open the serial radio nodes and turn ``hub`` (the UDP nodes) into a ModemHub; if one
    cannot be opened the serial ports opened so far are closed (``hub`` is the caller's)."""
    eps = {}
    try:
        for node, url in sorted(radio_links.items()):
            try:
                eps[node] = open_serial_endpoint(url, config.baud)
            except EndpointError as exc:  # EndpointAddressError (usage) or EndpointOpenError (run)
                raise type(exc)(f"--radio-link {node}={url}: {exc}") from None
        return ModemHub.from_hub(hub, eps, config, seed)
    except Exception:
        for ep in eps.values():
            ep.close()
        raise


def serial_report(links: dict, hub, sim_s: float) -> dict | None:
    """Bytes and bytes/s (over simulated time) of every serial FC link and radio UART."""
    rows: dict[str, dict] = {}
    span = sim_s if sim_s > 0 else None
    for i, link in links.items():
        port = getattr(getattr(link, "conn", None), "port", None)
        counters = getattr(port, "counters", None)
        if counters is None or not hasattr(counters, "bytes_in"):
            continue
        rows.setdefault(str(i), {})["fc"] = _rates(counters, span)
    for node, ep in getattr(hub, "serial", {}).items():
        rows.setdefault(str(node), {})["radio"] = _rates(ep.port.counters, span)
    return rows or None


def _rates(c, span: float | None) -> dict:
    """Bytes each way and bytes per simulated second (None before any simulated time)."""
    return {"bytes_to_bridge": c.bytes_in, "bytes_from_bridge": c.bytes_out,
            "to_bridge_Bps": round(c.bytes_in / span, 1) if span else None,
            "from_bridge_Bps": round(c.bytes_out / span, 1) if span else None,
            "dropped": c.dropped_out, "disconnects": c.disconnects, "reconnects": c.reconnects}


def add_up_serial_arguments(p) -> None:
    """``sim-bridge up --serial [--baud B] [--fc-baud F] [--xbee KEY=VALUE]``."""
    p.add_argument("--serial", action="store_true",
                   help="run every companion link over pseudo-terminals: FC links at --fc-baud, radio links "
                        "through emulated XBee modems at --baud (docs/hardware.md)")
    p.add_argument("--baud", type=_positive_baud,
                   help=f"with --serial: UART baud of the radio modems (default {DEFAULT_BAUD})")
    p.add_argument("--fc-baud", type=_positive_baud,
                   help=f"with --serial: baud of the FC links (default {DEFAULT_FC_BAUD})")
    p.add_argument("--xbee", action="append", default=[], metavar="KEY=VALUE",
                   help="with --serial: an XBee modem setting for the bridge, e.g. ro_chars=3 (repeatable)")


def check_up_serial(args, control_rate_hz: float, signed: bool) -> None:
    """``sim-bridge up``'s serial flags before anything starts: ``--baud``, ``--fc-baud`` and
    ``--xbee`` only with ``--serial`` (refused by name otherwise: the run would not honour
    them), then their defaults filled in, the modem settings and the FC links' UART checked."""
    if not args.serial:
        given = [f for f, v in (("--baud", args.baud), ("--fc-baud", args.fc_baud)) if v is not None]
        given += [f"--xbee {kv}" for kv in args.xbee or []]
        if given:
            raise UsageError(f"{given[0]} needs --serial (without it every link is UDP and has no UART)")
        return
    args.baud = DEFAULT_BAUD if args.baud is None else args.baud
    args.fc_baud = DEFAULT_FC_BAUD if args.fc_baud is None else args.fc_baud
    modem_config(args)  # XBeeConfigError (a UsageError) names a bad --xbee
    check_fc_baud({1: "fd:0"}, args.fc_baud, control_rate_hz, signed)  # every FC link is a pty


def budget_note(n: int, modem: XBeeConfig, companion: CompanionConfig, signed: bool) -> str:
    """One line: the radio UART and channel loads of this run (docs/hardware.md, Budget), for
    the modems' settings (``--baud``, ``--xbee``: bits per character, packet size and
    packetization timeout) and the companions' broadcast rates."""
    from .uart_budget import budget, max_broadcast_rate_hz

    rate_hz = companion.broadcast_rate_hz
    b = budget(modem.baud, n, rate_hz, signed=signed, bits_per_char=modem.bits_per_char,
               packet_bytes=modem.packet_bytes, companion=companion)
    rmax, why = max_broadcast_rate_hz(modem.baud, n, signed=signed, bits_per_char=modem.bits_per_char,
                                      packet_bytes=modem.packet_bytes, companion=companion)
    return (f"radio modems at {modem.baud} baud ({b.uart_bytes_per_s:.0f} B/s per UART): each companion sends "
            f"{b.tx_bytes_per_s:.0f} B/s ({b.tx_load:.0%}) and receives {b.rx_bytes_per_s:.0f} B/s "
            f"({b.rx_load:.0%}); 802.15.4 channel {b.channel_load:.0%}; broadcasts at {rate_hz:g} Hz "
            f"(at most {rmax:.1f} Hz for {n} vehicles, {why}{', signed' if signed else ''})")


def radio_links_for_nodes(values, nodes) -> dict[int, str]:
    """``sim-bridge radio --radio-link``: like :func:`radio_link_flags`, for the listed nodes."""
    links = radio_link_flags(values, 255)  # any sysid; one not in --nodes is named as such below
    stray = sorted(set(links) - set(nodes))
    if stray:
        raise UsageError(f"--radio-link for node(s) {', '.join(map(str, stray))}, not in --nodes "
                               f"{','.join(map(str, nodes))}")
    return links
