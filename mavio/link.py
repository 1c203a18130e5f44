"""MAVLink 2 links from pymavlink connection strings.

``open_link(url, sysid, compid)`` accepts pymavlink's strings (``udpin:HOST:PORT``,
``udpout:HOST:PORT``, ``tcp:HOST:PORT``, ``tcpin:``, serial ``DEVICE,BAUD`` or
``DEVICE`` with ``baud=``) and returns a :class:`Link`. Apps open links in their
``main`` and pass them to the objects that use them, never in constructors.
"""

from __future__ import annotations

import errno
import os
import select
import socket
import struct
import sys
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import Any, Callable

os.environ.setdefault("MAVLINK20", "1")  # MAVLink 2 framing everywhere

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from flightcore.errors import QuadformationError, RunError, UsageError  # noqa: E402

from . import fastpath, guard  # noqa: E402
from .signing import Signer  # noqa: E402
from . import serialport  # noqa: E402

MAV_COMP_ID_AUTOPILOT1 = mavlink2.MAV_COMP_ID_AUTOPILOT1
MAV_COMP_ID_ONBOARD_COMPUTER = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER
MAV_COMP_ID_TELEMETRY_RADIO = mavlink2.MAV_COMP_ID_TELEMETRY_RADIO
GCS_SYSID = 255
# the kernel's receive time of a datagram (struct timespec, CLOCK_REALTIME); Linux only
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform.startswith("linux") else None)
DEFAULT_BAUD = 57600  # bit/s of a serial connection string that gives none (DEVICE without ,BAUD)
RADIO_SYSID = 51  # SiK-style radios report RADIO_STATUS as sysid '3' (51)


class LinkError(QuadformationError, OSError):
    """A connection string could not be opened; the message names it. Raised as one of:"""


class LinkAddressError(LinkError, UsageError):
    """The connection string is malformed (a usage error)."""


class LinkOpenError(LinkError, RunError):
    """The connection string is well formed but cannot be opened now: its port is taken, its
    device absent or busy (a run failure)."""


class LinkInUseError(LinkOpenError):
    """A UDP port this link would listen on is held by another process."""


@dataclass
class LinkCounters:
    received: int = 0
    bad_frames: int = 0
    sent: int = 0
    by_type: dict = field(default_factory=dict)
    drops: dict = field(default_factory=dict)  # reason (mavio.guard.REASONS) -> frames dropped
    peers_refused: int = 0  # udpin datagrams without a valid frame: their sender was not learnt
    screened: int = 0  # frames dropped unchecked: their reader had no use for them (Link.set_screen)


class _Gather:
    """Stands in for a connection's ``file`` inside :meth:`Link.batch`: collects frames."""

    __slots__ = ("parts",)

    def __init__(self):
        self.parts: list[bytes] = []

    def write(self, buf) -> None:
        self.parts.append(bytes(buf))


_FIELD_CLASSES = frozenset(c for c in fastpath.HOT_MESSAGES if fastpath.covers_fields(c))  # what send_fields packs


class _Batch:
    """:meth:`Link.batch`: a serial connection is corked, a UDP one writes to a
    :class:`_Gather` whose frames go out, in datagrams of at most ``MAX_BATCH_DATAGRAM``
    bytes, when the block ends (frames sent before an exception inside go out too)."""

    __slots__ = ("link", "cork", "saved", "gather")

    def __init__(self, link: "Link"):
        self.link = link
        self.cork = None
        self.gather: _Gather | None = None

    def __enter__(self) -> None:
        link = self.link
        cork = getattr(link.conn, "cork", None)
        if cork is not None:
            cork(True)
            self.cork = cork
        elif isinstance(link.conn, mavutil.mavudp) and not isinstance(link.mav.file, _Gather):
            self.saved = link.mav.file
            self.gather = link.mav.file = _Gather()
        # else: not UDP, or already inside a batch

    def __exit__(self, *exc) -> None:
        if self.cork is not None:
            self.cork(False)
        elif self.gather is not None:
            link = self.link
            link.mav.file = self.saved
            for group in pack_datagrams(self.gather.parts, link.MAX_BATCH_DATAGRAM):
                link.conn.write(b"".join(group))


class Link:
    """A MAVLink 2 endpoint: ``send(msg)``, ``recv(timeout_s)`` and raw-frame access.

    With ``whole_datagrams`` (UDP links only) every datagram is parsed on its own: a frame
    cut at a datagram's end is dropped (counted in ``bad_frames``) instead of swallowing
    the start of the next datagram, so one garbage datagram costs no valid frame. A
    ``udpin`` link in that mode learns a peer (where it sends) only from a datagram that
    held a valid frame (signed, when signing is on), at most ``MAX_UDP_PEERS`` of them.

    Unknown message ids and undecodable frames are dropped and counted by reason in
    ``counters.drops`` (:mod:`mavio.guard`); :meth:`enable_signing` signs and verifies.
    """

    MAX_UDP_PEERS = 4
    MAX_BATCH_DATAGRAM = 1400  # bytes: a UDP batch longer than this goes out in several datagrams

    def __init__(self, conn, url: str, whole_datagrams: bool = False):
        self.conn = conn
        self.url = url
        self.mav = conn.mav
        self.counters = LinkCounters()
        self.whole_datagrams = bool(whole_datagrams) and isinstance(conn, mavutil.mavudp)
        self._queue: deque = deque()
        self.signer: Signer | None = None  # set by enable_signing()
        self._from = None  # sender of the datagram being parsed (udpin)
        self._rx_stamps = False  # enable_rx_timestamps(): recvmsg with SO_TIMESTAMPNS
        self._rx_time: float | None = None  # kernel receive time of the datagram being parsed
        self._lean: frozenset = frozenset()  # message ids decoded as LeanMessage (set_lean)
        self._direct: frozenset = frozenset()  # message ids handed to _take as they are parsed (set_direct)
        self._take: Callable[[int, int, int, Any], bool] | None = None
        self._took_good = False  # a frame of the datagram being parsed went to _take, genuine
        self._screened: frozenset = frozenset()  # message ids shown to _wanted before any check (set_screen)
        self._wanted: Callable[[bytes], bool] | None = None
        self._modem_only = False  # restrict_unsigned_to_modem()
        self._modem_addr: tuple | None = None  # udpout: the address the link sends to (the modem's)
        self._sender = None  # udpout with _modem_only: sender of the datagram being parsed
        guard.harden(conn.mav)
        conn.first_byte = False  # we speak MAVLink 2 only: no protocol switch on a stray byte

    def enable_signing(self, signer) -> None:
        """Sign every frame sent and accept only frames signed with ``signer``'s key
        (:class:`mavio.signing.Signer`; its counters say what was dropped and why)."""
        self.signer = signer
        signer.attach(self.conn.mav)

    def restrict_unsigned_to_modem(self) -> None:
        """Accept the signer's unsigned message ids (RADIO_STATUS: a modem cannot sign) only
        from the modem this link is wired to, never from anywhere else (docs/protocol.md,
        Signing). A serial or TCP link has one peer, its modem: all of its frames are. On a
        UDP link (the emulated radio, whose hub sends each node its own modem's RADIO_STATUS
        from that node's socket and never puts one on the air) only a datagram from the
        address a ``udpout`` link sends to, or from a peer a ``udpin`` link learnt from a
        signed frame; an unsigned RADIO_STATUS in any other datagram is dropped as unsigned
        (``signer.counters.unsigned_not_modem``). Needs :meth:`enable_signing` first, and on
        UDP ``whole_datagrams`` (each datagram's sender is known); ValueError otherwise."""
        if self.signer is None:
            raise ValueError(f"{self.url}: restrict_unsigned_to_modem needs signing on")
        conn = self.conn
        if isinstance(conn, mavutil.mavudp):
            if not self.whole_datagrams:
                raise ValueError(f"{self.url}: restrict_unsigned_to_modem needs a link that parses whole datagrams")
            if not conn.udp_server:
                host, port = conn.destination_addr
                self._modem_addr = (socket.gethostbyname(host), int(port))
            self.signer.from_modem = False  # until a datagram is known to be the modem's
        self._modem_only = True

    def _from_modem(self) -> bool:
        """Did the datagram about to be parsed come from this link's modem? (UDP, modem-only)"""
        if self.conn.udp_server:
            peers = getattr(self, "_peers", None)
            return peers is not None and self._from in peers
        return self._sender is not None and self._sender == self._modem_addr

    def enable_rx_timestamps(self) -> bool:
        """Stamp every message's ``_timestamp`` (pymavlink's receive time, UNIX seconds)
        with the kernel's arrival time of its datagram instead of the time it was parsed,
        so a reader that was busy or descheduled still knows when a frame came. UDP
        ``udpin`` links with ``whole_datagrams`` on Linux; returns whether it is on."""
        conn = self.conn
        if not (self.whole_datagrams and getattr(conn, "udp_server", False) and SO_TIMESTAMPNS is not None):
            return False
        try:
            conn.port.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        except OSError:
            return False
        self._rx_stamps = True
        return True

    def set_lean(self, msgids) -> None:
        """Decode the messages of these ids (hot or decoded ones of :mod:`mavio.fastpath`) as
        :class:`mavio.fastpath.LeanMessage` tuples instead of pymavlink messages: the same
        fields, checks and counters, none of pymavlink's per-message objects, and no
        ``post_message`` bookkeeping for them (the connection's ``messages`` table and loss
        count do not see them). For a reader's hot loop (the bridge's answers, a companion's
        states); its ``_timestamp`` is set as pymavlink sets it."""
        self._lean = fastpath.lean_ids(msgids)  # KeyError: not decoded by the fast path; ValueError: char fields

    def set_direct(self, msgids, take: Callable[[int, int, int, Any], bool] | None) -> None:
        """Hand each message of these ids (:meth:`set_lean` ones; None: none) to
        ``take(msgid, src_system, src_component, fields)`` as its datagram is parsed, with
        the checks and counters :meth:`recv` would apply (``fields``: its declared values in
        order, as :func:`mavio.fastpath.decode_fields` gives them). A message ``take``
        returns True for is handled: it is counted in ``counters`` as received, and never
        queued. For False it is queued as a :class:`mavio.fastpath.LeanMessage`, after the
        messages before it in its datagram. For a reader that files many small messages
        (a companion's neighbour broadcasts) without a message object, a queue and a read
        call each. Whole-datagram links only (ValueError otherwise); what ``take`` raises
        goes out of :meth:`recv`, so it should catch what it can."""
        if take is None:
            self._direct, self._take = frozenset(), None
            return
        if not self.whole_datagrams:
            raise ValueError(f"{self.url}: set_direct needs a link that parses whole datagrams")
        self._direct = fastpath.lean_ids(msgids)
        self._take = take

    def set_screen(self, msgids, wanted: Callable[[bytes], bool] | None) -> None:
        """Show each frame of these message ids (None: none) to ``wanted(frame)`` before
        anything else is done with it: one it returns False for is dropped unchecked (no
        CRC, no signature check, no decode; counted in ``counters.screened`` only). For a
        reader that has no use for some messages it hears all the time (a companion, for
        its neighbours' map positions and link-health reports), so they cost it nothing;
        ``wanted`` reads only the header (and payload bytes) of a frame that may be forged.
        Whole-datagram links only (ValueError otherwise)."""
        if wanted is None:
            self._screened, self._wanted = frozenset(), None
            return
        if not self.whole_datagrams:
            raise ValueError(f"{self.url}: set_screen needs a link that parses whole datagrams")
        self._screened = frozenset(int(i) for i in msgids)
        self._wanted = wanted

    # -- sending
    def send(self, msg) -> None:
        mav = self.mav
        if fastpath.covers(msg) and mav.send_callback is None and self.conn.mav is mav:
            # the hot messages of a lockstep tick: pymavlink's frame, packed without pymavlink
            # (mavio/fastpath.py); what MAVLink.send and the signer's stamping do around it
            signer = getattr(mav, "_mavio_signer", None)
            if signer is not None:
                signer.stamp(mav)
            buf = fastpath.pack_frame(mav, msg)  # (msg keeps its frame as _msgbuf, not pymavlink's header)
            if buf is not None:
                mav.file.write(buf)
                self._count_sent(buf)
                return
        self.conn.mav.send(msg)
        self.counters.sent += 1

    def _count_sent(self, buf: bytes) -> None:
        """What pymavlink's ``MAVLink.send`` counts after a frame (the fast paths write their own)."""
        mav = self.mav
        mav.seq = (mav.seq + 1) % 256
        mav.total_packets_sent += 1
        mav.total_bytes_sent += len(buf)
        self.counters.sent += 1

    def send_fields(self, items) -> None:
        """Send ``items`` (``(message class, field values in the order its *_encode takes
        them)``, ...) as :meth:`batch` would send ``cls(*fields)`` of each: the same frames,
        sequence numbers, counters and writes. For the hot scalar messages
        (:func:`mavio.fastpath.covers_fields`: ATTITUDE, LOCAL_POSITION_NED) no message
        object is built; any other class goes through :meth:`send`."""
        mav = self.mav
        if not (mav.send_callback is None and self.conn.mav is mav
                and all(cls in _FIELD_CLASSES for cls, _ in items)):
            with self.batch():
                for cls, fields in items:
                    self.send(cls(*fields))
            return
        signer = getattr(mav, "_mavio_signer", None)
        frames = []
        for cls, fields in items:
            if signer is not None:
                signer.stamp(mav)
            buf = fastpath.pack_fields(mav, cls, fields)
            frames.append(buf)
            self._count_sent(buf)
        if isinstance(self.conn, mavutil.mavudp) and not isinstance(mav.file, _Gather):
            for group in pack_datagrams(frames, self.MAX_BATCH_DATAGRAM):
                self.conn.write(b"".join(group))
            return
        with self.batch():  # serial (one write), inside a caller's batch, or another link
            for buf in frames:
                mav.file.write(buf)

    def batch(self) -> "_Batch":
        """Messages sent inside (``with link.batch(): ...``) go out in one write: one datagram
        on a UDP link (a receiver wakes once for them all; pymavlink and MAVProxy parse
        several frames per datagram, as ArduPilot sends them), one write on a serial link (a
        pseudo-terminal write costs far more than a UDP send). Other links send each message
        as it comes; a batch inside a batch joins the outer one."""
        return _Batch(self)

    def send_batch(self, msgs) -> None:
        """:meth:`send` each of ``msgs`` inside one :meth:`batch` (a lone message is one write
        anyway, and goes without one)."""
        if len(msgs) == 1:
            self.send(msgs[0])
            return
        with _Batch(self):
            for msg in msgs:
                self.send(msg)

    # -- receiving
    def recv(self, timeout_s: float = 0.0):
        """The next decoded message, or None after ``timeout_s`` (0: do not wait)."""
        if self.whole_datagrams:
            msg = self._recv_datagram(timeout_s)
        else:
            msg = self.conn.recv_match(blocking=timeout_s > 0, timeout=timeout_s if timeout_s > 0 else None)
        if msg is None:
            return None
        if msg.get_type() == "BAD_DATA":
            reason = guard.classify(msg)
            guard.count(self.counters.drops, reason)
            if reason != guard.SIGNATURE:
                self.counters.bad_frames += 1
            return None
        self.counters.received += 1
        t = msg.get_type()
        self.counters.by_type[t] = self.counters.by_type.get(t, 0) + 1
        return msg

    def drain(self, limit: int = 10_000, reads: int | None = None) -> list:
        """Every message already waiting (non-blocking), at most ``limit``. ``reads``: on a link
        that parses whole datagrams, read at most that many datagrams from the socket and leave
        the rest to the caller's next readiness check (reading until the socket has none ends
        with a failed read: a system call and an exception per drain)."""
        out = []
        for _ in range(limit):
            if reads is not None and self.whole_datagrams and not self._queue:
                if reads <= 0:
                    break
                reads -= 1
            m = self.recv(0.0)
            if m is None:
                # pymavlink may hold more parsed frames from the same datagram
                if not self._pending():
                    break
                continue
            out.append(m)
        return out

    def _recv_datagram(self, timeout_s: float):
        if not self._queue:
            if timeout_s > 0:
                select.select([self.fileno()], [], [], timeout_s)
            data = self._read_datagram()
            if data:
                if self._modem_only:
                    self.signer.from_modem = self._from_modem()  # type: ignore[union-attr]
                self._parse_datagram(data)
        return self._queue.popleft() if self._queue else None

    def _read_datagram(self):
        """One datagram; a udpin link notes its sender but does not learn it yet (pymavlink
        would add every sender, garbage included, to the peers it writes to)."""
        conn = self.conn
        if not conn.udp_server and not self._modem_only:
            return conn.recv()
        self._sender = None
        try:
            if self._rx_stamps:
                data, anc, _, self._from = conn.port.recvmsg(mavutil.UDP_MAX_PACKET_LEN, 64)
                self._rx_time = _kernel_time(anc)
            elif conn.udp_server:
                data, self._from = conn.port.recvfrom(mavutil.UDP_MAX_PACKET_LEN)
            else:  # udpout, restrict_unsigned_to_modem: who sent it matters, it teaches nothing
                data, self._sender = conn.port.recvfrom(mavutil.UDP_MAX_PACKET_LEN)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError as exc:  # ICMP errors of earlier sends are reported here
            if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED, errno.ECONNRESET):
                return b""
            raise
        return data

    def _learn_peer(self, addr) -> None:
        conn = self.conn
        peers = getattr(self, "_peers", None)
        if peers is None:
            peers = self._peers = OrderedDict[tuple, bool]()
        elif next(reversed(peers), None) == addr:
            # the newest peer again: nothing to reorder. Only its liveness is refreshed, which
            # matters only with a pymavlink udp_timeout (open_link leaves it at 0: no expiry)
            conn.clients_last_alive[addr] = time.time()
            return
        peers[addr] = True
        peers.move_to_end(addr)
        while len(peers) > self.MAX_UDP_PEERS:
            peers.popitem(last=False)
        conn.clients = set(peers)
        conn.clients_last_alive = {a: time.time() for a in peers}

    def _parse_datagram(self, data) -> None:
        mav = self.conn.mav
        if mav.callback is not None:
            msgs = mav.parse_buffer(data) or []
        elif self._take is not None or self._wanted is not None:
            self._took_good = False
            msgs = self._parse_frames(mav, data, self._lean, self._direct, self._taken, self._screened, self._wants)
        else:
            msgs = self._parse_frames(mav, data, self._lean)
        if mav.buf_len() > 0:  # a frame cut at the datagram's end can never complete
            self.counters.bad_frames += 1
            guard.count(self.counters.drops, guard.TRUNCATED)
            mav.buf = bytearray()
            mav.buf_index = 0
            mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        good = self._took_good
        for m in msgs:
            self._queue.append(m)
            if isinstance(m, fastpath.LeanMessage):  # (no post_message: it sets only the time)
                m._timestamp = self._rx_time if self._rx_time is not None else time.time()
            elif m.get_type() == "BAD_DATA":
                continue
            else:
                self.conn.post_message(m)
                if self._rx_time is not None:
                    m._timestamp = self._rx_time
            good = good or self.signer is None or m.get_signed()
        if self._from is not None:
            if good:
                self._learn_peer(self._from)
            else:
                self.counters.peers_refused += 1
            self._from = None
        self._rx_time = None

    def _taken(self, frame, got) -> bool:
        """Offer :func:`mavio.fastpath.decode_fields`' answer ``got`` for ``frame`` to the
        :meth:`set_direct` reader; True if it took it (counted as :meth:`recv` counts)."""
        msgid, values, head, sig_ok = got
        if not self._take(msgid, head[5], head[6], values):  # type: ignore[misc]
            return False
        c = self.counters
        c.received += 1
        name = fastpath.message_name(msgid)
        c.by_type[name] = c.by_type.get(name, 0) + 1
        if sig_ok or self.signer is None:
            self._took_good = True
        return True

    def _wants(self, frame: bytes) -> bool:
        """The :meth:`set_screen` reader's verdict on ``frame`` (a dropped one is counted)."""
        if self._wanted(frame):  # type: ignore[misc]
            return True
        self.counters.screened += 1
        return False

    @staticmethod
    def _parse_frames(mav, data, lean: frozenset = frozenset(), direct: frozenset = frozenset(),
                      taken: Callable[[bytes, Any], bool] | None = None, screened: frozenset = frozenset(),
                      wants: Callable[[bytes], bool] | None = None) -> list:
        """``mav.parse_buffer(data)``, frame by frame: the hot messages through
        :func:`mavio.fastpath.decode_frame` (:func:`~mavio.fastpath.decode_lean` for the ids
        of :meth:`set_lean`; those of ``direct`` through :func:`~mavio.fastpath.decode_fields`
        to ``taken(frame, fields)``, and kept only if it returns False; those of ``screened``
        only if ``wants(frame)``, before anything is checked), every other whole
        frame through pymavlink on its own (it reads a frame's length from its header as we
        do), and from the first byte that does not start a whole MAVLink 2 frame on, the
        rest through pymavlink."""
        out: list = []
        i, n = 0, len(data)
        while i < n:
            size = fastpath.frame_length(data, i)
            if size == 0 or i + size > n:
                out.extend(mav.parse_buffer(data[i:]) or [])
                break
            frame = data[i:i + size]
            i += size
            msgid = frame[7] | frame[8] << 8 | frame[9] << 16  # (a whole frame: at least 12 bytes)
            if msgid in screened and not wants(frame):  # type: ignore[misc]
                continue
            if msgid in direct:
                got = fastpath.decode_fields(mav, frame)
                if got:
                    if taken(frame, got):  # type: ignore[misc]
                        continue
                    m = fastpath.lean_message(frame, *got)
                else:
                    m = None if got is None else mavlink2.MAVLink_bad_data(bytearray(frame), "Invalid signature")
            elif msgid in lean:
                m = fastpath.decode_lean(mav, frame)
            else:
                m = fastpath.decode_frame(mav, frame)
            if m is not None:
                out.append(m)
                continue
            out.extend(mav.parse_buffer(frame) or [])
            if mav.buf_len() > 0:  # pymavlink read the frame otherwise: let it read the rest too
                out.extend(mav.parse_buffer(data[i:]) or [])
                break
        return out

    def _pending(self) -> bool:
        if self._queue:
            return True
        if self.whole_datagrams:  # each datagram is parsed whole: pymavlink holds no bytes after it
            return False
        stream = getattr(self.conn, "stream_pending", None)  # serial: a whole frame buffered?
        if stream is not None:
            return stream()
        buf = getattr(self.conn.mav, "buf", b"")
        return len(buf) - getattr(self.conn.mav, "buf_index", 0) >= 12

    def pending(self) -> bool:
        """True when pymavlink holds received bytes that may parse into more messages
        (a datagram with several frames): read on before waiting on the descriptor."""
        return self._pending()

    def fileno(self) -> int:
        return self.conn.fd if getattr(self.conn, "fd", None) is not None else self.conn.port.fileno()

    def close(self) -> None:
        try:
            self.conn.close()
        except Exception:  # noqa: BLE001 - closing a dead link must not raise
            pass


RECEIVE_BUFFER_BYTES = 1 << 20  # a burst of hostile datagrams should not push out genuine ones


def enlarge_receive_buffer(sock, size: int = RECEIVE_BUFFER_BYTES) -> None:
    """Ask for a ``size``-byte socket receive buffer (the kernel caps it at rmem_max)."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
    except OSError:  # pragma: no cover - not permitted: keep the default
        pass


def pack_datagrams(frames: list[bytes], limit: int) -> list[list[bytes]]:
    """Whole frames, in order, grouped into datagrams of at most ``limit`` bytes (a longer
    frame goes alone): join each group to send it."""
    out: list[list[bytes]] = []
    size = limit + 1
    for f in frames:
        if size + len(f) > limit:
            out.append([])
            size = 0
        out[-1].append(f)
        size += len(f)
    return out


def _kernel_time(ancillary) -> float | None:
    """The SO_TIMESTAMPNS receive time in ``recvmsg``'s ancillary data, UNIX seconds."""
    for level, kind, data in ancillary:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(data) >= 16:
            sec, nsec = struct.unpack_from("qq", data)
            return sec + nsec * 1e-9
    return None


# pymavlink's socket connection strings, SCHEME:HOST:PORT; the lowest port each takes (0: any free one)
_SOCKET_SCHEMES = {"udpin:": 0, "udp:": 0, "udpout:": 1, "udpbcast:": 1, "tcp:": 1, "tcpin:": 0}
# pymavlink's other connection strings (left to it)
_OTHER_SCHEMES = ("uds:", "unix:", "wsserver:", "ws:", "wss:", "mcast:", "csv:")
# files pymavlink opens as logs (any other path it opens as a serial port)
_LOG_SUFFIXES = ("tlog", "log", "mavlink", "raw", "bin", "px4log")
_FORMS = "udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, a serial DEVICE[,BAUD] or a pyserial URL"


# getaddrinfo failures that say nothing about the name: the resolver could not be asked or
# did not answer (EAI_AGAIN: "Temporary failure in name resolution", no network yet)
_RESOLVER_NOT_READY = frozenset(getattr(socket, name) for name in ("EAI_AGAIN", "EAI_SYSTEM")
                                if hasattr(socket, name))


def check_url(url: str) -> tuple[str, str, int] | None:
    """Refuse (LinkAddressError naming it) a connection string ``open_link`` cannot open as
    written: a socket one whose port is not a number or out of range (pymavlink's udpout
    would only fail at its first send), a ``udpout`` / ``udpbcast`` one whose host does not
    resolve (its every send would fail, and a companion would wait for ever; a resolver that
    cannot answer yet, EAI_AGAIN, is not a refusal), or a string
    that is neither a connection string nor an existing serial device or file. Returns
    (scheme, host, port) of a socket string (scheme ``""`` for pymavlink's bare
    ``HOST:PORT``, a udpin), else None."""
    if url.startswith(_OTHER_SCHEMES) or serialport.parse_serial_url(url) is not None:
        return None  # parse_serial_url raises SerialOpenError for a malformed one (tcp://HOST:PORT)
    scheme = next((s for s in _SOCKET_SCHEMES if url.startswith(s)), None)
    if scheme is None:
        head = url.split(",")[0]
        if os.path.isdir(head):
            raise LinkAddressError(f"connection string {url!r}: {head} is a directory, not a serial device")
        if os.path.isfile(head) and head.rsplit(".", 1)[-1].lower() not in _LOG_SUFFIXES:
            raise LinkAddressError(f"connection string {url!r}: {head} is a regular file, not a serial device "
                                   "(a log to read ends in .tlog, .log, .mavlink, .raw, .bin or .px4log)")
        if os.path.exists(head):
            return None
        if ":" not in url or url.rsplit(".", 1)[-1].lower() in ("mavlink", "log", "raw", "tlog"):
            raise LinkAddressError(f"connection string {url!r} is not one: give {_FORMS} "
                                   f"(no device or file {head!r} exists)")
        scheme = ""  # pymavlink reads HOST:PORT as udpin
    host, sep, port_text = url[len(scheme):].rpartition(":")
    form = f"{scheme or 'udpin:'}HOST:PORT"
    if not sep or not host:
        raise LinkAddressError(f"connection string {url!r} must look like {form}")
    port = url_port(url, port_text, _SOCKET_SCHEMES.get(scheme, 0), LinkAddressError)
    if scheme in ("udpout:", "udpbcast:"):  # pymavlink resolves it only at each send, which then fails silently
        try:
            socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)
        except (socket.gaierror, UnicodeError) as exc:  # (UnicodeError: a label IDNA refuses, too long, empty)
            # no answer yet (a companion started at boot, before the network or its DNS is up)
            # is not a name that does not resolve: pymavlink resolves it again at each send
            if not (isinstance(exc, socket.gaierror) and exc.errno in _RESOLVER_NOT_READY):
                raise LinkAddressError(f"connection string {url!r}: host {host!r} does not resolve "
                                       f"({getattr(exc, 'strerror', None) or exc})") from None
    return scheme, host, port


def not_this_host(host: str, exc: OSError) -> str:
    """Why binding ``host`` failed with EADDRNOTAVAIL, for a user who gave another machine's
    address (a link's ``udpin``, the radio's ``--radio-host``)."""
    return f"{host} is not an address of this host ({exc.strerror}); bind one of its own, or 0.0.0.0 for all"


def url_port(url: str, text: str, low: int, error: type[Exception]) -> int:
    """The port ``text`` of connection string ``url``: a whole number in ``low``..65535, else
    ``error`` naming both (``check_url`` here, ``sim_bridge.udp.parse_udp_url``)."""
    try:
        port = int(text)
    except ValueError:
        raise error(f"connection string {url!r}: port {text!r} is not a number") from None
    if not low <= port <= 65535:
        raise error(f"connection string {url!r}: port {port} must be in {low}..65535")
    return port


def _in_use(url: str, host: str, port: int) -> LinkInUseError:
    return LinkInUseError(f"cannot open connection string {url!r}: UDP port {port} on {host} is in use "
                         "(another process listens there)")


def _bind_exclusive(conn, url: str, host: str, port: int) -> None:
    """Give a pymavlink ``udpin`` connection a socket bound without SO_REUSEADDR.

    pymavlink sets SO_REUSEADDR on its udpin socket, so a second process listening on the
    same port (another companion, or one started while the bridge holds the port) binds it
    too and takes some of the datagrams meant for the first. Its socket is closed and one
    bound to the same address without the option takes its place: that bind fails while
    anyone else holds the port (LinkOpenError "in use"), and with it bound, so does anyone
    else's. (Of two such opens at the same moment, one wins.)"""
    conn.port.close()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind((host, port))  # port 0: a free one, as pymavlink's was
    except OSError as exc:
        sock.close()
        if exc.errno == errno.EADDRINUSE:
            raise _in_use(url, host, port) from None
        raise LinkOpenError(f"cannot open connection string {url!r}: {exc.strerror or exc}") from None
    sock.setblocking(False)
    conn.port = sock
    conn.fd = sock.fileno()


def _binds(scheme: str, input: bool) -> bool:
    """Does pymavlink bind the address of a ``scheme`` string (a udpin: the host must be this
    host's) rather than send or connect to it? (``udp:`` is a udpout with ``input`` False.)"""
    return scheme in ("udpin:", "", "tcpin:") or (scheme == "udp:" and input)


def open_link(url: str, sysid: int, compid: int, baud: int = DEFAULT_BAUD, input: bool = True,
              whole_datagrams: bool = False, signer=None) -> Link:
    """Open ``url`` as a MAVLink 2 link sending as (sysid, compid).

    ``whole_datagrams``: parse each UDP datagram on its own (see :class:`Link`);
    ``signer``: a :class:`mavio.signing.Signer` to sign and verify with (None: unsigned)."""
    if not isinstance(url, str) or not url:
        raise LinkAddressError(f"connection string {url!r} is empty")
    try:
        address = check_url(url)
    except serialport.SerialOpenError as exc:  # a malformed serial string
        raise LinkAddressError(str(exc)) from None
    try:
        # serial devices, pyserial URLs and fd:N (mavio/serialport.py); the rest is pymavlink's
        conn = serialport.mavlink_serial(url, sysid, compid, baud)
        if conn is None:
            conn = mavutil.mavlink_connection(url, source_system=sysid, source_component=compid,
                                              baud=baud, input=input, autoreconnect=True, dialect="common")
    except serialport.SerialOpenError as exc:  # well formed, but the port cannot be opened
        raise LinkOpenError(str(exc)) from None
    except socket.gaierror as exc:  # a host name that does not resolve
        raise LinkAddressError(f"cannot open connection string {url!r}: {exc}") from exc
    except OSError as exc:  # a port in use, a host that refuses
        if exc.errno == errno.EADDRINUSE and address is not None:
            raise _in_use(url, address[1], address[2]) from None
        if exc.errno == errno.EADDRNOTAVAIL and address is not None and _binds(address[0], input):
            # udpin on another machine's address (a tcp: connect's EADDRNOTAVAIL is this host's
            # own trouble, no local ports left: a run failure with the system's words)
            raise LinkAddressError(f"cannot open connection string {url!r}: {not_this_host(address[1], exc)}") from None
        raise LinkOpenError(f"cannot open connection string {url!r}: {exc}") from exc
    except Exception as exc:  # pymavlink raises many types for a malformed string
        raise LinkAddressError(f"cannot open connection string {url!r}: {exc}") from exc
    conn.mav.robust_parsing = True
    if isinstance(conn, mavutil.mavudp):
        if conn.udp_server and address is not None:
            _bind_exclusive(conn, url, address[1], address[2])
        enlarge_receive_buffer(conn.port)
    link = Link(conn, url, whole_datagrams=whole_datagrams)
    if signer is not None:
        link.enable_signing(signer)
    return link
