"""Raw UDP endpoints for the radio hub, MAVLink frame splitting, and free-port checks.

The radio carries MAVLink frames without decoding them (any dialect passes), so the hub
works on bytes: :func:`split_frames` cuts a datagram into MAVLink 1/2 frames by their
headers. :func:`open_udp` opens an endpoint from a pymavlink-style connection string:

``udpin:HOST:PORT``  bind HOST:PORT; replies go to the last peer heard (learnt, not given);
``udpout:HOST:PORT`` send to HOST:PORT from an ephemeral port; replies arrive on it.
"""

from __future__ import annotations

import errno
import socket
from dataclasses import dataclass, field

from flightcore.errors import QuadformationError, RunError, UsageError
from mavio.link import not_this_host, url_port

MAVLINK1_STX = 0xFE
MAVLINK2_STX = 0xFD
MAVLINK2_IFLAG_SIGNED = 0x01
UDP_MAX_DATAGRAM = 65535
RECEIVE_BUFFER_BYTES = 1 << 20


class EndpointError(QuadformationError):
    """An endpoint cannot be opened; the message names it. Raised as one of:"""


class EndpointAddressError(EndpointError, UsageError):
    """A connection string or serial link is malformed, or names no address here (usage)."""


class EndpointOpenError(EndpointError, RunError):
    """A well-formed endpoint cannot be opened now: its port is in use, its device absent (run)."""


def parse_udp_url(url: str) -> tuple[str, str, int]:
    """``'udpin:127.0.0.1:14700'`` -> ``('in', '127.0.0.1', 14700)``; ``udp:`` means ``udpin:``."""
    parts = url.split(":") if isinstance(url, str) else []
    if len(parts) != 3 or parts[0] not in ("udp", "udpin", "udpout"):
        raise EndpointAddressError(f"connection string {url!r} must look like udpin:HOST:PORT or udpout:HOST:PORT")
    port = url_port(url, parts[2], 1, EndpointAddressError)
    return ("out" if parts[0] == "udpout" else "in"), parts[1], port


@dataclass
class UdpEndpoint:
    """One UDP socket of the hub. ``peer`` is where frames go (None until learnt)."""

    sock: socket.socket
    url: str
    mode: str  # "in" (bound, learns its peer) or "out" (sends to a fixed peer)
    peer: tuple | None = None
    received: int = 0
    sent: int = 0
    undeliverable: int = 0  # frames dropped because no peer is known yet
    send_errors: int = 0
    local: tuple = field(default=("", 0))

    def fileno(self) -> int:
        return self.sock.fileno()

    def recv_from_all(self, limit: int = 1000) -> list[tuple[bytes, tuple]]:
        """Every datagram waiting (non-blocking), at most ``limit``, with its sender; learns
        nothing (the caller decides with :meth:`learn` which sender is the peer)."""
        out = []
        for _ in range(limit):
            try:
                data, addr = self.sock.recvfrom(UDP_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:  # ICMP port unreachable reported on a later recv
                if exc.errno in (errno.ECONNREFUSED, errno.ECONNRESET):
                    continue
                raise
            self.received += 1
            out.append((data, addr))
        return out

    def learn(self, addr) -> None:
        """A udpin endpoint sends to ``addr`` from now on (udpout: fixed peer, no-op)."""
        if self.mode == "in":
            self.peer = addr

    def send(self, data: bytes) -> bool:
        if self.peer is None:
            self.undeliverable += 1
            return False
        try:
            self.sock.sendto(data, self.peer)
        except OSError:  # nobody listening, buffer full: a radio frame is simply lost
            self.send_errors += 1
            return False
        self.sent += 1
        return True

    def close(self) -> None:
        self.sock.close()


def open_udp(url: str) -> UdpEndpoint:
    """Open a non-blocking UDP endpoint from ``udpin:``/``udpout:`` (see module docstring)."""
    mode, host, port = parse_udp_url(url)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        if mode == "in":
            sock.bind((host, port))
            peer = None
        else:
            peer = (socket.gethostbyname(host), port)
            sock.bind(("0.0.0.0" if host not in ("127.0.0.1", "localhost") else "127.0.0.1", 0))
    except OSError as exc:
        sock.close()
        bad_address = isinstance(exc, socket.gaierror) or exc.errno == errno.EADDRNOTAVAIL
        why = not_this_host(host, exc) if mode == "in" and exc.errno == errno.EADDRNOTAVAIL else exc.strerror or exc
        raise (EndpointAddressError if bad_address else EndpointOpenError)(f"cannot open {url!r}: {why}") from exc
    sock.setblocking(False)
    try:  # room for a burst of hostile datagrams next to the genuine ones (capped by rmem_max)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
    except OSError:  # pragma: no cover
        pass
    return UdpEndpoint(sock, url, mode, peer, local=sock.getsockname())


def split_frames(data: bytes) -> tuple[list[bytes], int]:
    """Cut a datagram into whole MAVLink 1/2 frames by their headers (CRCs are not checked:
    receivers do that). Returns (frames, bytes skipped as garbage or a truncated tail)."""
    frames = []
    skipped = 0
    i, n = 0, len(data)
    while i < n:
        stx = data[i]
        if stx == MAVLINK2_STX and i + 10 <= n:
            size = 10 + data[i + 1] + 2 + (13 if data[i + 2] & MAVLINK2_IFLAG_SIGNED else 0)
        elif stx == MAVLINK1_STX and i + 6 <= n:
            size = 6 + data[i + 1] + 2
        else:
            i += 1
            skipped += 1
            continue
        if i + size > n:
            skipped += n - i
            break
        frames.append(bytes(data[i:i + size]))
        i += size
    return frames, skipped


def frame_header(frame: bytes) -> tuple[int, int, int]:
    """(sysid, compid, msgid) of a frame cut by :func:`split_frames`."""
    if frame[0] == MAVLINK2_STX:
        return frame[5], frame[6], frame[7] | frame[8] << 8 | frame[9] << 16
    return frame[3], frame[4], frame[5]


def udp_port_free(host: str, port: int) -> bool:
    """True if a UDP socket can bind ``host:port`` now (without SO_REUSEADDR, so ports held
    by pymavlink's ``udpin`` sockets, which set it, count as busy)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind((host, port))
        return True
    except OSError:
        return False
    finally:
        s.close()


def pick_port_block(host: str, base: int, offsets, step: int = 20, tries: int = 200,
                    avoid: frozenset[int] | set[int] = frozenset()) -> int:
    """The first base' = base + m*step (m = 0, 1, ...) with every base' + offset free and not
    in ``avoid``. Raises EndpointOpenError after ``tries`` blocks."""
    offsets = list(offsets)
    step = max(step, max(offsets) - min(offsets) + 1)
    for m in range(tries):
        b = base + m * step
        ports = [b + o for o in offsets]
        if max(ports) >= 65536:
            break
        if not set(ports) & set(avoid) and all(udp_port_free(host, p) for p in ports):
            return b
    raise EndpointOpenError(f"no free block of UDP ports near {base} on {host} for offsets {offsets}")
