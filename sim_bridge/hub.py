"""Radio hub: one UDP socket per radio node around the pure :class:`~sim_bridge.radio.RadioMedium`.

The same class serves the bridge's hosted radio (driven by simulated time, lockstep or real
time) and the stand-alone ``sim-bridge radio`` (driven by the wall clock). The hub never
reads a clock: callers pass times in seconds on the medium's time line.

Per cycle a caller does, in this order::

    hub.read()          # take every waiting datagram, cut it into MAVLink frames, buffer them
    hub.submit(t_s)     # put the buffered frames on the air at t_s, ordered by node then arrival
    hub.deliver(t_s)    # write every delivery due by t_s to its destination, RADIO_STATUS at 1 Hz

Ordering frames by node before submitting makes a lockstep run independent of the order
in which datagrams from different processes happened to arrive within a tick.

Lockstep (``lockstep = True``, set by the bridge): two kinds of traffic are timed by the
wall clock, not by a tick, and would land on whichever tick was being waited on when
they arrived (and shift every random backoff drawn after them):

* a companion's HEARTBEAT in ``MAV_STATE_BOOT``: sent before its first state (presence, so
  this hub learns its address). It teaches the peer but is not put on the air
  (``counters.boot_heartbeats``).
* the ground station's frames. With ``gcs_lockstep`` the ground station is part of the
  lockstep: after every tick's deliveries to it the hub sends it a TIMESYNC request
  (tc1 = 0, ts1 = the tick's simulated time in ns, from the radio, sysid 51, signed with
  the run's key when there is one), and the bridge waits (:attr:`gcs_awaiting`) for its
  TIMESYNC answer (tc1 != 0, the same ts1) before the tick's frames go on the air. So
  what the ground station sends in answer to a tick's deliveries goes on the air at that
  tick. The answer itself is not put on the air.

Every frame put on the air, every RADIO_STATUS and every WIND_COV (:meth:`RadioHub.send_wind`:
the wind the simulator applies, from each vehicle's simulated flight controller straight to
the ground station, never on the air) is appended to the tlog with the timestamp
``time_anchor_s + t_s`` (UNIX seconds), so mavlogdump shows wall-clock-like times.

Hostile input. The hub is the ether: it forwards frames as bytes and needs no key. Like a
MAVLink-framing radio it puts on the air only whole frames with a common.xml message id and
a good CRC (:func:`mavio.guard.frame_problem`); the rest is dropped and counted by reason in
``counters.frames_dropped``, as is anything beyond ``max_pending_per_node`` frames from one
node between two submits (a flood cannot grow memory). A ``udpin`` socket learns its peer
(where deliveries go) only from a datagram holding a valid frame from that node's sysid
(any sysid on the ground-station socket) and, with a ``signer``, a correctly signed one, so
garbage or forged datagrams cannot redirect a node's deliveries.

RADIO_STATUS is the modem's report to the host it is wired to: it never goes on the air.
The hub emits each node's own (:meth:`RadioHub.send_status`, straight to that node's socket)
and drops every RADIO_STATUS that arrives from a node or the ground station, whatever its
ids or signature (``counters.frames_dropped["radio_status"]``). So a RADIO_STATUS that
reaches a node from its hub socket is that node's own modem's, and a companion accepts an
unsigned one from there only (:meth:`mavio.link.Link.restrict_unsigned_to_modem`): nobody
without the key can slow a signed fleet's broadcasts (docs/protocol.md, Signing).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

from mavio import guard
from mavio.link import (GCS_SYSID, MAV_COMP_ID_AUTOPILOT1, MAV_COMP_ID_TELEMETRY_RADIO, RADIO_SYSID, mavlink2,
                        pack_datagrams)
from mavio.tlog import TlogWriter

from .radio import RadioMedium
from .udp import MAVLINK2_STX, UdpEndpoint, frame_header, split_frames

GCS_NODE = GCS_SYSID  # the ground station's node id on the medium
SYSID_WINDOW = 200  # datagrams of one sysid over which its senders' alternations are counted
SYSID_SWITCHES = 4  # alternations between two senders of one sysid in the window: a duplicate
MAX_DELIVERY_DATAGRAM = 1400  # bytes: frames due together to one node share datagrams up to this
MAX_PENDING_PER_NODE = 512  # frames buffered per node between two submits
FLOOD = "flood"  # frames_dropped reason: over max_pending_per_node
# frames_dropped reason: a RADIO_STATUS from a node or the ground station. It describes the
# modem its sender is wired to and never goes on the air (docs/protocol.md, Signing)
MODEM_ONLY = "radio_status"
MSG_HEARTBEAT, MSG_RADIO_STATUS, MSG_TIMESYNC = 0, 109, 111


def is_boot_heartbeat(frame: bytes) -> bool:
    """A HEARTBEAT whose system_status is MAV_STATE_BOOT (a companion before its first state)."""
    if frame_header(frame)[2] != MSG_HEARTBEAT:
        return False
    start = 10 if frame[0] == MAVLINK2_STX else 6
    payload = frame[start:start + frame[1]]
    status = payload[7] if len(payload) > 7 else 0  # MAVLink 2 trims trailing zero bytes
    return status == mavlink2.MAV_STATE_BOOT


def timesync_fields(frame: bytes) -> tuple[int, int] | None:
    """(tc1, ts1) of a TIMESYNC frame, None for any other message."""
    if frame_header(frame)[2] != MSG_TIMESYNC:
        return None
    start = 10 if frame[0] == MAVLINK2_STX else 6
    payload = frame[start:start + frame[1]].ljust(16, b"\0")
    return int.from_bytes(payload[0:8], "little", signed=True), int.from_bytes(payload[8:16], "little", signed=True)


@dataclass
class HubCounters:
    frames_in: int = 0  # frames cut from received datagrams
    frames_on_air: int = 0  # frames the medium accepted
    frames_refused: int = 0  # frames the medium refused (queue full, oversize)
    frames_muted: int = 0  # frames of a silent node ([[faults]] radio-silent, companion-lost)
    garbage_bytes: int = 0  # bytes outside any MAVLink frame
    deliveries: int = 0  # frames written to a destination socket
    status_sent: int = 0
    frames_dropped: dict = field(default_factory=dict)  # reason (mavio.guard, "flood", "radio_status") -> frames
    peers_refused: int = 0  # udpin datagrams whose sender was not learnt as the node's peer
    warnings: int = 0  # STATUSTEXT warnings the radio sent (e.g. radio.tlog write failed)
    boot_heartbeats: int = 0  # lockstep: companions' HEARTBEATs before their first state, not put on the air
    gcs_syncs: int = 0  # gcs_lockstep: TIMESYNC requests sent to the ground station
    gcs_sync_repeats: int = 0  # ... of them sent again: unanswered for GCS_SYNC_REPEAT_S
    gcs_answers: int = 0  # ... and the answers that matched
    wind_sent: int = 0  # WIND_COV frames sent to the ground station (send_wind)
    duplicate_sysids: dict = field(default_factory=dict)  # sysid -> the senders seen sending as it (SysidWatch)


class SysidWatch:
    """Which sender (node, address) sends as which vehicle sysid: every node has its own
    socket and each companion its own address, so one sysid from two senders whose datagrams
    keep alternating (``SYSID_SWITCHES`` times within its last ``SYSID_WINDOW`` datagrams; a
    restarted companion, with a new address, switches once) is two nodes claiming one vehicle
    (docs/protocol.md, Duplicate sysids). Pure: fed by :meth:`RadioHub.read`."""

    def __init__(self):
        self._last: dict[int, tuple] = {}  # sysid -> the sender of its last datagram
        self._switches: dict[int, list[int]] = {}  # sysid -> datagram counts at each alternation
        self._count: dict[int, int] = {}
        self._senders: dict[int, dict[tuple, int]] = {}  # sysid -> sender -> datagrams
        self.flagged: dict[int, str] = {}

    def on_datagram(self, sysid: int, sender: tuple) -> str | None:
        """A datagram holding frames of ``sysid`` from ``sender`` (node, address); returns
        the description when this makes ``sysid`` a duplicate (once)."""
        k = self._count[sysid] = self._count.get(sysid, 0) + 1
        senders = self._senders.setdefault(sysid, {})
        senders[sender] = senders.get(sender, 0) + 1
        last = self._last.get(sysid)
        self._last[sysid] = sender
        sw = self._switches.setdefault(sysid, [])
        if last is not None and last != sender:
            sw.append(k)
        while sw and k - sw[0] > SYSID_WINDOW:
            sw.pop(0)
        if len(sw) >= SYSID_SWITCHES and sysid not in self.flagged:
            who = [f"node {n} from {a[0]}:{a[1]}" if a else f"node {n}" for (n, a) in
                   sorted(senders, key=lambda x: -senders[x])[:2]]
            self.flagged[sysid] = f"duplicate sysid {sysid}: {' and '.join(who)} both send as vehicle {sysid}"
            return self.flagged[sysid]
        return None


class RadioHub:
    """UDP front end of a radio medium. ``endpoints`` maps node id -> open endpoint; every
    node id must be on ``medium``. ``tlog`` may be None (no log)."""

    def __init__(self, medium: RadioMedium, endpoints: Mapping[int, UdpEndpoint],
                 tlog: TlogWriter | None, time_anchor_s: float, status_period_s: float = 1.0,
                 signer=None, max_pending_per_node: int = MAX_PENDING_PER_NODE):
        self.medium = medium
        self.endpoints = dict(endpoints)
        self._fds = {node: ep.fileno() for node, ep in self.endpoints.items()}  # (a socket's is fixed)
        self.tlog = tlog
        self.time_anchor_s = float(time_anchor_s)
        self.status_period_s = float(status_period_s)
        self.counters = HubCounters()
        self.muted: set[int] = set()  # nodes whose frames never go on the air (faults)
        self._pending: list[tuple[int, int, bytes]] = []  # (node, arrival, frame)
        self._pending_by_node: dict[int, int] = {}
        self.max_pending_per_node = int(max_pending_per_node)
        self.signer = signer  # mavio.signing.Signer: authenticates peers only, forwards everything
        self._arrival = 0
        self._next_status_s = 0.0
        # one encoder per node: each node's own radio numbers its RADIO_STATUS frames
        self._status_mav = {n: mavlink2.MAVLink(None, srcSystem=RADIO_SYSID,
                                                srcComponent=MAV_COMP_ID_TELEMETRY_RADIO)
                            for n in self.endpoints}
        self.lockstep = False  # see the module docstring
        # nodes whose deliveries wait for release() (the bridge's vehicles: each node's radio
        # datagram goes out right before its state, so its companion wakes once for both)
        self.hold_nodes: frozenset = frozenset()
        self._held_out: dict[int, list[bytes]] = {}  # node -> frames delivered, not yet released
        self.gcs_lockstep = False
        self.gcs_awaiting: int | None = None  # ts1 (ns) of the TIMESYNC request not answered yet
        self._gcs_sent_mark = 0
        self._sync_mav: Any = None
        self._wind_mav: dict = {}  # sysid -> encoder of that vehicle's simulated FC (send_wind)
        self._wind_signer: Any = None
        self.sysids = SysidWatch()  # two senders claiming one vehicle
        self.on_duplicate: Any = None  # called with the text when a sysid gets a second sender (the log)

    # -- sockets
    def fds(self) -> list[int]:
        return [ep.fileno() for ep in self.endpoints.values()]

    def read(self, ready=None) -> int:
        """Buffer every frame waiting on every socket (only those whose descriptor is in
        ``ready``, when given: a caller that polled knows the rest are empty); returns the
        number of frames."""
        n = 0
        drops = self.counters.frames_dropped
        for node, ep in self.endpoints.items():
            if ready is not None and self._fds[node] not in ready:
                continue
            for data, addr in ep.recv_from_all():
                frames, skipped = split_frames(data)
                self.counters.garbage_bytes += skipped
                peer_ok, learns = False, ep.mode == "in"
                claimed = None
                for f in frames:
                    problem = guard.frame_problem(f)
                    if problem is not None:
                        guard.count(drops, problem)
                        continue
                    sysid, _, msgid = frame_header(f)
                    if msgid == MSG_RADIO_STATUS:  # the modem's own, never on the air
                        guard.count(drops, MODEM_ONLY)
                        continue
                    if claimed is None and node != GCS_NODE:
                        claimed = sysid
                        self._watch_sysid(claimed, node, addr)
                    if self.lockstep and self._held_back(node, f):
                        peer_ok = peer_ok or (learns and self._authentic(node, f))
                        continue
                    queued = self._pending_by_node.get(node, 0)
                    if queued >= self.max_pending_per_node:
                        guard.count(drops, FLOOD)
                        continue
                    self._pending_by_node[node] = queued + 1
                    self._pending.append((node, self._arrival, f))
                    self._arrival += 1
                    n += 1
                    peer_ok = peer_ok or (learns and self._authentic(node, f))
                if learns:
                    if peer_ok:
                        ep.learn(addr)
                    elif addr != ep.peer:
                        self.counters.peers_refused += 1
        self.counters.frames_in += n
        return n

    def _watch_sysid(self, sysid: int, node: int, addr) -> None:
        if not 1 <= sysid <= 250 or sysid == RADIO_SYSID:
            return
        text = self.sysids.on_datagram(sysid, (node, tuple(addr) if addr else None))
        if text is not None:
            self.counters.duplicate_sysids[sysid] = text
            if self.on_duplicate is not None:
                self.on_duplicate(text)
            self.warn(text, severity=mavlink2.MAV_SEVERITY_ERROR)

    def _held_back(self, node: int, frame: bytes) -> bool:
        """Lockstep: a frame timed by the wall clock that does not go on the air (module
        docstring): a companion's boot HEARTBEAT, the ground station's TIMESYNC answer."""
        if node == GCS_NODE:
            if not self.gcs_lockstep:
                return False
            ts = timesync_fields(frame)
            if ts is None or ts[0] == 0:
                return False
            if ts[1] == self.gcs_awaiting and (self.signer is None or self._authentic(node, frame)):
                self.gcs_awaiting = None
                self.counters.gcs_answers += 1
            return True
        if is_boot_heartbeat(frame):
            self.counters.boot_heartbeats += 1
            return True
        return False

    def _authentic(self, node: int, frame: bytes) -> bool:
        """May this frame's sender become ``node``'s peer? Its sysid is the node's (any on the
        ground-station socket) and, with a signer, it is signed with the key and new."""
        sysid, _, _ = frame_header(frame)
        if node != GCS_NODE and sysid != node:
            return False
        if self.signer is None:
            return True
        return frame[0] == 0xFD and bool(frame[2] & 0x01) and self.signer.check_frame(frame) is None

    @property
    def pending(self) -> int:
        return len(self._pending)

    def drop_pending(self) -> int:
        """Forget the buffered frames (e.g. traffic from before a run starts); returns how many."""
        n = len(self._pending)
        self._pending = []
        self._pending_by_node.clear()
        return n

    def submit(self, t_s: float) -> int:
        """Put the buffered frames on the air at ``t_s`` (node order, then arrival order)."""
        if not self._pending:
            return 0
        batch = sorted(self._pending)
        self._pending = []
        self._pending_by_node.clear()
        accepted = 0
        for node, _, frame in batch:
            if node in self.muted:
                self.counters.frames_muted += 1
            elif self.medium.send(node, frame, t_s):
                accepted += 1
                self._log(frame, t_s)
            else:
                self.counters.frames_refused += 1
        self.counters.frames_on_air += accepted
        return accepted

    def deliver(self, t_s: float) -> int:
        """Write the deliveries due by ``t_s``; send RADIO_STATUS to every node when due.
        The frames due to one node go out together, in time order, as few datagrams as
        ``MAX_DELIVERY_DATAGRAM`` allows: one wake-up of the receiver, not one per frame.
        Those due to a node of :attr:`hold_nodes` wait for :meth:`release` instead (they
        are counted when released). Returns the frames written."""
        n = 0
        by_dst: dict[int, list[bytes]] = {}
        for d in self.medium.poll(t_s):
            by_dst.setdefault(d.dst, []).append(d.payload)
        for dst, frames in by_dst.items():
            if dst in self.hold_nodes:
                self._held_out.setdefault(dst, []).extend(frames)
                continue
            ep = self.endpoints.get(dst)
            if ep is not None:
                n += send_frames(ep, frames)
        self.counters.deliveries += n
        if t_s + 1e-9 >= self._next_status_s:
            self.send_status(t_s)
            while self._next_status_s <= t_s + 1e-9:
                self._next_status_s += self.status_period_s
        if self.gcs_lockstep:
            self._sync_gcs(t_s)
        return n

    def release(self, node: int) -> int:
        """Write what :meth:`deliver` held for ``node`` (as deliver would have); returns the
        frames written."""
        frames = self._held_out.pop(node, None)
        ep = self.endpoints.get(node)
        if not frames or ep is None:
            return 0
        n = send_frames(ep, frames)
        self.counters.deliveries += n
        return n

    def release_all(self) -> int:
        """:meth:`release` every node that has something held, in node order."""
        return sum(self.release(node) for node in sorted(self._held_out))

    def _radio_frame(self, build) -> bytes:
        """One frame from the radio itself (sysid 51, compid 68: TIMESYNC, STATUSTEXT) built by
        ``build(mav)``, signed with the run's key (link id 51) when the hub has one, so a
        ground station that checks signatures keeps it. One encoder and signer: one stream."""
        if self._sync_mav is None:
            self._sync_mav = mavlink2.MAVLink(None, srcSystem=RADIO_SYSID, srcComponent=MAV_COMP_ID_TELEMETRY_RADIO)
            if self.signer is not None:
                from mavio.signing import Signer

                self._sync_signer = Signer(self.signer.key, link_id=RADIO_SYSID)
                self._sync_signer.attach(self._sync_mav)
        mav = self._sync_mav
        if self.signer is not None:
            self._sync_signer.stamp(mav)  # signature timestamps follow the wall clock, never backwards
        frame = bytes(build(mav).pack(mav))
        mav.seq = (mav.seq + 1) % 256
        return frame

    def _sync_gcs(self, t_s: float) -> None:
        """gcs_lockstep: a TIMESYNC request after whatever this tick sent the ground station."""
        ep = self.endpoints.get(GCS_NODE)
        if ep is None or ep.sent == self._gcs_sent_mark:
            return
        ts1 = int(round(t_s * 1e9))
        frame = self._radio_frame(lambda mav: mav.timesync_encode(0, ts1))
        if ep.send(frame):
            self.gcs_awaiting = ts1
            self.counters.gcs_syncs += 1
        self._gcs_sent_mark = ep.sent

    def repeat_gcs_sync(self) -> None:
        """gcs_lockstep: the unanswered TIMESYNC request once more (the same ts1): a ground
        station that was not listening yet when it went out, or lost it, can still answer."""
        ep = self.endpoints.get(GCS_NODE)
        ts1 = self.gcs_awaiting
        if ep is None or ts1 is None:
            return
        if ep.send(self._radio_frame(lambda mav: mav.timesync_encode(0, ts1))):
            self.counters.gcs_sync_repeats += 1
        self._gcs_sent_mark = ep.sent

    def send_wind(self, t_s: float, winds) -> int:
        """WIND_COV (231) to the ground-station node, one per vehicle, from its simulated
        flight controller (sysid i, compid 1): the wind the simulator applies to it.
        ``winds`` maps sysid -> (north, east, down m/s, horizontal and vertical variability
        m/s (1-STD: the gusts' standard deviation), height m). Not on the air (the medium
        never sees it); signed with the run's key (link id 51) when the hub has one;
        logged. Returns the frames sent."""
        ep = self.endpoints.get(GCS_NODE)
        if ep is None:
            return 0
        if self.signer is not None and self._wind_signer is None:
            from mavio.signing import Signer

            self._wind_signer = Signer(self.signer.key, link_id=RADIO_SYSID)
        frames = []
        for sysid, (wn, we, wd, var_h, var_v, alt) in sorted(winds.items()):
            mav = self._wind_mav.get(sysid)
            if mav is None:
                mav = self._wind_mav[sysid] = mavlink2.MAVLink(None, srcSystem=sysid,
                                                               srcComponent=MAV_COMP_ID_AUTOPILOT1)
                if self._wind_signer is not None:
                    self._wind_signer.attach(mav)
            if self._wind_signer is not None:
                self._wind_signer.stamp(mav)
            msg = mav.wind_cov_encode(int(round(t_s * 1e6)), wn, we, wd, var_h, var_v, alt, 0.0, 0.0)
            frame = bytes(msg.pack(mav))
            mav.seq = (mav.seq + 1) % 256
            frames.append(frame)
            self._log(frame, t_s)
        self.counters.wind_sent += len(frames)
        return send_frames(ep, frames)

    def send_status(self, t_s: float) -> None:
        for node, ep in self.endpoints.items():
            mav = self._status_mav[node]
            msg = mav.radio_status_encode(**self.medium.status(node).mavlink_fields())
            frame = bytes(msg.pack(mav))
            mav.seq = (mav.seq + 1) % 256
            ep.send(frame)
            self._log(frame, t_s)
            self.counters.status_sent += 1

    def warn(self, text: str, t_s: float | None = None, severity: int = mavlink2.MAV_SEVERITY_WARNING) -> None:
        """A STATUSTEXT (WARNING) from the radio to every node and the ground station, e.g.
        the tlog's disk is full; a ``text`` longer than 50 characters goes in chunks; signed
        like the radio's TIMESYNC (:meth:`_radio_frame`)."""
        data = text.encode("ascii", "replace")[:50 * 4]
        chunks = [data[k:k + 50] for k in range(0, len(data), 50)] or [b""]
        chunk_id = 0
        if len(chunks) > 1:
            chunk_id = self.counters.warnings % 65535 + 1
            if len(chunks[-1]) == 50:
                chunks.append(b"")
        frames = [self._radio_frame(lambda mav, c=c, k=k: mav.statustext_encode(severity, c, chunk_id, k))
                  for k, c in enumerate(chunks)]
        for ep in self.endpoints.values():
            for frame in frames:
                ep.send(frame)
        self.counters.warnings += 1

    def set_position(self, node: int, xyz_m, t_s: float | None = None) -> None:
        self.medium.set_position(node, xyz_m, t_s)

    # -- bookkeeping
    def _log(self, frame: bytes, t_s: float) -> None:
        if self.tlog is not None:
            self.tlog.write(frame, self.time_anchor_s + t_s)

    def flush(self) -> None:
        if self.tlog is not None:
            self.tlog.flush()

    def maybe_flush(self) -> None:
        """Flush the tlog if its flush period has passed (call at least once a second)."""
        if self.tlog is not None:
            self.tlog.maybe_flush()

    def stats(self) -> dict:
        """Hub counters and, per node, the medium's status and the socket counters."""
        nodes = {}
        for node, ep in self.endpoints.items():
            st = self.medium.status(node)
            nodes[str(node)] = {
                **{k: getattr(st, k) for k in st.__dataclass_fields__},
                "url": ep.url, "peer": list(ep.peer) if ep.peer else None,
                "datagrams_in": ep.received, "datagrams_out": ep.sent,
                "undeliverable": ep.undeliverable, "send_errors": ep.send_errors,
            }
        return {**self.counters.__dict__, "tlog_records": self.tlog.records if self.tlog else 0,
                "nodes": nodes}

    def close(self) -> None:
        if self.tlog is not None:
            self.tlog.close()
        for ep in self.endpoints.values():
            ep.close()


def send_frames(ep: UdpEndpoint, frames: list[bytes], limit: int = MAX_DELIVERY_DATAGRAM) -> int:
    """Send ``frames`` (in order) to ``ep`` packed into datagrams of at most ``limit`` bytes
    (a longer frame goes alone); returns the number of frames in datagrams that were sent."""
    return sum(len(group) for group in pack_datagrams(frames, limit) if ep.send(b"".join(group)))
