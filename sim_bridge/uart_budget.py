"""Bandwidth budget of the serial links: radio-modem UARTs, the shared 802.15.4 channel, the FC UART.

Pure arithmetic (stdlib + :mod:`sim_bridge.radio` + the companion's settings). Frame sizes
are the full (untruncated) MAVLink 2 frames of docs/protocol.md, unsigned unless ``signed``;
MAVLink 2 trims trailing zero bytes, so real frames may be shorter and these budgets are on
the safe side.

Radio, per vehicle (docs/protocol.md, Radio), at the companion's rates
(:class:`~flightcore.companion_settings.CompanionConfig`; the defaults unless given):
LOCAL_POSITION_NED (40 B) + ATTITUDE (40 B) at the broadcast rate R, and the slower messages
of :func:`slow_messages`: HEARTBEAT (21 B), POSITION_TARGET_LOCAL_NED (63 B), the three
link-health NAMED_VALUE_INT (30 B each), GLOBAL_POSITION_INT (40 B), the battery's SYS_STATUS
(55 B) and the configuration id's CFG_VER + CFG_ID (NAMED_VALUE_INT), each at 1 Hz by default:
329 B/s unsigned. Its modem sends it RADIO_STATUS (21 B) at 1 Hz. With N vehicles each
broadcasting at R:

* **tx UART** (companion -> modem): ``80 R + 329`` B/s must fit ``baud / bits_per_char``;
* **rx UART** (modem -> companion): ``(N - 1)(80 R + 329) + 21`` B/s, the same capacity;
* **channel**: every vehicle's RF packets share 802.15.4. The messages of one broadcast step
  leave the companion back to back, so the modem cuts them into packets of at most
  ``max_payload_bytes`` (100); a slow message sent with a state burst (its broadcast slot is
  a whole number of periods after the state's, ``SLOTTED``) lengthens that burst, one sent
  between bursts (the link-health counters) is a burst of its own. With a packetization
  timeout of 0 (XBee RO=0) every byte is a packet. Each packet costs
  :func:`sim_bridge.radio_budget.frame_channel_time_s` (airtime plus mean CSMA access and
  IFS); the sum over N vehicles must stay within 1.

Not counted: the per-reason signing counters (sent only when they change), STATUSTEXT,
parameter streams and what a ground station sends over the radio.

:func:`max_broadcast_rate_hz` is the largest R meeting all three; ``python -m
sim_bridge.uart_budget [--signed]`` prints the tables of docs/hardware.md.

Flight-controller link (docs/protocol.md, FC link), per control period: ATTITUDE +
LOCAL_POSITION_NED down (80 B), HIL_ACTUATOR_CONTROLS up (93 B); HEARTBEAT (21 B) each way
and the battery's SYS_STATUS + BATTERY_STATUS down at 1 Hz: :func:`fc_link_bytes_per_s`,
:func:`fc_min_baud`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from flightcore.companion_settings import CONFIG_REPORT_HZ, SLOTTED, CompanionConfig

from .radio import RadioConfig
from .radio_budget import frame_channel_time_s, mavlink2_frame_bytes

BITS_PER_CHAR = 10  # 8N1
PAYLOAD_BYTES = {"HEARTBEAT": 9, "ATTITUDE": 28, "LOCAL_POSITION_NED": 28, "POSITION_TARGET_LOCAL_NED": 51,
                 "RADIO_STATUS": 9, "HIL_ACTUATOR_CONTROLS": 81, "NAMED_VALUE_INT": 18,
                 "GLOBAL_POSITION_INT": 28, "SYS_STATUS": 43, "BATTERY_STATUS": 54}
BAUDS = (9600, 19200, 38400, 57600, 115200)
XBEE_PACKET_BYTES = 100
HEALTH_COUNTERS = 3  # SIG_DROP, BAD_FRM, VAL_DROP in every link-health report (companion/vehicle.py)


def frame_bytes(name: str, signed: bool = False) -> int:
    """Full MAVLink 2 frame of message ``name``, bytes."""
    return mavlink2_frame_bytes(PAYLOAD_BYTES[name], signed)


def uart_bytes_per_s(baud: int, bits_per_char: int = BITS_PER_CHAR) -> float:
    """One direction of a UART, bytes/s (5760 at 57600 baud, 8N1)."""
    return baud / bits_per_char


@dataclass(frozen=True)
class SlowMessage:
    """One of a companion's radio messages slower than its state broadcasts: ``nbytes`` per
    sending, ``rate_hz`` sendings per second; ``with_burst``: sent with a state burst (its
    broadcast slot a whole number of broadcast periods after the state's) or on its own."""

    what: str
    nbytes: int
    rate_hz: float
    with_burst: bool


def slow_messages(companion: CompanionConfig | None = None, signed: bool = False) -> tuple[SlowMessage, ...]:
    """What a companion sends on its radio besides LOCAL_POSITION_NED + ATTITUDE, at the
    rates of ``companion`` (the defaults: each at 1 Hz), in the slots its broadcast schedule
    gives them (:data:`flightcore.companion_settings.SLOTTED`)."""
    c = companion or CompanionConfig()
    nvi = frame_bytes("NAMED_VALUE_INT", signed)

    def slow(what: str, slot: str, nbytes: int, rate_hz: float) -> SlowMessage:
        return SlowMessage(what, nbytes, rate_hz, float(SLOTTED[slot]).is_integer())

    return (slow("HEARTBEAT", "hb", frame_bytes("HEARTBEAT", signed), c.heartbeat_rate_hz),
            slow("POSITION_TARGET_LOCAL_NED", "target", frame_bytes("POSITION_TARGET_LOCAL_NED", signed),
                 c.target_rate_hz),
            slow("link health (NAMED_VALUE_INT x 3)", "health", HEALTH_COUNTERS * nvi, c.health_rate_hz),
            slow("GLOBAL_POSITION_INT", "global", frame_bytes("GLOBAL_POSITION_INT", signed), c.global_rate_hz),
            slow("SYS_STATUS (battery)", "batt", frame_bytes("SYS_STATUS", signed), c.battery_rate_hz),
            slow("CFG_VER (NAMED_VALUE_INT)", "cfg", nvi, CONFIG_REPORT_HZ),
            slow("CFG_ID (NAMED_VALUE_INT)", "cfg", nvi, CONFIG_REPORT_HZ))


def state_burst_bytes(signed: bool = False) -> int:
    """One broadcast step's LOCAL_POSITION_NED + ATTITUDE, bytes (80 unsigned)."""
    return frame_bytes("LOCAL_POSITION_NED", signed) + frame_bytes("ATTITUDE", signed)


def broadcast_bytes(signed: bool = False, companion: CompanionConfig | None = None) -> tuple[int, float]:
    """(bytes of one broadcast step, bytes per second of the slower messages): (80, 329) unsigned."""
    return state_burst_bytes(signed), sum(m.nbytes * m.rate_hz for m in slow_messages(companion, signed))


def vehicle_bytes_per_s(rate_hz: float, signed: bool = False, companion: CompanionConfig | None = None) -> float:
    """What one companion writes to its modem, bytes/s, broadcasting at ``rate_hz``."""
    step, slow = broadcast_bytes(signed, companion)
    return step * rate_hz + slow


def _packets(nbytes: int, packet_bytes: int = XBEE_PACKET_BYTES) -> list[int]:
    full, rest = divmod(nbytes, packet_bytes)
    return [packet_bytes] * full + ([rest] if rest else [])


def vehicle_channel_s_per_s(rate_hz: float, radio: RadioConfig | None = None, signed: bool = False,
                            packet_bytes: int = XBEE_PACKET_BYTES,
                            companion: CompanionConfig | None = None) -> float:
    """802.15.4 channel time one vehicle's packets take per second (access included)."""
    radio = radio or RadioConfig()
    step = state_burst_bytes(signed)
    costs: dict[int, float] = {}

    def cost(n: int) -> float:
        if n not in costs:
            costs[n] = sum(frame_channel_time_s(p, radio) for p in _packets(n, packet_bytes))
        return costs[n]

    total = rate_hz * cost(step)
    for m in slow_messages(companion, signed):
        if m.with_burst and rate_hz >= m.rate_hz:  # it lengthens a state burst
            total += m.rate_hz * (cost(step + m.nbytes) - cost(step))
        else:  # a burst of its own
            total += m.rate_hz * cost(m.nbytes)
    return total


@dataclass(frozen=True)
class Budget:
    """Loads of one configuration: fractions of capacity (1.0 = saturated)."""

    baud: int
    vehicles: int
    rate_hz: float
    uart_bytes_per_s: float  # capacity of one UART direction
    tx_bytes_per_s: float  # companion -> modem
    rx_bytes_per_s: float  # modem -> companion
    tx_load: float
    rx_load: float
    channel_load: float

    @property
    def worst(self) -> tuple[str, float]:
        return max((("tx UART", self.tx_load), ("rx UART", self.rx_load), ("channel", self.channel_load)),
                   key=lambda kv: kv[1])


def budget(baud: int, vehicles: int, rate_hz: float, radio: RadioConfig | None = None,
           signed: bool = False, bits_per_char: int = BITS_PER_CHAR, packet_bytes: int = XBEE_PACKET_BYTES,
           companion: CompanionConfig | None = None) -> Budget:
    """Loads of ``vehicles`` companions broadcasting at ``rate_hz`` over modems at ``baud``
    (``bits_per_char`` on their UARTs: 10 for 8N1, the modems' ``--xbee bits_per_char``;
    ``packet_bytes``: their RF packets, ``XBeeConfig.packet_bytes``), the slower messages at
    ``companion``'s rates (the defaults when None)."""
    if vehicles < 1 or baud <= 0 or rate_hz < 0 or packet_bytes < 1:
        raise ValueError(f"budget(baud={baud}, vehicles={vehicles}, rate_hz={rate_hz}, packet_bytes={packet_bytes}): "
                         "need baud > 0, vehicles >= 1, rate_hz >= 0, packet_bytes >= 1")
    cap = uart_bytes_per_s(baud, bits_per_char)
    tx = vehicle_bytes_per_s(rate_hz, signed, companion)
    rx = (vehicles - 1) * tx + frame_bytes("RADIO_STATUS")  # the modem's own report is never signed
    ch = vehicles * vehicle_channel_s_per_s(rate_hz, radio, signed, packet_bytes, companion)
    return Budget(baud, vehicles, rate_hz, cap, tx, rx, tx / cap, rx / cap, ch)


def max_broadcast_rate_hz(baud: int, vehicles: int, radio: RadioConfig | None = None, signed: bool = False,
                          limit: float = 1.0, bits_per_char: int = BITS_PER_CHAR,
                          packet_bytes: int = XBEE_PACKET_BYTES,
                          companion: CompanionConfig | None = None) -> tuple[float, str]:
    """Largest broadcast rate (Hz, to 0.01) with every load within ``limit``, and the name of
    the constraint that binds ("tx UART", "rx UART", "channel"); (0.0, name) if even the
    slower messages alone do not fit."""
    def load(r: float) -> Budget:
        return budget(baud, vehicles, r, radio, signed, bits_per_char, packet_bytes, companion)

    def ok(r: float) -> bool:
        return load(r).worst[1] <= limit

    if not ok(0.0):
        return 0.0, load(0.0).worst[0]
    lo, hi = 0.0, 1.0
    while ok(hi) and hi < 1e4:
        lo, hi = hi, hi * 2
    while hi - lo > 0.005:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return math.floor(lo * 100) / 100, load(hi).worst[0]


def fc_link_bytes_per_s(control_rate_hz: float, signed: bool = False) -> tuple[float, float]:
    """(FC -> companion, companion -> FC) bytes/s of the flight-controller link: the state
    and the answer every control period, HEARTBEAT each way and the battery's SYS_STATUS +
    BATTERY_STATUS down at 1 Hz."""
    hb = frame_bytes("HEARTBEAT", signed)
    battery = frame_bytes("SYS_STATUS", signed) + frame_bytes("BATTERY_STATUS", signed)
    state = frame_bytes("ATTITUDE", signed) + frame_bytes("LOCAL_POSITION_NED", signed)
    down = state * control_rate_hz + hb + battery
    up = frame_bytes("HIL_ACTUATOR_CONTROLS", signed) * control_rate_hz + hb
    return down, up


def fc_min_baud(control_rate_hz: float, signed: bool = False) -> int:
    """Smallest baud (8N1) whose UART carries the FC link at ``control_rate_hz``."""
    return int(math.ceil(max(fc_link_bytes_per_s(control_rate_hz, signed)) * BITS_PER_CHAR))


def markdown_tables(vehicles=range(2, 11), bauds=BAUDS, rate_hz: float = CompanionConfig.broadcast_rate_hz,
                    signed: bool = False) -> str:
    """The tables of docs/hardware.md (loads at the companion's default broadcast rate)."""
    ns = list(vehicles)
    kind = "signed" if signed else "unsigned"
    lines = [f"Largest broadcast rate R (Hz) for N vehicles, {kind} frames; the binding constraint in "
             f"brackets (tx = companion->modem UART, rx = modem->companion UART, ch = 802.15.4 channel):", "",
             "| baud | " + " | ".join(f"N={n}" for n in ns) + " |",
             "|---:|" + "---:|" * len(ns)]
    short = {"tx UART": "tx", "rx UART": "rx", "channel": "ch"}
    for b in bauds:
        cells = []
        for n in ns:
            r, why = max_broadcast_rate_hz(b, n, signed=signed)
            cells.append(f"{r:.1f} ({short[why]})")
        lines.append(f"| {b} | " + " | ".join(cells) + " |")
    lines += ["", f"Loads at the default R = {rate_hz:g} Hz (fractions of capacity):", "",
              "| baud | UART B/s | tx B/s | tx load | " + " | ".join(f"rx load N={n}" for n in (3, 5, 10))
              + " | channel N=3 | channel N=10 |",
              "|---:|---:|---:|---:|" + "---:|" * 5]
    for b in bauds:
        b3, b5, b10 = (budget(b, n, rate_hz, signed=signed) for n in (3, 5, 10))
        lines.append(f"| {b} | {b3.uart_bytes_per_s:.0f} | {b3.tx_bytes_per_s:.0f} | {b3.tx_load:.2f} | "
                     f"{b3.rx_load:.2f} | {b5.rx_load:.2f} | {b10.rx_load:.2f} | {b3.channel_load:.2f} | "
                     f"{b10.channel_load:.2f} |")
    down, up = fc_link_bytes_per_s(100.0, signed)
    lines += ["", f"Flight-controller link at 100 Hz, {kind}: {down:.0f} B/s down, {up:.0f} B/s up; "
              f"needs at least {fc_min_baud(100.0, signed)} baud (8N1)."]
    return "\n".join(lines)


def main(argv=None) -> int:
    """``python -m sim_bridge.uart_budget [--signed]``: the tables of docs/hardware.md."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m sim_bridge.uart_budget",
                                 description="Print the serial-link budget tables of docs/hardware.md (Markdown).")
    ap.add_argument("--signed", action="store_true", help="MAVLink 2 signed frames (the `up` default)")
    print(markdown_tables(signed=ap.parse_args(argv).signed))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
