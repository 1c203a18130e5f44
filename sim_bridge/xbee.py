"""Emulated XBee 802.15.4 modem in transparent mode (AP=0): a UART on one side, RF packets on the other.

Pure and time-driven like :mod:`sim_bridge.radio`: stdlib only, no clock, no socket, no
MAVLink. The caller passes virtual seconds; times must not decrease. docs/hardware.md
("What the emulation models") has the whole model and the sources of the numbers.

Host -> air
    :meth:`XBeeModem.host_write` puts the bytes the host (the companion) wrote to its UART
    on the wire: one character every ``char_s = bits_per_char / baud`` (10 bits at 8N1), after
    any bytes still queued. The host's serial driver holds at most ``host_buffer_bytes`` not
    yet sent; more is dropped (``host_dropped``; a real blocking write would stall instead).
    Each byte enters the modem's DI buffer when its stop bit ends. A full DI buffer
    (``di_buffer_bytes``, 202) loses the byte (``di_overflow``): the link is 3-wire, no CTS.
    An RF packet forms when ``ro_chars`` character times pass without a new byte (RO, default
    3) or when ``max_payload_bytes`` (100) have arrived since the last packet; the caller asks
    :meth:`next_packet_s` when, takes it with :meth:`take_packet` and hands it to the
    802.15.4 MAC. A packet's bytes stay in the DI buffer until the MAC has sent it: the caller
    reports the MAC queue with :meth:`mac_queue` (frames of this node still queued).
Air -> host
    :meth:`rf_receive` puts a received RF payload in the DO buffer (``do_buffer_bytes``, 202)
    if the whole payload fits, else drops it (``do_overflow_packets``); :meth:`serial_output`
    returns the bytes whose last bit has left the UART by a time. :meth:`local_output` does
    the same for frames the modem makes itself (RADIO_STATUS).
Status
    :meth:`txbuf_percent` is the free part of the DI buffer, percent (RADIO_STATUS.txbuf).

Payload boundaries are not kept: packets are cut from the byte stream wherever RO or the
100-byte limit falls, so one MAVLink frame may span two packets and the receiver's parser
must put the stream back together; packets from different senders are written to a UART
in arrival order, so a frame split across packets can be interleaved with another sender's
packet and lost, as with real transparent-mode modems.
"""

from __future__ import annotations

import math
import numbers
from collections import deque
from dataclasses import dataclass
from typing import Any, Mapping

from flightcore.config import refuse_unknown_keys
from flightcore.errors import UsageError

EPS = 1e-9  # s: times this close count as equal


class XBeeConfigError(UsageError):
    """An XBee setting is unknown or out of range; the message names it."""


@dataclass(frozen=True)
class XBeeConfig:
    """Settings of one emulated modem (defaults: XBee 802.15.4 factory settings, BD=57600).

    Attributes
    ----------
    baud : UART bit rate, bit/s (XBee BD; BD=6 is 57600).
    bits_per_char : bits on the wire per byte: start + 8 data + stop = 10 (8N1, XBee NB=0).
    ro_chars : packetization timeout, character times of silence (XBee RO, default 3).
    max_payload_bytes : RF payload of one packet in transparent mode (XBee 802.15.4: 100).
    di_buffer_bytes : serial receive (DI) buffer, bytes (XBee 802.15.4 manual: 202).
    do_buffer_bytes : serial transmit (DO) buffer, bytes (not stated by the manual; 202 here).
    host_buffer_bytes : the host's serial driver transmit buffer, bytes (Linux: 4096).
    """

    baud: int = 57600
    bits_per_char: int = 10
    ro_chars: int = 3
    max_payload_bytes: int = 100
    di_buffer_bytes: int = 202
    do_buffer_bytes: int = 202
    host_buffer_bytes: int = 4096

    def __post_init__(self):
        rules = {"baud": (300, 10_000_000), "bits_per_char": (7, 12), "ro_chars": (0, 255),
                 "max_payload_bytes": (1, 116), "di_buffer_bytes": (1, 1 << 20),
                 "do_buffer_bytes": (1, 1 << 20), "host_buffer_bytes": (0, 1 << 24)}
        for name, (lo, hi) in rules.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or not lo <= v <= hi:
                raise XBeeConfigError(f"xbee.{name}={v!r} must be a whole number in {lo}..{hi}")
        if self.di_buffer_bytes < self.max_payload_bytes:
            raise XBeeConfigError(f"xbee.di_buffer_bytes={self.di_buffer_bytes} must hold one packet "
                                  f"(max_payload_bytes={self.max_payload_bytes})")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "XBeeConfig":
        """From a mapping (e.g. a TOML ``[xbee]`` table); unknown keys are refused by name."""
        refuse_unknown_keys(cls, d, "xbee", "an XBee setting", XBeeConfigError)
        return cls(**d)

    @property
    def char_s(self) -> float:
        """Time of one character on the UART, s."""
        return self.bits_per_char / self.baud

    @property
    def bytes_per_s(self) -> float:
        """UART capacity in one direction, bytes/s (5760 at 57600 baud, 8N1)."""
        return self.baud / self.bits_per_char

    @property
    def ro_s(self) -> float:
        """Packetization timeout, s."""
        return self.ro_chars * self.char_s

    @property
    def packet_bytes(self) -> int:
        """Most bytes of one RF packet: ``max_payload_bytes``, or 1 with RO=0 (every byte goes
        at once)."""
        return self.max_payload_bytes if self.ro_chars > 0 else 1


@dataclass
class ModemCounters:
    """What one modem did since creation (bytes unless named otherwise)."""

    host_bytes: int = 0  # written by the host
    host_dropped: int = 0  # refused by a full host driver buffer
    di_bytes: int = 0  # accepted into the DI buffer
    di_overflow: int = 0  # lost to a full DI buffer
    packets: int = 0  # RF packets formed
    packets_full: int = 0  # ... because max_payload_bytes arrived
    packets_timeout: int = 0  # ... because RO elapsed
    packet_bytes: int = 0
    mac_refused: int = 0  # packets the MAC refused (queue full)
    rf_packets_in: int = 0  # RF payloads received
    rf_bytes_in: int = 0
    do_overflow_packets: int = 0  # RF payloads dropped by a full DO buffer
    do_overflow_bytes: int = 0
    local_frames: int = 0  # frames the modem made itself (RADIO_STATUS)
    local_dropped: int = 0
    uart_out_bytes: int = 0  # bytes sent to the host


@dataclass
class _Plan:
    """The next packet as the DI buffer stands: when, and what taking it consumes."""

    t_s: float
    reason: str  # "full" or "timeout"
    segments: int  # wire segments consumed whole
    partial: int  # bytes consumed from the next segment (full packets)


class XBeeModem:
    """One modem (see the module docstring). All times are the caller's virtual seconds."""

    def __init__(self, config: XBeeConfig | None = None):
        self.config = config or XBeeConfig()
        self.counters = ModemCounters()
        self._wire: deque = deque()  # [start_s, data, consumed]; byte j arrives at start + (j+1) char_s
        self._wire_end = 0.0  # when the last queued byte has arrived
        self._pend = bytearray()  # in the DI buffer, not yet packetized
        self._last_rx = -math.inf  # arrival time of the last byte on the UART (RO counts from it)
        self._mac: deque = deque()  # sizes of packets handed to the MAC, oldest first
        self._mac_bytes = 0
        self._do: deque = deque()  # [start_s, data, sent]; byte j out at start + (j+1) char_s
        self._do_end = 0.0

    # ------------------------------------------------------------ host -> air

    def host_write(self, data: bytes, t_s: float) -> int:
        """The host wrote ``data`` to its UART at ``t_s``; returns the bytes accepted."""
        c = self.config.char_s
        data = bytes(data)
        self.counters.host_bytes += len(data)
        queued = math.ceil((self._wire_end - t_s) / c - EPS) if self._wire_end > t_s else 0
        take = max(0, min(len(data), self.config.host_buffer_bytes - queued))
        self.counters.host_dropped += len(data) - take
        if take:
            start = max(t_s, self._wire_end)
            self._wire.append([start, data[:take], 0])
            self._wire_end = start + take * c
        return take

    def next_packet_s(self) -> float | None:
        """When the next RF packet forms if the host writes nothing more (None: no bytes)."""
        plan = self._plan()
        return None if plan is None else plan.t_s

    def take_packet(self, t_s: float) -> bytes | None:
        """The packet due by ``t_s`` (None if none is due yet): its bytes leave the pending
        part of the DI buffer. Report a MAC refusal with :meth:`handed` (accepted=False)."""
        plan = self._plan()
        if plan is None or plan.t_s > t_s + EPS:
            return None
        cfg, c = self.config, self.config.char_s
        room = cfg.di_buffer_bytes - self._mac_bytes - len(self._pend)
        for _ in range(plan.segments):
            start, data, off = self._wire.popleft()
            room = self._absorb(data[off:], room)
            self._last_rx = start + len(data) * c
        if plan.partial:
            seg = self._wire[0]
            start, data, off = seg
            self._absorb(data[off:off + plan.partial], room)
            seg[2] = off + plan.partial
            self._last_rx = start + seg[2] * c
            if seg[2] == len(data):
                self._wire.popleft()
        payload = bytes(self._pend)
        self._pend.clear()
        self.counters.packets += 1
        self.counters.packet_bytes += len(payload)
        if plan.reason == "full":
            self.counters.packets_full += 1
        else:
            self.counters.packets_timeout += 1
        self._mac.append(len(payload))
        self._mac_bytes += len(payload)
        return payload

    def handed(self, accepted: bool) -> None:
        """The MAC refused (False) the packet just taken: its bytes leave the DI buffer, lost."""
        if not accepted and self._mac:
            self._mac_bytes -= self._mac.pop()
            self.counters.mac_refused += 1

    def mac_queue(self, frames: int) -> None:
        """The MAC still holds this node's last ``frames`` packets: the older ones are sent."""
        while len(self._mac) > max(0, frames):
            self._mac_bytes -= self._mac.popleft()

    def txbuf_percent(self, t_s: float) -> int:
        """Free DI buffer at ``t_s``, percent 0..100 (RADIO_STATUS.txbuf)."""
        cfg, c = self.config, self.config.char_s
        used = len(self._pend) + self._mac_bytes
        arrived = 0
        for start, data, off in self._wire:
            k = min(len(data), int(math.floor((t_s - start) / c + EPS))) - off
            if k <= 0:
                break
            arrived += k
        used = min(cfg.di_buffer_bytes, used + arrived)
        return (100 * (cfg.di_buffer_bytes - used)) // cfg.di_buffer_bytes

    def _absorb(self, data: bytes, room: int) -> int:
        take = max(0, min(len(data), room))
        self._pend += data[:take]
        self.counters.di_bytes += take
        self.counters.di_overflow += len(data) - take
        return room - take

    def _plan(self) -> _Plan | None:
        cfg, c = self.config, self.config.char_s
        tau = cfg.ro_s
        limit = cfg.packet_bytes
        pend = len(self._pend)
        last = self._last_rx
        room = cfg.di_buffer_bytes - self._mac_bytes - pend
        for k, (start, data, off) in enumerate(self._wire):
            n = len(data) - off
            first = start + (off + 1) * c
            if pend and first - last > tau + EPS:
                return _Plan(last + tau, "timeout", k, 0)
            accept = max(0, min(n, room))
            need = limit - pend
            if accept >= need:
                return _Plan(start + (off + need) * c, "full", k, need)
            pend += accept
            room -= accept
            last = start + len(data) * c
        if pend:
            return _Plan(last + tau, "timeout", len(self._wire), 0)
        return None

    # ------------------------------------------------------------ air -> host

    def rf_receive(self, payload: bytes, t_s: float) -> bool:
        """An RF payload received at ``t_s``: into the DO buffer if it all fits (else dropped)."""
        self.counters.rf_packets_in += 1
        self.counters.rf_bytes_in += len(payload)
        if not self._queue_out(payload, t_s):
            self.counters.do_overflow_packets += 1
            self.counters.do_overflow_bytes += len(payload)
            return False
        return True

    def local_output(self, frame: bytes, t_s: float) -> bool:
        """A frame the modem makes itself (RADIO_STATUS) into the DO buffer, same rules."""
        ok = self._queue_out(frame, t_s)
        self.counters.local_frames += ok
        self.counters.local_dropped += not ok
        return ok

    def do_bytes(self, t_s: float) -> int:
        """Bytes in the DO buffer at ``t_s`` (received, last bit not yet out)."""
        c = self.config.char_s
        n = 0
        for start, data, _ in self._do:
            done = max(0, min(len(data), int(math.floor((t_s - start) / c + EPS))))
            n += len(data) - done
        return n

    def serial_output(self, t_s: float) -> bytes:
        """The bytes whose last bit leaves the UART by ``t_s`` (since the previous call)."""
        c = self.config.char_s
        out = bytearray()
        while self._do:
            seg = self._do[0]
            start, data, sent = seg
            done = max(0, min(len(data), int(math.floor((t_s - start) / c + EPS))))
            if done > sent:
                out += data[sent:done]
                seg[2] = done
            if done < len(data):
                break
            self._do.popleft()
        self.counters.uart_out_bytes += len(out)
        return bytes(out)

    def _queue_out(self, data: bytes, t_s: float) -> bool:
        if not data:
            return True
        if self.do_bytes(t_s) + len(data) > self.config.do_buffer_bytes:
            return False
        start = max(t_s, self._do_end)
        self._do.append([start, bytes(data), 0])
        self._do_end = start + len(data) * self.config.char_s
        return True
