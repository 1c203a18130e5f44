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
a STATUSTEXT (:func:`status_text`) when the broadcasts become slowed or return to full rate, at most every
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

:class:`SlotSync` (``companion.slot_sync``) keeps those slots relative to the fleet's, not
to the vehicle's own first state, so vehicles that boot at different times (each flight
controller's ``time_boot_ms`` its own) still take turns: it phase-locks the schedule to the
broadcasts of the lowest sysid heard on the radio, whose slot is known. Each
LOCAL_POSITION_NED of a lower sysid carries the sender's clock at its broadcast
(``time_boot_ms``, the state it was due at) and arrives at a step of ours: the median of
(our clock at that step - its stamp - the radio's latency) over the last ``SYNC_WINDOW``
frames is the offset of its clock on ours (plus our step's quantisation), so its last
broadcast is placed on our clock and with it the fleet's slot grid. The latency is
``companion.slot_sync_latency_ms``, or by default the link's estimate: 0 over UDP, and on a
serial radio the time a state burst takes through two transparent-mode modems at its baud
(:func:`modem_latency_ms`; taken for the send time, it would put every follower late by it
and the last one's burst into the leader's next). At each of our own
broadcasts the error (our broadcast time - our slot on that grid, wrapped to half a period)
is corrected when it is a control step or more: every slotted message's next time moves by
the error, at most ``SYNC_MAX_STEP`` of a broadcast period per broadcast. A slewed
schedule, never a stepped one: consecutive broadcasts stay between 0.9 and 1.1 periods (plus
a step) apart, so none is skipped or doubled. Silence of the reference for the neighbour
timeout hands the lock to the next lowest sysid heard, or, with none, leaves the schedule
free-running at the phase it has (today's behaviour); a reference whose clock jumps (it
rebooted) starts its samples again. The lowest sysid heard has nothing to lock to and is
the fleet's time base. Not while the RADIO_STATUS slowdown stretches the broadcast
interval (the slots are then not the fleet's period).

Pure: no clock (the companion clock is passed in), no link.
"""

from __future__ import annotations

import logging
import statistics
from collections import deque
from dataclasses import dataclass
from typing import Callable

from flightcore.companion_settings import CONFIG_REPORT_HZ, SLOTTED, slot_offset_ms  # noqa: F401  (re-exported)
from mavio.link import MAV_COMP_ID_TELEMETRY_RADIO, RADIO_SYSID, mavlink2 as mav

log = logging.getLogger("companion")

MAX_SLOWDOWN_MS = 2000  # ArduPilot stops slowing down beyond this
REPORT_PERIOD_S = 10.0  # companion-clock seconds between STATUSTEXTs while the slowdown changes
SYNC_WINDOW = 15  # the reference's clock-offset samples kept (their median is the offset)
SYNC_MIN_SAMPLES = 3  # a sender is a reference once this many of its frames were heard
SYNC_MAX_STEP = 0.1  # largest correction per broadcast, fraction of the broadcast period

# A state burst as a companion sends it (LOCAL_POSITION_NED then ATTITUDE): MAVLink 2 frames of
# a 28-byte payload, 12 bytes of header and checksum, and 13 of signature when signed
STATE_FRAME_BYTES = 28 + 12
SIGNATURE_BYTES = 13


def modem_latency_ms(baud: int, first_frame_bytes: int, burst_bytes: int, *, bits_per_char: int = 10,
                     ro_chars: int = 3, rf_payload_bytes: int = 100) -> float:
    """One-way latency of a broadcast's first frame through two transparent-mode 802.15.4
    modems (XBee AP=0, the emulation of ``sim_bridge/xbee.py``) at ``baud``, ms.

    The burst is written at once at the sender's step: its first RF packet (``rf_payload_bytes``,
    or the whole burst followed by ``ro_chars`` character times of silence) crosses the
    sender's UART, waits for CSMA-CA (the mean first backoff of 802.15.4, 3.5 unit periods of
    20 symbols, plus CCA and turnaround), goes on the air at 250 kb/s with 17 bytes of PHY
    and MAC overhead, and the first frame crosses the receiver's UART."""
    char_s = bits_per_char / float(baud)
    packet = min(burst_bytes, rf_payload_bytes)
    t = packet * char_s + (ro_chars * char_s if burst_bytes < rf_payload_bytes else 0.0)
    t += (3.5 * 20 + 8 + 12) * 16e-6 + (packet + 17) * 8 / 250e3
    t += first_frame_bytes * char_s
    return 1000.0 * t


def state_burst_latency_ms(baud: int | None, signed: bool) -> float:
    """:func:`modem_latency_ms` of a state burst (two state frames) at ``baud``; 0 without a
    serial radio (``baud`` None: a network link, whose own latency is taken as nil; the
    emulated radio of a large real-time SITL fleet adds about a tick, docs/radio.md, Slot
    synchronisation)."""
    if baud is None:
        return 0.0
    frame = STATE_FRAME_BYTES + (SIGNATURE_BYTES if signed else 0)
    return modem_latency_ms(baud, frame, 2 * frame)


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
        log.info("vehicle %d: radio txbuf %d %% free: broadcast interval %d -> %d ms (%.1f Hz)", sysid, txbuf,
                 base_ms + before, rate.interval_ms(base_ms), rate.rate_hz(base_ms))
    slowed = rate.slowdown_ms > 0
    t = clock_s if clock_s is not None else 0.0
    if slowed == rate.reported_slowed:
        return []
    if rate.last_report_s is not None and t - rate.last_report_s < REPORT_PERIOD_S:
        return []
    rate.last_report_s = t
    rate.reported_slowed = slowed
    return [status_text(txbuf, slowed, rate.rate_hz(base_ms))]


def status_text(txbuf: int, slowed: bool, hz: float) -> tuple[int, str]:
    """The STATUSTEXT ``(severity, text)`` announcing the broadcast state at a RADIO_STATUS
    whose ``txbuf`` is the modem's free buffer, percent (SiK, XBee, ArduPilot: 100 = empty).
    Still slowed with room in the buffer (a report held back by REPORT_PERIOD_S, or the
    slowdown wearing off, 20 or 40 ms per status above 90 % free) is not congestion: it says
    the buffer is free (the rate is coming back), or (50-90 % free, where the slowdown holds)
    how free it is.
    Every text fits one STATUSTEXT (50 characters): a slowed rate is below 50 Hz."""
    if not slowed:
        return mav.MAV_SEVERITY_INFO, f"radio clear: txbuf {txbuf}%, broadcasts {hz:.1f} Hz"
    if txbuf < 50:  # the buffer is filling: what slows the broadcasts down
        return mav.MAV_SEVERITY_WARNING, f"radio congested: txbuf {txbuf}%, broadcasts {hz:.1f} Hz"
    if txbuf > 90:  # the slowdown wears off
        return mav.MAV_SEVERITY_INFO, f"radio buffer free (txbuf {txbuf}%): broadcasts {hz:.1f} Hz"
    return mav.MAV_SEVERITY_NOTICE, f"radio buffer {txbuf}% free: broadcasts held at {hz:.1f} Hz"


class SlotSync:
    """Where the fleet's slots are on this vehicle's clock, from the broadcasts of the lowest
    sysid heard (see the module docstring). ``timeout_ms``: a sender unheard this long is no
    reference (the neighbour timeout)."""

    def __init__(self, sysid: int, timeout_ms: int):
        self.sysid = sysid
        self.timeout_ms = int(timeout_ms)
        self.latency_ms = 0  # the radio's one-way latency, taken off each arrival (BroadcastSchedule sets it)
        self._offsets: dict[int, deque[int]] = {}  # sysid -> (our clock - its stamp), ms
        self._last: dict[int, tuple[int, int]] = {}  # sysid -> (its stamp, our clock) of its last frame
        self.reference: int | None = None  # the sysid locked to at the last broadcast
        self.corrections = 0  # broadcasts at which the schedule moved
        self.moved_ms = 0  # sum of |correction|, ms
        self.last_error_ms: int | None = None

    def heard(self, src: int, stamp_ms: int, local_ms: int) -> None:
        """A LOCAL_POSITION_NED broadcast of ``src`` stamped ``stamp_ms`` (its clock) handled
        at our clock ``local_ms``. Only lower sysids can be the reference."""
        if src >= self.sysid:
            return
        d = int(local_ms) - int(stamp_ms) - self.latency_ms
        q = self._offsets.get(src)
        last = self._last.get(src)
        stale = last is not None and local_ms - last[1] > self.timeout_ms
        if q is None or stale or (q and abs(d - statistics.median_low(q)) > 1000):  # silent, or its clock jumped
            q = self._offsets[src] = deque(maxlen=SYNC_WINDOW)
        q.append(d)
        self._last[src] = (int(stamp_ms), int(local_ms))

    def source(self, now_ms: int) -> int | None:
        """The reference now: the lowest sysid heard within the timeout, enough times."""
        for src in sorted(self._last):
            if now_ms - self._last[src][1] <= self.timeout_ms and len(self._offsets[src]) >= SYNC_MIN_SAMPLES:
                return src
        return None

    def error_ms(self, fire_ms: int, period_ms: int, own_offset_ms: int,
                 offset_of: Callable[[int], int]) -> int | None:
        """Our broadcast at ``fire_ms`` less our slot on the reference's grid, wrapped to
        [-period/2, period/2), ms; None with no reference. ``offset_of(sysid)``: a
        vehicle's slot offset in the period."""
        r = self.source(fire_ms)
        if r != self.reference:
            log.info("vehicle %d: broadcast slots %s", self.sysid,
                     f"locked to vehicle {r}'s" if r is not None else "free-running (no lower sysid heard)")
            self.reference = r
        if r is None:
            return None
        stamp, _ = self._last[r]
        theta = statistics.median_low(self._offsets[r])
        target = stamp + theta - offset_of(r) + own_offset_ms
        half = period_ms // 2
        return (fire_ms - target + half) % period_ms - half

    def clear(self) -> None:
        self._offsets.clear()
        self._last.clear()
        self.reference = None


class BroadcastSchedule:
    """When vehicle ``sysid`` of ``n`` sends its periodic messages (``bcast``: LOCAL_POSITION_NED
    + ATTITUDE, ``hb``, ``target``, ``batt``, ``health``, ``cfg``), on the companion clock (ms), with the
    broadcast slots of :func:`slot_offset_ms` and the RADIO_STATUS slowdown of the broadcast
    (``rate``). The batch engine's kernel runs the same rule (``sim_bridge.kernel._due``)."""

    def __init__(self, sysid: int, n: int, config):
        self.sysid = sysid
        self.rate = BroadcastRate()
        self.sync = SlotSync(sysid, int(round(config.neighbour_timeout_s * 1000)))
        self.radio_latency_ms = 0.0  # the estimate for the radio link (set_radio_latency)
        self.configure(n, config)
        self._next: dict[str, int | None] = {}
        self._t_prev: int | None = None
        self.tick_ms = 0  # the last interval between steps (the companion's control period)

    def configure(self, n: int, config) -> None:
        """Periods and slots of a (new) Setup; the times already due stand."""
        self.n = n
        self.slots = config.broadcast_slots
        self.slot_sync = config.slot_sync
        self.sync.timeout_ms = int(round(config.neighbour_timeout_s * 1000))
        self._latency_setting = config.slot_sync_latency_ms
        self._set_latency()
        self.period_ms = {name: max(1, int(round(1000.0 / rate))) for name, rate in
                          (("bcast", config.broadcast_rate_hz), ("hb", config.heartbeat_rate_hz),
                           ("target", config.target_rate_hz), ("health", config.health_rate_hz),
                           ("global", config.global_rate_hz), ("batt", config.battery_rate_hz),
                           ("cfg", CONFIG_REPORT_HZ))}

    def set_radio_latency(self, estimate_ms: float) -> None:
        """The radio link's estimated one-way latency (:func:`state_burst_latency_ms`), used
        by the slot lock unless ``companion.slot_sync_latency_ms`` sets one."""
        self.radio_latency_ms = float(estimate_ms)
        self._set_latency()

    def _set_latency(self) -> None:
        s = self._latency_setting
        latency = int(round(self.radio_latency_ms if s < 0 else s))
        if latency != self.sync.latency_ms:  # offsets measured with the old latency are off by the change
            self.sync.clear()
            self.sync.latency_ms = latency

    @property
    def base_ms(self) -> int:
        """The nominal broadcast interval, 1000 / BCAST_RATE, ms."""
        return self.period_ms["bcast"]

    def slot_ms(self, sysid: int) -> int:
        """Vehicle ``sysid``'s LOCAL_POSITION_NED + ATTITUDE slot in the period, ms."""
        return slot_offset_ms("bcast", sysid, self.n, self.base_ms) if self.slots else 0

    def heard(self, src: int, stamp_ms: int, local_ms: int | None) -> None:
        """Vehicle ``src``'s LOCAL_POSITION_NED stamped ``stamp_ms``, handled at ``local_ms``."""
        if local_ms is not None:
            self.sync.heard(src, stamp_ms, local_ms)

    def quiet(self, t_ms: int) -> bool:
        """True if :meth:`due` would answer False for every message at ``t_ms`` (each has its
        next time scheduled and none has come): the step's caller may skip asking. It moves
        the step interval on as the first :meth:`due` of a step does."""
        if self._t_prev is not None and t_ms > self._t_prev:
            self.tick_ms = t_ms - self._t_prev
        self._t_prev = t_ms
        times = [t for t in self._next.values() if t is not None]
        return len(times) == len(self.period_ms) and t_ms < min(times)

    def due(self, name: str, t_ms: int) -> bool:
        """True if ``name`` goes out at ``t_ms``; schedules the next one."""
        if self._t_prev is not None and t_ms > self._t_prev:
            self.tick_ms = t_ms - self._t_prev
        self._t_prev = t_ms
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
        if name == "bcast" and self.slot_sync:
            self._phase_lock(t_ms)
        return True

    def _phase_lock(self, t_ms: int) -> None:
        """At a broadcast sent at ``t_ms``: move every slotted message's next time by the
        error to the reference's grid (:class:`SlotSync`), bounded; nothing within a step."""
        if self.rate.slowdown_ms:
            return
        p = self.base_ms
        e = self.sync.error_ms(t_ms, p, self.slot_ms(self.sysid), self.slot_ms)
        self.sync.last_error_ms = e
        if e is None or abs(e) < max(1, self.tick_ms):
            return
        limit = max(1, int(p * SYNC_MAX_STEP))
        move = max(-limit, min(limit, e))
        for name, nxt in self._next.items():
            if nxt is not None:
                self._next[name] = nxt - move
        self.sync.corrections += 1
        self.sync.moved_ms += abs(move)

    def announce(self) -> None:
        """Send a HEARTBEAT at the next step (in this vehicle's slot): a state change."""
        self._next["hb"] = None

    def clear(self) -> None:
        self._next.clear()
        self.sync.clear()
        self._t_prev = None
