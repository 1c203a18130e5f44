"""Emulated IEEE 802.15.4 broadcast radio medium: 2450 MHz O-QPSK PHY, unslotted CSMA-CA.

Pure and time-agnostic: the caller passes virtual times in seconds to :meth:`RadioMedium.send`
and :meth:`RadioMedium.poll`; the medium never reads a clock, opens a socket or parses MAVLink.
Every random draw comes from generators seeded by ``seed``, so a given seed and call sequence
always give the same deliveries, however often ``poll`` is called in between.

Model (docs/radio.md has the details and the clause of IEEE Std 802.15.4-2006 behind each
constant): one collision domain; every node runs non-beacon unslotted CSMA-CA on the head of
its FIFO transmit queue; broadcast data frames are unacknowledged (no retries); each frame is
lost per (src, dst) link by an independent Bernoulli draw and/or a per-link Gilbert-Elliott
chain stepped once per frame; receivers beyond ``range_m`` never hear the frame. Messages
longer than one frame's MAC payload are split into fragments and rebuilt at the receiver; a
message with any fragment lost is lost.
"""

from __future__ import annotations

import heapq
import math
import numbers
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from flightcore.config import finite, refuse_unknown_keys
from flightcore.errors import QuadformationError, UsageError


class RadioError(QuadformationError, ValueError):
    """A radio setting or a call on the medium is invalid. The message names the bad value.
    A call the code got wrong is a bug (a traceback at the CLI); a setting is a usage error:"""


class RadioConfigError(RadioError, UsageError):
    """A radio setting is unknown or out of range."""


# ---------------------------------------------------------------- configuration

_PROB = "a probability in [0, 1]"
_POS = "a positive finite number"
_POS_INT = "a positive integer"
_NONNEG_INT = "a non-negative integer"
_BOOL = "true or false"
_RULES = {
    "bitrate_bps": _POS, "symbol_rate_hz": _POS, "max_phy_frame_bytes": _POS_INT,
    "phy_overhead_bytes": _NONNEG_INT, "mac_overhead_bytes": _NONNEG_INT,
    "unit_backoff_period_symbols": _POS_INT, "cca_duration_symbols": _NONNEG_INT,
    "turnaround_time_symbols": _NONNEG_INT, "min_lifs_period_symbols": _NONNEG_INT,
    "min_sifs_period_symbols": _NONNEG_INT, "max_sifs_frame_bytes": _NONNEG_INT,
    "mac_min_be": _NONNEG_INT, "mac_max_be": _NONNEG_INT, "mac_max_csma_backoffs": _NONNEG_INT,
    "loss": _PROB, "burst_p_good_to_bad": _PROB, "burst_p_bad_to_good": _PROB,
    "burst_loss_good": _PROB, "burst_loss_bad": _PROB, "range_m": _POS,
    "fragment": _BOOL, "tx_queue_limit_frames": _POS_INT, "collisions": _BOOL,
    "status_window_frames": _POS_INT,
}


def _valid(value, rule: str) -> bool:
    if rule == _BOOL:
        return isinstance(value, bool)
    if isinstance(value, bool):
        return False
    if rule in (_POS_INT, _NONNEG_INT):
        if not isinstance(value, numbers.Integral):
            return False
        return int(value) > 0 if rule == _POS_INT else int(value) >= 0
    if not isinstance(value, numbers.Real) or not finite(value):  # (an integer too large for a float: not)
        return False
    return 0.0 <= float(value) <= 1.0 if rule == _PROB else float(value) > 0


@dataclass(frozen=True)
class RadioConfig:
    """Settings of the emulated radio. Defaults are IEEE Std 802.15.4-2006, 2450 MHz O-QPSK.

    Attributes
    ----------
    bitrate_bps : PHY bit rate, bit/s (250 kb/s).
    symbol_rate_hz : PHY symbol rate, symbol/s (62.5 ksymbol/s: one symbol is 16 us).
    max_phy_frame_bytes : aMaxPHYPacketSize, largest PSDU (MAC frame), octets.
    phy_overhead_bytes : preamble 4 + SFD 1 + PHR 1, octets sent before the PSDU.
    mac_overhead_bytes : MAC header + FCS of a broadcast data frame with short addresses and
        PAN ID compression: frame control 2 + sequence 1 + dest PAN 2 + dest addr 2 +
        src addr 2 + FCS 2 = 11 octets. One frame carries max_phy_frame_bytes - this.
    unit_backoff_period_symbols : aUnitBackoffPeriod, symbols.
    cca_duration_symbols : CCA detection time, symbols.
    turnaround_time_symbols : aTurnaroundTime (RX-to-TX after a clear CCA), symbols.
    min_lifs_period_symbols, min_sifs_period_symbols : aMinLIFSPeriod / aMinSIFSPeriod, the
        gap a transmitter leaves after a frame longer / not longer than max_sifs_frame_bytes.
    max_sifs_frame_bytes : aMaxSIFSFrameSize, octets of MPDU.
    mac_min_be, mac_max_be, mac_max_csma_backoffs : macMinBE, macMaxBE, macMaxCSMABackoffs.
    loss : independent per-link, per-frame loss probability.
    burst_p_good_to_bad, burst_p_bad_to_good : Gilbert-Elliott transition probabilities per
        frame on a link (0 and anything: no bursts).
    burst_loss_good, burst_loss_bad : loss probability of a frame in the good / bad state.
    range_m : receivers farther than this from the sender, metres, miss the frame; None is
        unlimited (leave the key out of a TOML table for that).
    fragment : split messages longer than one frame (XBee-style); False refuses them.
    tx_queue_limit_frames : frames a node's transmit queue holds, head frame included.
    collisions : False (default) serialises the channel: a clear CCA reserves it at once, so
        frames never overlap. True reserves it only from the first transmitted symbol, so
        two nodes whose CCAs fall within one turnaround of each other both send and collide.
    status_window_frames : frames in the sliding windows behind rssi, remrssi and noise.
    """

    bitrate_bps: float = 250_000.0
    symbol_rate_hz: float = 62_500.0
    max_phy_frame_bytes: int = 127
    phy_overhead_bytes: int = 6
    mac_overhead_bytes: int = 11
    unit_backoff_period_symbols: int = 20
    cca_duration_symbols: int = 8
    turnaround_time_symbols: int = 12
    min_lifs_period_symbols: int = 40
    min_sifs_period_symbols: int = 12
    max_sifs_frame_bytes: int = 18
    mac_min_be: int = 3
    mac_max_be: int = 5
    mac_max_csma_backoffs: int = 4
    loss: float = 0.0
    burst_p_good_to_bad: float = 0.0
    burst_p_bad_to_good: float = 1.0
    burst_loss_good: float = 0.0
    burst_loss_bad: float = 1.0
    range_m: float | None = None
    fragment: bool = True
    tx_queue_limit_frames: int = 16
    collisions: bool = False
    status_window_frames: int = 100

    def __post_init__(self):
        for name, rule in _RULES.items():
            value = getattr(self, name)
            if name == "range_m" and value is None:
                continue
            if not _valid(value, rule):
                raise RadioConfigError(f"radio.{name}={value!r} must be {rule}")
        if self.mac_min_be > self.mac_max_be:
            raise RadioConfigError(f"radio.mac_min_be={self.mac_min_be!r} must not exceed "
                                   f"radio.mac_max_be={self.mac_max_be!r}")
        if self.mac_max_be > 8:
            raise RadioConfigError(f"radio.mac_max_be={self.mac_max_be!r} must be at most 8")
        if self.mac_overhead_bytes >= self.max_phy_frame_bytes:
            raise RadioConfigError(
                f"radio.mac_overhead_bytes={self.mac_overhead_bytes!r} must be less than "
                f"radio.max_phy_frame_bytes={self.max_phy_frame_bytes!r}")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "RadioConfig":
        """Build from a mapping (e.g. a TOML ``[radio]`` table); unknown keys are refused."""
        refuse_unknown_keys(cls, d, "radio", "a radio setting", RadioConfigError)
        return cls(**d)

    @property
    def symbol_s(self) -> float:
        """Duration of one symbol, s."""
        return 1.0 / self.symbol_rate_hz

    @property
    def max_payload_bytes(self) -> int:
        """MAC payload octets one frame carries."""
        return self.max_phy_frame_bytes - self.mac_overhead_bytes


# ---------------------------------------------------------------- airtime

def check_size(payload_bytes, what: str = "payload_bytes") -> None:
    """A message size is a positive integer of bytes; RadioError naming ``what`` otherwise."""
    if (isinstance(payload_bytes, bool) or not isinstance(payload_bytes, numbers.Integral)
            or payload_bytes < 1):
        raise RadioError(f"{what}={payload_bytes!r} must be a positive integer")


def frames_needed(payload_bytes: int, config: RadioConfig) -> int:
    """Frames a message of ``payload_bytes`` takes when fragmented (1 if it fits)."""
    check_size(payload_bytes)
    return -(-payload_bytes // config.max_payload_bytes)


def fragment_sizes(payload_bytes: int, config: RadioConfig) -> list[int]:
    """MAC payload octets of each fragment: full frames, then the remainder."""
    n = frames_needed(payload_bytes, config)
    m = config.max_payload_bytes
    return [m] * (n - 1) + [payload_bytes - m * (n - 1)]


def airtime_s(payload_bytes: int, config: RadioConfig) -> float:
    """On-air time of one frame with ``payload_bytes`` of MAC payload, s.

    (phy_overhead_bytes + mac_overhead_bytes + payload_bytes) * 8 / bitrate_bps.
    """
    check_size(payload_bytes)
    if payload_bytes > config.max_payload_bytes:
        raise RadioError(f"payload_bytes={payload_bytes} exceeds one frame's "
                         f"{config.max_payload_bytes} bytes; use frames_needed/fragment_sizes")
    return ((config.phy_overhead_bytes + config.mac_overhead_bytes + payload_bytes) * 8
            / config.bitrate_bps)


def stationary_loss(config: RadioConfig) -> float:
    """Long-run per-link frame loss of the independent and Gilbert-Elliott models combined.

    The chain spends pi_bad = p_gb / (p_gb + p_bg) of frames in the bad state; the two
    models draw independently, so loss = 1 - (1 - loss) (1 - pi_good l_good - pi_bad l_bad).
    """
    p_gb, p_bg = config.burst_p_good_to_bad, config.burst_p_bad_to_good
    pi_bad = p_gb / (p_gb + p_bg) if p_gb + p_bg > 0 else 0.0  # links start good
    burst = (1 - pi_bad) * config.burst_loss_good + pi_bad * config.burst_loss_bad
    return 1.0 - (1.0 - config.loss) * (1.0 - burst)


def ifs_s(payload_bytes: int, config: RadioConfig) -> float:
    """Interframe space a transmitter leaves after a frame of ``payload_bytes``, s (LIFS/SIFS)."""
    mpdu = config.mac_overhead_bytes + payload_bytes
    sym = (config.min_lifs_period_symbols if mpdu > config.max_sifs_frame_bytes
           else config.min_sifs_period_symbols)
    return sym * config.symbol_s


# ---------------------------------------------------------------- the medium

@dataclass(frozen=True)
class Delivery:
    """One message received by ``dst`` from ``src``. Times are the caller's virtual s."""

    dst: int
    src: int
    payload: bytes
    t_sent_s: float
    t_delivered_s: float

    @property
    def latency_s(self) -> float:
        return self.t_delivered_s - self.t_sent_s


@dataclass(frozen=True)
class RadioStatus:
    """MAVLink RADIO_STATUS fields of one node, plus the medium's counters for it.

    rssi : inbound frame success ratio over the window, scaled 0-254 (255: no frames yet).
    remrssi : mean fraction of in-range receivers that got this node's frames, 0-254 (255).
    txbuf : transmit queue free, percent 0-100.
    noise : fraction of this node's CCAs that found the channel busy, 0-254 (255: none yet).
    remnoise : mean of the other nodes' noise (255 if none has one).
    rxerrors : inbound frames lost (independent + burst + collision), modulo 65536.
    fixed : 0; 802.15.4 O-QPSK has no forward error correction, so nothing is corrected.
    Counters: sent (messages accepted by send), frames_sent (frames put on the air),
    fragments (frames of messages that needed splitting), delivered (messages received),
    lost_independent / lost_burst / lost_collision (inbound frames), dropped_queue_full
    (messages refused for lack of queue room), dropped_channel_access (frames abandoned after
    macMaxCSMABackoffs busy CCAs), refused_oversize (messages refused when fragment is false),
    queue_frames (frames queued now, head included).
    """

    rssi: int
    remrssi: int
    txbuf: int
    noise: int
    remnoise: int
    rxerrors: int
    fixed: int
    sent: int
    frames_sent: int
    fragments: int
    delivered: int
    lost_independent: int
    lost_burst: int
    lost_collision: int
    dropped_queue_full: int
    dropped_channel_access: int
    refused_oversize: int
    queue_frames: int

    def mavlink_fields(self) -> dict[str, int]:
        """Keyword arguments for pymavlink's ``radio_status_send``."""
        return {k: getattr(self, k) for k in
                ("rssi", "remrssi", "txbuf", "noise", "remnoise", "rxerrors", "fixed")}


_COUNTERS = ("sent", "frames_sent", "fragments", "delivered", "lost_independent", "lost_burst",
             "lost_collision", "dropped_queue_full", "dropped_channel_access", "refused_oversize")


@dataclass(slots=True)
class _Frame:
    src: int
    msg_seq: int
    index: int
    count: int
    chunk: bytes
    t_sent_s: float


@dataclass(slots=True)
class _Tx:
    src: int
    frame: _Frame
    busy_from_s: float  # when other nodes' CCAs start to see it
    start_s: float
    end_s: float


@dataclass
class _Node:
    window: int
    queue: deque = field(default_factory=deque)
    active: bool = False  # head frame in CSMA or on the air
    nb: int = 0
    be: int = 0
    ifs_until_s: float = 0.0
    next_seq: int = 0
    xyz_m: tuple = (0.0, 0.0, 0.0)
    counts: dict = field(default_factory=lambda: dict.fromkeys(_COUNTERS, 0))
    rx_ok: deque = field(init=False)  # inbound frame outcomes (True: received)
    tx_frac: deque = field(init=False)  # fraction of in-range receivers per own frame
    cca_busy: deque = field(init=False)  # own CCA outcomes (True: busy)

    def __post_init__(self):
        self.rx_ok = deque(maxlen=self.window)
        self.tx_frac = deque(maxlen=self.window)
        self.cca_busy = deque(maxlen=self.window)


def _scale254(values: deque) -> int:
    return 255 if not values else int(round(254 * sum(values) / len(values)))


_CCA_END, _TX_END = 0, 1


class RadioMedium:
    """Shared 802.15.4 broadcast channel between ``node_ids`` (e.g. MAVLink system ids).

    Times passed to :meth:`send`, :meth:`poll` and :meth:`set_position` are virtual seconds and
    must not decrease. All nodes start at the origin.
    """

    def __init__(self, config: RadioConfig, node_ids: Sequence[int], seed: int):
        ids = list(node_ids)
        if not ids or len(set(ids)) != len(ids):
            raise RadioError(f"node_ids={ids!r} must be a non-empty list of distinct ids")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise RadioError(f"seed={seed!r} must be a non-negative integer (runs are seeded)")
        self.config = config
        self._ids = sorted(ids)
        self._nodes = {i: _Node(config.status_window_frames) for i in self._ids}
        mac_ss, link_ss = np.random.SeedSequence(int(seed)).spawn(2)
        self._mac_rng = np.random.default_rng(mac_ss)   # backoff draws
        self._link_rng = np.random.default_rng(link_ss)  # loss draws
        self._bad = {(s, d): False for s in self._ids for d in self._ids if s != d}
        self._rx: dict[tuple[int, int], tuple[int, list[bytes]]] = {}  # (dst, src) -> chunks reassembled
        self._events: list[tuple] = []  # heap of (t_s, seq, kind, node)
        self._seq = 0
        self._tx: dict[int, _Tx] = {}  # node -> _Tx on the air (or committed)
        self._air: list[_Tx] = []  # recent _Tx, for CCA and collision checks
        self._out: list[Delivery] = []
        self._now_s = 0.0
        self._on_air_s = 0.0
        sym = config.symbol_s
        self._cca_s = config.cca_duration_symbols * sym
        self._keep_s = airtime_s(config.max_payload_bytes, config) + self._cca_s + 1e-6

    # -- public API

    @property
    def now_s(self) -> float:
        """Latest time the medium has been advanced to, s."""
        return self._now_s

    @property
    def on_air_s(self) -> float:
        """Total airtime of frames completed so far, s (overlapping collided frames add)."""
        return self._on_air_s

    def send(self, src: int, payload: bytes, t_s: float) -> bool:
        """Queue a broadcast of ``payload`` from ``src`` at ``t_s``. False if refused
        (oversize with fragment off, or not enough queue room); the refusal is counted."""
        node = self._node(src)
        payload = bytes(payload)
        if not payload:
            raise RadioError(f"send from node {src!r}: payload is empty")
        self._advance(t_s)
        cfg = self.config
        n = frames_needed(len(payload), cfg)
        if n > 1 and not cfg.fragment:
            node.counts["refused_oversize"] += 1
            return False
        if len(node.queue) + n > cfg.tx_queue_limit_frames:
            node.counts["dropped_queue_full"] += 1
            return False
        m = cfg.max_payload_bytes
        seq = node.next_seq
        node.next_seq += 1
        for i in range(n):
            node.queue.append(_Frame(src, seq, i, n, payload[i * m:(i + 1) * m], t_s))
        node.counts["sent"] += 1
        if n > 1:
            node.counts["fragments"] += n
        if not node.active:
            self._start_access(src, t_s)
        return True

    def poll(self, t_s: float) -> list[Delivery]:
        """Advance to ``t_s`` and return the deliveries completed since the last poll, in
        time order (same-time deliveries by dst)."""
        self._advance(t_s)
        out, self._out = self._out, []
        return out

    def set_position(self, node: int, xyz_m, t_s: float | None = None) -> None:
        """Place ``node`` at ``xyz_m`` (3 floats, metres, any fixed frame). With ``t_s`` the
        medium first advances to it, so frames ending before ``t_s`` use the old position."""
        n = self._node(node)
        if type(xyz_m) in (list, tuple) and len(xyz_m) == 3 and all(type(v) is float for v in xyz_m):
            xyz = tuple(xyz_m)  # the bridge's three floats per tick, without numpy
        else:
            xyz = tuple(float(v) for v in np.asarray(xyz_m, dtype=float).reshape(-1))
        if len(xyz) != 3 or not all(math.isfinite(v) for v in xyz):
            raise RadioError(f"position of node {node!r}={xyz_m!r} must be 3 finite numbers")
        if t_s is not None:
            self._advance(t_s)
        n.xyz_m = xyz

    def status(self, node: int) -> RadioStatus:
        """RADIO_STATUS fields and counters of ``node`` (see :class:`RadioStatus`)."""
        n = self._node(node)
        others = [self._nodes[i].cca_busy for i in self._ids if i != node]
        others = [o for o in others if o]
        remnoise = (255 if not others else
                    int(round(254 * float(np.mean([sum(o) / len(o) for o in others])))))
        c = n.counts
        limit = self.config.tx_queue_limit_frames
        return RadioStatus(
            rssi=_scale254(n.rx_ok), remrssi=_scale254(n.tx_frac),
            txbuf=(100 * (limit - len(n.queue))) // limit, noise=_scale254(n.cca_busy),
            remnoise=remnoise,
            rxerrors=(c["lost_independent"] + c["lost_burst"] + c["lost_collision"]) % 65536,
            fixed=0, queue_frames=len(n.queue), **c)

    # -- event machinery

    def _node(self, node) -> _Node:
        try:
            return self._nodes[node]
        except (KeyError, TypeError):
            raise RadioError(f"node {node!r} is not on this medium; nodes: {self._ids}") from None

    def _advance(self, t_s: float) -> None:
        # (a float, the usual case, skips the ABC check)
        if (type(t_s) is not float and (isinstance(t_s, bool) or not isinstance(t_s, numbers.Real))
                or not math.isfinite(t_s)):
            raise RadioError(f"t_s={t_s!r} must be a finite number of seconds")
        if t_s < self._now_s:
            raise RadioError(f"t_s={t_s!r} is earlier than the medium's time {self._now_s!r} s; "
                             "times must not decrease")
        while self._events and self._events[0][0] <= t_s:
            t, _, kind, node = heapq.heappop(self._events)
            self._now_s = t
            if kind == _CCA_END:
                self._on_cca_end(node, t)
            else:
                self._on_tx_end(node, t)
        self._now_s = float(t_s)

    def _schedule(self, t_s: float, kind: int, node: int) -> None:
        heapq.heappush(self._events, (t_s, self._seq, kind, node))
        self._seq += 1

    def _backoff_then_cca(self, node: int, t_s: float) -> None:
        n = self._nodes[node]
        periods = int(self._mac_rng.integers(0, 2 ** n.be))
        cfg = self.config
        self._schedule(t_s + periods * cfg.unit_backoff_period_symbols * cfg.symbol_s
                       + self._cca_s, _CCA_END, node)

    def _start_access(self, node: int, t_s: float) -> None:
        n = self._nodes[node]
        if not n.queue:
            n.active = False
            return
        n.active = True
        n.nb, n.be = 0, self.config.mac_min_be
        self._backoff_then_cca(node, max(t_s, n.ifs_until_s))

    def _on_cca_end(self, node: int, t: float) -> None:
        cfg = self.config
        n = self._nodes[node]
        self._air = [o for o in self._air if o.end_s >= t - self._keep_s]
        busy = any(o.busy_from_s <= t and o.end_s >= t - self._cca_s for o in self._air)
        n.cca_busy.append(busy)
        if not busy:
            frame = n.queue[0]
            start = t + cfg.turnaround_time_symbols * cfg.symbol_s
            end = start + airtime_s(len(frame.chunk), cfg)
            tx = _Tx(node, frame, start if cfg.collisions else t, start, end)
            self._tx[node] = tx
            self._air.append(tx)
            n.counts["frames_sent"] += 1
            self._schedule(end, _TX_END, node)
            return
        n.nb += 1
        n.be = min(n.be + 1, cfg.mac_max_be)
        if n.nb > cfg.mac_max_csma_backoffs:
            n.queue.popleft()
            n.counts["dropped_channel_access"] += 1
            self._start_access(node, t)
        else:
            self._backoff_then_cca(node, t)

    def _in_range(self, a: int, b: int) -> bool:
        r = self.config.range_m
        return r is None or math.dist(self._nodes[a].xyz_m, self._nodes[b].xyz_m) <= r

    def _on_tx_end(self, src: int, t: float) -> None:
        cfg = self.config
        tx = self._tx.pop(src)
        frame = tx.frame
        sender = self._nodes[src]
        self._on_air_s += tx.end_s - tx.start_s
        overlapping = ([o for o in self._air if o is not tx and o.start_s < tx.end_s
                        and o.end_s > tx.start_s] if cfg.collisions else [])
        heard = 0
        receivers = [dst for dst in self._ids if dst != src and self._in_range(src, dst)]
        in_range = len(receivers)
        # three draws per receiver, in receiver order: one call draws what a call per receiver would
        draws = self._link_rng.random((in_range, 3)).tolist() if in_range else []
        p_bg, p_gb, loss = cfg.burst_p_bad_to_good, cfg.burst_p_good_to_bad, cfg.loss
        loss_bad, loss_good = cfg.burst_loss_bad, cfg.burst_loss_good
        for dst, u in zip(receivers, draws):
            d = self._nodes[dst]
            link = (src, dst)
            bad = u[0] >= p_bg if self._bad[link] else u[0] < p_gb
            self._bad[link] = bad
            if overlapping and any(o.src == dst or self._in_range(o.src, dst) for o in overlapping):
                d.counts["lost_collision"] += 1
            elif u[1] < loss:
                d.counts["lost_independent"] += 1
            elif u[2] < (loss_bad if bad else loss_good):
                d.counts["lost_burst"] += 1
            else:
                heard += 1
                d.rx_ok.append(True)
                self._reassemble(dst, frame, t)
                continue
            d.rx_ok.append(False)
        if in_range:
            sender.tx_frac.append(heard / in_range)
        sender.queue.popleft()
        sender.ifs_until_s = t + ifs_s(len(frame.chunk), cfg)
        self._start_access(src, t)

    def _reassemble(self, dst: int, frame: _Frame, t: float) -> None:
        key = (dst, frame.src)
        if frame.count == 1:  # a whole message (the usual case): no table to consult
            payload = frame.chunk
        else:
            st = self._rx.get(key)
            if frame.index == 0:
                parts = [frame.chunk]
            elif st is not None and st[0] == frame.msg_seq and len(st[1]) == frame.index:
                parts = st[1]
                parts.append(frame.chunk)
            else:  # a fragment before this one was lost: the message is lost
                self._rx.pop(key, None)
                return
            if len(parts) < frame.count:
                self._rx[key] = (frame.msg_seq, parts)
                return
            payload = b"".join(parts)
        self._rx.pop(key, None)  # a whole message replaces any partial one
        self._nodes[dst].counts["delivered"] += 1
        self._out.append(Delivery(dst, frame.src, payload, frame.t_sent_s, t))
