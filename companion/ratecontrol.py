"""Broadcast rate adapted to the radio's transmit buffer, the way ArduPilot adapts its streams.

The radio modem reports RADIO_STATUS (sysid 51, compid 68) about once a second; ``txbuf``
is the free part of its serial input buffer, percent (docs/hardware.md). ArduPilot's
``GCS_MAVLINK::handle_radio_status`` (libraries/GCS_MAVLink/GCS_Common.cpp) keeps a
``stream_slowdown_ms`` that it adds to the interval of every telemetry stream:

==========================================  ================================
txbuf < 20 and slowdown < 2000 ms           slowdown += 60 (slow down a lot)
txbuf < 50 and slowdown < 2000 ms           slowdown += 20 (slow down)
txbuf > 95 and slowdown > 200 ms            slowdown -= 40 (speed up a lot)
txbuf > 90 and slowdown > 0                 slowdown -= 20, not below 0
==========================================  ================================

:class:`BroadcastRate` applies the same rules to the companion's LOCAL_POSITION_NED +
ATTITUDE broadcast: its interval is ``1000 / BCAST_RATE + slowdown_ms``; :class:`BroadcastSchedule`
owns when each periodic message is due. :func:`on_radio_status`
is the companion's handler: it updates the slowdown and says so: a log line at every change,
a STATUSTEXT when the broadcasts become slowed or return to full rate, at most every
``REPORT_PERIOD_S`` (10 s of companion clock), so the report itself does not load a
congested radio; a change it held back is reported at the first RADIO_STATUS after that.

:func:`slot_offset_ms` staggers the broadcasts by sysid (``companion.broadcast_slots``):
with broadcast period P, vehicle i of N sends LOCAL_POSITION_NED + ATTITUDE and HEARTBEAT
(i-1)/N P after its first state, POSITION_TARGET_LOCAL_NED 3 P later than that, SYS_STATUS
(the battery) 5 P later, the health counters 6.5 P later and GLOBAL_POSITION_INT 8 P later,
each then at its own rate.
Transparent-mode modems then carry one vehicle's burst at a time, each burst within one or two RF packets, instead of N
simultaneous bursts interleaved in every receiver's UART (docs/hardware.md, Measured). A
HEARTBEAT that announces a state change waits for the vehicle's slot (at most P).

Pure: no clock (the companion clock is passed in), no link.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from flightcore.companion_settings import CONFIG_REPORT_HZ, SLOTTED, slot_offset_ms  # noqa: F401  (re-exported)
from mavio.link import MAV_COMP_ID_TELEMETRY_RADIO, RADIO_SYSID, mavlink2 as mav

log = logging.getLogger("companion")

MAX_SLOWDOWN_MS = 2000  # ArduPilot stops slowing down beyond this
REPORT_PERIOD_S = 10.0  # companion-clock seconds between STATUSTEXTs while the slowdown changes


@dataclass
class BroadcastRate:
    """ArduPilot's stream slowdown (see the module docstring); ``slowdown_ms`` >= 0."""

    slowdown_ms: int = 0
    updates: int = 0
    last_txbuf: int | None = None
    last_report_s: float | None = None  # companion clock of the last STATUSTEXT about it
    reported_slowed: bool = False  # the state that STATUSTEXT announced

    def update(self, txbuf: int) -> int:
        """Apply one RADIO_STATUS ``txbuf`` (percent free); returns the change in ms."""
        old = self.slowdown_ms
        s = old
        if txbuf < 20 and s < MAX_SLOWDOWN_MS:
            s += 60
        elif txbuf < 50 and s < MAX_SLOWDOWN_MS:
            s += 20
        elif txbuf > 95 and s > 200:
            s -= 40
        elif txbuf > 90 and s != 0:
            s = max(0, s - 20)
        self.slowdown_ms = s
        self.updates += 1
        self.last_txbuf = int(txbuf)
        return s - old

    def interval_ms(self, base_ms: int) -> int:
        """The broadcast interval for a nominal ``base_ms`` (1000 / BCAST_RATE)."""
        return int(base_ms) + self.slowdown_ms

    def rate_hz(self, base_ms: int) -> float:
        return 1000.0 / self.interval_ms(base_ms)


def on_radio_status(rate: BroadcastRate, base_ms: int, sysid: int, clock_s: float | None,
                    msg) -> list[tuple[int, str]] | None:
    """RADIO_STATUS from the radio link: adapt the broadcast rate; log every change and
    return a STATUSTEXT event ``(severity, text)`` when the state (slowed / full rate)
    differs from the last one reported, at most every REPORT_PERIOD_S (the first congestion
    at once). None: not a status this vehicle's radio sent, or an unknown txbuf (ignored)."""
    if msg.get_srcSystem() != RADIO_SYSID or msg.get_srcComponent() != MAV_COMP_ID_TELEMETRY_RADIO:
        return None
    txbuf = int(msg.txbuf)
    if not 0 <= txbuf <= 100:  # 255 and other values: unknown
        return None
    before = rate.slowdown_ms
    if rate.update(txbuf):
        log.info("vehicle %d: radio txbuf %d %%: broadcast interval %d -> %d ms (%.1f Hz)", sysid, txbuf,
                 base_ms + before, rate.interval_ms(base_ms), rate.rate_hz(base_ms))
    slowed = rate.slowdown_ms > 0
    t = clock_s if clock_s is not None else 0.0
    if slowed == rate.reported_slowed:
        return []
    if rate.last_report_s is not None and t - rate.last_report_s < REPORT_PERIOD_S:
        return []
    rate.last_report_s = t
    rate.reported_slowed = slowed
    hz = rate.rate_hz(base_ms)
    if not slowed:  # texts fit one STATUSTEXT (50 characters)
        return [(mav.MAV_SEVERITY_INFO, f"radio clear: txbuf {txbuf}%, broadcasts {hz:.1f} Hz")]
    return [(mav.MAV_SEVERITY_WARNING, f"radio congested: txbuf {txbuf}%, broadcasts {hz:.1f} Hz")]


class BroadcastSchedule:
    """When vehicle ``sysid`` of ``n`` sends its periodic messages (``bcast``: LOCAL_POSITION_NED
    + ATTITUDE, ``hb``, ``target``, ``batt``, ``health``, ``cfg``), on the companion clock (ms), with the
    broadcast slots of :func:`slot_offset_ms` and the RADIO_STATUS slowdown of the broadcast
    (``rate``). The batch engine's kernel runs the same rule (``sim_bridge.kernel._due``)."""

    def __init__(self, sysid: int, n: int, config):
        self.sysid = sysid
        self.rate = BroadcastRate()
        self.configure(n, config)
        self._next: dict[str, int | None] = {}

    def configure(self, n: int, config) -> None:
        """Periods and slots of a (new) Setup; the times already due stand."""
        self.n = n
        self.slots = config.broadcast_slots
        self.period_ms = {name: max(1, int(round(1000.0 / rate))) for name, rate in
                          (("bcast", config.broadcast_rate_hz), ("hb", config.heartbeat_rate_hz),
                           ("target", config.target_rate_hz), ("health", config.health_rate_hz),
                           ("global", config.global_rate_hz), ("batt", config.battery_rate_hz),
                           ("cfg", CONFIG_REPORT_HZ))}

    @property
    def base_ms(self) -> int:
        """The nominal broadcast interval, 1000 / BCAST_RATE, ms."""
        return self.period_ms["bcast"]

    def due(self, name: str, t_ms: int) -> bool:
        """True if ``name`` goes out at ``t_ms``; schedules the next one."""
        nxt = self._next.get(name)
        if nxt is None and self.slots:  # first time: wait for this vehicle's slot
            off = slot_offset_ms(name, self.sysid, self.n, self.base_ms)
            if off:
                self._next[name] = t_ms + off
                return False
        if nxt is not None and t_ms < nxt:
            return False
        period = self.period_ms[name]
        if name == "bcast":
            period = self.rate.interval_ms(period)
        self._next[name] = nxt + period if nxt is not None and nxt + period > t_ms else t_ms + period
        return True

    def announce(self) -> None:
        """Send a HEARTBEAT at the next step (in this vehicle's slot): a state change."""
        self._next["hb"] = None

    def clear(self) -> None:
        self._next.clear()
