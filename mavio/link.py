"""MAVLink 2 links from pymavlink connection strings.

``open_link(url, sysid, compid)`` accepts pymavlink's strings (``udpin:HOST:PORT``,
``udpout:HOST:PORT``, ``tcp:HOST:PORT``, ``tcpin:``, serial ``DEVICE,BAUD`` or
``DEVICE`` with ``baud=``) and returns a :class:`Link`. Apps open links in their
``main`` and pass them to the objects that use them, never in constructors.
"""

from __future__ import annotations

import os
import select
from collections import deque
from dataclasses import dataclass, field

os.environ.setdefault("MAVLINK20", "1")  # MAVLink 2 framing everywhere

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

MAV_COMP_ID_AUTOPILOT1 = mavlink2.MAV_COMP_ID_AUTOPILOT1
MAV_COMP_ID_ONBOARD_COMPUTER = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER
MAV_COMP_ID_TELEMETRY_RADIO = mavlink2.MAV_COMP_ID_TELEMETRY_RADIO
GCS_SYSID = 255
RADIO_SYSID = 51  # SiK-style radios report RADIO_STATUS as sysid '3' (51)


class LinkError(OSError):
    """A connection string could not be opened; the message names it."""


@dataclass
class LinkCounters:
    received: int = 0
    bad_frames: int = 0
    sent: int = 0
    by_type: dict = field(default_factory=dict)


class Link:
    """A MAVLink 2 endpoint: ``send(msg)``, ``recv(timeout_s)`` and raw-frame access.

    With ``whole_datagrams`` (UDP links only) every datagram is parsed on its own: a frame
    cut at a datagram's end is dropped (counted in ``bad_frames``) instead of swallowing
    the start of the next datagram, so one garbage datagram costs no valid frame.
    """

    def __init__(self, conn, url: str, whole_datagrams: bool = False):
        self.conn = conn
        self.url = url
        self.mav = conn.mav
        self.counters = LinkCounters()
        self.whole_datagrams = bool(whole_datagrams) and isinstance(conn, mavutil.mavudp)
        self._queue: deque = deque()

    # -- sending
    def send(self, msg) -> None:
        self.conn.mav.send(msg)
        self.counters.sent += 1

    def write_raw(self, frame: bytes) -> None:
        self.conn.write(frame)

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
            self.counters.bad_frames += 1
            return None
        self.counters.received += 1
        t = msg.get_type()
        self.counters.by_type[t] = self.counters.by_type.get(t, 0) + 1
        return msg

    def drain(self, limit: int = 10_000) -> list:
        """Every message already waiting (non-blocking), at most ``limit``."""
        out = []
        for _ in range(limit):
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
            data = self.conn.recv()
            if data:
                self._parse_datagram(data)
        return self._queue.popleft() if self._queue else None

    def _parse_datagram(self, data) -> None:
        if self.conn.first_byte:
            self.conn.auto_mavlink_version(data)
        mav = self.conn.mav
        msgs = mav.parse_buffer(data) or []
        if mav.buf_len() > 0:  # a frame cut at the datagram's end can never complete
            self.counters.bad_frames += 1
            mav.buf = bytearray()
            mav.buf_index = 0
            mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        for m in msgs:
            if m.get_type() != "BAD_DATA":
                self.conn.post_message(m)
            self._queue.append(m)

    def _pending(self) -> bool:
        if self._queue:
            return True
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


def open_link(url: str, sysid: int, compid: int, baud: int = 57600, input: bool = True,
              whole_datagrams: bool = False) -> Link:
    """Open ``url`` as a MAVLink 2 link sending as (sysid, compid).

    ``whole_datagrams``: parse each UDP datagram on its own (see :class:`Link`)."""
    if not isinstance(url, str) or not url:
        raise LinkError(f"connection string {url!r} is empty")
    try:
        conn = mavutil.mavlink_connection(url, source_system=sysid, source_component=compid,
                                          baud=baud, input=input, autoreconnect=True, dialect="common")
    except Exception as exc:  # pymavlink raises many types here
        raise LinkError(f"cannot open connection string {url!r}: {exc}") from exc
    conn.mav.robust_parsing = True
    return Link(conn, url, whole_datagrams=whole_datagrams)
