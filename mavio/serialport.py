"""Serial byte ports for MAVLink links: devices, pyserial URLs and inherited descriptors.

Connection strings (:func:`parse_serial_url`):

``DEVICE[,BAUD]``  a serial device: ``/dev/ttyUSB0,57600``, ``/dev/pts/3,921600``, ``COM3,57600``, or
                   any character device elsewhere (socat's ``/tmp/ttyV0`` link to a pty)
``URL[,BAUD]``     a pyserial URL: ``loop://``, ``socket://HOST:PORT``, ``rfc2217://HOST:PORT``,
                   ``spy://DEVICE`` (``serial.serial_for_url``)
``fd:N``           an already-open, inherited descriptor (the master side of a pseudo-terminal
                   that ``sim-bridge up --serial`` created); never reopened

:class:`SerialPort` is non-blocking and reconnects: when a read or write fails (the device
was unplugged, the TCP server behind ``socket://`` went away, the pty's other side hung up)
it closes the port and tries to reopen it every ``retry_s`` (0.5 s) from the next read or
write on. Neither the close nor a reopen blocks the caller (a control loop at 100 Hz):

- ``socket://``: the lost socket is closed by the port itself (pyserial's close sleeps
  0.3 s); a reconnect is a non-blocking connect, looked at once per retry, to the address
  the first open reached, so a server that does not answer costs nothing and no retry does
  a DNS lookup (``getaddrinfo`` blocks). The host name is looked up again, on a thread whose
  answer a later retry takes, only when that address looks stale: a connect to it failed as
  unreachable or timed out (not answered within ``CONNECT_TIMEOUT_S``, 5 s), or
  ``LOOKUP_AFTER_MISSES`` (10) connects in a row failed,
  refused ones included.
- ``rfc2217://``: pyserial's open is a blocking connect and an option negotiation that
  waits up to 3 s for the server's answers, its close a 0.3 s sleep; the lost port is
  closed, and the new one opened, on threads of their own, one attempt in flight at a time,
  and the first read or write after the open has finished takes the port over.
  :meth:`~SerialPort.close` abandons an attempt in flight: a connection it has made is ended
  at once (one still connecting cannot be: pyserial's blocking connect gives up after 5 s),
  and the thread (a daemon) closes what it opened within pyserial's timeouts
  (:meth:`~SerialPort.wait_closed` waits for it).

Its :meth:`~SerialPort.fileno` never changes: it is a private descriptor that
``dup2`` points at the open port, or at the read end of a pipe nobody writes while the port
is down, so a ``select`` list built once stays valid and does not spin on a dead port.
A loss is logged as a WARNING (``link lost``), unless the owner set ``expect_hangup``
because the other side announced its end (the companion does when its autopilot's
HEARTBEAT says MAV_STATE_POWEROFF): then it is an INFO line.

:class:`MavSerialPort` is a ``pymavlink.mavutil.mavfile`` over a SerialPort, so pymavlink's
parser, ``mav.send`` and :class:`mavio.link.Link` work on it unchanged.
"""

from __future__ import annotations

import errno
import importlib.util
import logging
import os
import re
import select
import socket
import stat
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

os.environ.setdefault("MAVLINK20", "1")

import serial  # noqa: E402  (pyserial)
from pymavlink import mavutil  # noqa: E402

log = logging.getLogger("mavio")

DEFAULT_RETRY_S = 0.5
READ_CHUNK_BYTES = 4096
GATED_WRITE_BYTES = 512  # rfc2217:// bytes per write to a writable socket (at most 1 KB escaped): never blocks
MAX_PENDING_BYTES = 65536  # bytes a port keeps for a reader that is not reading (then it drops)
# connect errors that suggest a socket:// host's address is stale (it left that address):
# its name is looked up again at once; any other failure only after LOOKUP_AFTER_MISSES in a row
_STALE_ERRNOS = frozenset(getattr(errno, name) for name in (
    "EHOSTUNREACH", "ENETUNREACH", "ETIMEDOUT", "EADDRNOTAVAIL", "EHOSTDOWN", "ENETDOWN") if hasattr(errno, name))
# a socket:// reconnect still not answered after this long (a host gone from the network, a
# full backlog) is given up and counted as a timed-out connect (pyserial's own connect waits 5 s)
CONNECT_TIMEOUT_S = 5.0
# how long a reopen waits for the lost port's close on its thread (pyserial's rfc2217 close
# joins its reader for up to 7 s, then sleeps 0.3 s); then it opens anyway
CLOSE_WAIT_S = 10.0
LOOKUP_AFTER_MISSES = 10  # failed reconnects to the known addresses before the name is looked up again
_COM = re.compile(r"^COM\d+$", re.IGNORECASE)


class SerialOpenError(OSError):
    """A serial connection string is malformed or its port cannot be opened."""


@dataclass(frozen=True)
class SerialSpec:
    """What a serial connection string names. kind: "device", "url" or "fd"."""

    url: str  # the connection string as given
    kind: str
    port: str  # device path, pyserial URL, or the descriptor number as text
    baud: int | None  # None: not given (the caller's default applies)

    @property
    def fd(self) -> int | None:
        return int(self.port) if self.kind == "fd" else None


def parse_serial_url(url: str) -> SerialSpec | None:
    """The :class:`SerialSpec` of a serial connection string, or None if ``url`` is not one
    (``udpin:...``, ``tcp:...`` and the like are left to pymavlink). Raises SerialOpenError
    naming the bad part for a malformed serial string (``/dev/ttyUSB0,fast``)."""
    if not isinstance(url, str) or not url:
        return None
    if url.startswith("fd:"):
        body, baud = _split_baud(url, url[3:])
        if not body.isdigit():
            raise SerialOpenError(f"serial connection string {url!r}: fd:N needs a descriptor number, got {body!r}")
        return SerialSpec(url, "fd", body, baud)
    if "://" in url:
        body, baud = _split_baud(url, url)
        scheme = body.split("://", 1)[0]
        if not _pyserial_scheme(scheme):
            raise SerialOpenError(f"serial connection string {url!r}: {scheme}:// is not a pyserial URL "
                                  "(socket://, rfc2217://, loop://, spy://...; pymavlink's own are "
                                  "udpin:HOST:PORT, tcp:HOST:PORT)")
        return SerialSpec(url, "url", body, baud)
    head = url.split(",")[0]
    if url.startswith("/dev/") or _COM.match(head) or _is_char_device(head):
        body, baud = _split_baud(url, url)
        return SerialSpec(url, "device", body, baud)
    return None


def _pyserial_scheme(scheme: str) -> bool:
    """Does ``serial.serial_for_url`` know ``scheme`` (a module serial.urlhandler.protocol_SCHEME)?"""
    if not scheme.isidentifier():
        return False
    for package in serial.protocol_handler_packages:
        try:
            if importlib.util.find_spec(f"{package}.protocol_{scheme}") is not None:
                return True
        except ImportError:
            continue
    return False


def _tcp_address(port: str) -> tuple[str, int] | None:
    """(HOST, PORT) of a ``socket://`` URL (options after ``?`` dropped), else None."""
    if not port.startswith("socket://"):
        return None
    host, _, number = port[len("socket://"):].split("?", 1)[0].rpartition(":")
    return (host.strip("[]"), int(number)) if host and number.isdigit() else None


def _socket_io(spec: SerialSpec, baud: int, sock: socket.socket) -> _PyserialIO:
    """A ``socket://`` port on a socket already connected (SerialPort's reconnect): pyserial's
    object, unopened, given the socket as its own open() would have."""
    port = serial.serial_for_url(spec.port, baudrate=baud, timeout=0, write_timeout=0, do_not_open=True)
    sock.setblocking(False)
    port._socket = sock
    port.is_open = True
    return _PyserialIO(port, raw_socket=True)


def _peer_targets(io) -> list[tuple[Any, ...]]:
    """[(family, type, proto, address)] of the peer a ``socket://`` port is connected to: the
    address its host name resolved to and was reached at ([] if it does not say)."""
    sock = getattr(getattr(io, "port", None), "_socket", None)
    try:
        return [(sock.family, sock.type, sock.proto, sock.getpeername())] if sock is not None else []
    except OSError:
        return []


def _look_up(host: str, number: int) -> list[tuple[Any, ...]]:
    """[(family, type, proto, address)] that ``host`` resolves to (a blocking DNS lookup)."""
    return [(family, kind, proto, where)
            for family, kind, proto, _, where in socket.getaddrinfo(host, number, type=socket.SOCK_STREAM)]


def _is_tty(path: str) -> bool:
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY)
    except OSError:
        return True  # cannot tell: pyserial's own error stands
    try:
        return os.isatty(fd)
    finally:
        os.close(fd)


def _is_char_device(path: str) -> bool:
    """A character device outside /dev, e.g. the link socat makes to a pty (``pty,link=/tmp/ttyV0``)."""
    try:
        return stat.S_ISCHR(os.stat(path).st_mode)
    except (OSError, ValueError):
        return False


def _split_baud(url: str, body: str) -> tuple[str, int | None]:
    if "," not in body:
        return body, None
    head, tail = body.rsplit(",", 1)
    if not tail.isdigit() or int(tail) <= 0:
        raise SerialOpenError(f"serial connection string {url!r}: baud {tail!r} must be a positive "
                              "whole number of bit/s, e.g. /dev/ttyUSB0,57600")
    return head, int(tail)


@dataclass
class PortCounters:
    bytes_in: int = 0
    bytes_out: int = 0
    dropped_out: int = 0  # bytes not written: port down, or the reader left MAX_PENDING_BYTES unread
    disconnects: int = 0
    reconnects: int = 0
    last_error: str = ""


class _FdIO:
    """Read/write on a non-blocking descriptor (an inherited pty master, or a pyserial posix
    port's own descriptor: pyserial's non-blocking write spins on EAGAIN, os.write does not)."""

    def __init__(self, fd: int, owner=None, close_fd: bool = True):
        self.fd = fd
        self.owner = owner  # the pyserial object that owns fd, if any
        self.close_fd = close_fd
        os.set_blocking(fd, False)

    def fileno(self) -> int:
        return self.fd

    def read(self, n: int) -> bytes:
        # a tty in raw mode with VMIN=0 reads 0 bytes when it has none; 0 bytes from a
        # descriptor that select calls readable is the hang-up (as pyserial decides)
        if not select.select([self.fd], [], [], 0)[0]:
            return b""
        try:
            data = os.read(self.fd, n)
        except (BlockingIOError, InterruptedError):
            return b""
        if not data:
            raise OSError(errno.EIO, "end of file (the other side hung up)")
        return data

    def write(self, data: bytes) -> int:
        try:
            return os.write(self.fd, data)
        except (BlockingIOError, InterruptedError):
            return 0

    def waiting(self) -> int:
        return 0

    def close(self) -> None:
        if self.owner is not None:
            self.owner.close()
        elif self.close_fd:
            os.close(self.fd)


class _PyserialIO:
    """Read/write through a pyserial object without a usable descriptor of its own
    (``socket://``, ``rfc2217://``, ``loop://``)."""

    def __init__(self, port, raw_socket: bool = False, gated: bool = False):
        self.port = port
        # socket://: send on the socket ourselves; pyserial's non-blocking write retries EAGAIN
        # without end, so a peer that stops reading would hang the process in it
        self.raw_socket = raw_socket
        # rfc2217://: pyserial's sendall blocks (up to its 5 s socket timeout, then a "lost"
        # link) on a peer that stops reading: write only what a writable socket takes at once
        self.gated = gated

    def fileno(self) -> int | None:
        for obj in (self.port, getattr(self.port, "_socket", None)):
            try:
                return obj.fileno() if obj is not None else None
            except Exception:  # noqa: BLE001 - pyserial raises several types here
                continue
        return None

    def read(self, n: int) -> bytes:
        return self.port.read(n)

    def write(self, data: bytes) -> int:
        if self.raw_socket:
            try:
                return self.port._socket.send(data)
            except (BlockingIOError, InterruptedError):
                return 0  # the peer is not reading: the bytes wait in SerialPort's queue
            except OSError as exc:
                raise serial.SerialException(f"write failed: {exc}") from None
        if self.gated:
            sock = getattr(self.port, "_socket", None)
            if sock is not None and not select.select([], [sock], [], 0)[1]:
                return 0
            data = data[:GATED_WRITE_BYTES]
        n = self.port.write(data)
        return len(data) if n is None else n

    def waiting(self) -> int:
        try:
            return int(self.port.in_waiting)
        except Exception:  # noqa: BLE001
            return 0

    def close(self) -> None:
        sock = getattr(self.port, "_socket", None)
        if self.raw_socket:  # socket://: pyserial's close sleeps 0.3 s after it, in the caller's loop
            self.port._socket, self.port.is_open = None, False
            if sock is not None:
                try:
                    sock.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                sock.close()
            return
        try:
            self.port.close()
        finally:  # pyserial skips close() when shutdown() fails on a socket its peer has closed
            if sock is not None:
                sock.close()


def open_io(spec: SerialSpec, default_baud: int, rtscts: bool = False,
            created: Callable[[Any], None] | None = None):
    """Open the port ``spec`` names; returns an I/O object (read/write/fileno/waiting/close).
    ``created``, if given, is called with pyserial's object before it opens (SerialPort's
    background open of an ``rfc2217://`` port, to end a connection it abandons)."""
    fd = spec.fd
    if fd is not None:
        try:
            os.fstat(fd)
        except OSError as exc:
            raise SerialOpenError(f"{spec.url!r}: descriptor {fd} is not open ({exc.strerror})") from None
        return _FdIO(fd, close_fd=True)
    baud = spec.baud or default_baud
    try:
        # write_timeout=0 is pyserial's non-blocking write for sockets; loop:// and rfc2217://
        # treat 0 as "already timed out", so they block (loop:// writes to memory; rfc2217:// is gated, _PyserialIO)
        wt = 0 if spec.port.startswith("socket://") else None
        port = serial.serial_for_url(spec.port, baudrate=baud, timeout=0, write_timeout=wt,
                                     rtscts=rtscts, dsrdtr=False, xonxoff=False, do_not_open=True)
        if created is not None:
            created(port)
        port.open()
    except (serial.SerialException, OSError, ValueError) as exc:
        if spec.kind == "device" and os.path.exists(spec.port) and not _is_tty(spec.port):
            raise SerialOpenError(f"cannot open serial port {spec.url!r}: {spec.port} is not a terminal "
                                  "(tty) device, so it has no baud or line settings") from None
        raise SerialOpenError(f"cannot open serial port {spec.url!r}: {exc}") from None
    if isinstance(port, serial.Serial) and getattr(port, "fd", None) is not None:
        return _FdIO(port.fd, owner=port)
    return _PyserialIO(port, raw_socket=spec.port.startswith("socket://"), gated=spec.port.startswith("rfc2217://"))


def _opens_in_background(spec: SerialSpec) -> bool:
    """Is ``spec``'s open too slow for the caller's loop? ``rfc2217://``: pyserial's open is a
    blocking TCP connect (5 s timeout) and then the option negotiation (up to 3 s for the
    answers, and two 50 ms sleeps when they come at once), its close a 0.3 s sleep."""
    return spec.port.startswith("rfc2217://")


def _shut(io) -> None:
    """End the connection under ``io`` now (the peer sees it, a reader thread's recv returns),
    without waiting for anything; closing it is left to whoever owns it."""
    port = io.port if isinstance(io, _PyserialIO) else io  # (pyserial's own .port is its name)
    sock = getattr(port, "_socket", None)
    if sock is not None:
        try:
            sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass


def _close_quietly(io) -> None:
    try:
        io.close()
    except Exception:  # noqa: BLE001 - a dead port may fail to close
        pass


def _close_in_background(io) -> threading.Thread:
    """Close ``io`` (an ``rfc2217://`` port: pyserial's close joins its reader thread and then
    sleeps 0.3 s) on a thread, its connection ended first, here, so the peer sees it at once."""
    _shut(io)
    thread = threading.Thread(target=_close_quietly, args=(io,), name="serialport close", daemon=True)
    thread.start()
    return thread


class _Background:
    """One blocking call on a daemon thread of its own, so the caller's loop never waits for
    it: the open of a port (:func:`_opens_in_background`), a host name lookup. :meth:`take`
    only looks (its lock is held by either side just long enough to hand a reference over).
    The thread first waits for ``after`` (the close of the port it replaces: a server may take
    one client at a time), at most ``CLOSE_WAIT_S``. A call that raises gives None.

    :meth:`abandon` (SerialPort.close) ends the attempt's connection if it has one (the open
    then fails at its next step, or waits out pyserial's timeout: the thread ends by itself
    within seconds) and leaves the thread to close whatever it opened."""

    def __init__(self, open_fn: Callable[..., Any], name: str, after: threading.Thread | None = None):
        self._open = open_fn  # open_fn(created): created(pyserial object) before it opens
        self._after = after
        self._lock = threading.Lock()
        self._io: Any = None
        self._port: Any = None  # pyserial's object while it opens
        self._done = False
        self._abandoned = False
        self.thread = threading.Thread(target=self._run, name=name, daemon=True)
        self.thread.start()

    def _created(self, port) -> None:
        with self._lock:
            self._port = port
            abandoned = self._abandoned
        if abandoned:
            raise SerialOpenError("abandoned: the port was closed")

    def _run(self) -> None:
        if self._after is not None:  # bounded: a close that hangs (a driver, a server) stops no reopen
            self._after.join(CLOSE_WAIT_S)
        io = None
        try:
            io = self._open(self._created)
        except Exception:  # noqa: BLE001 - a call that fails is re-tried, whatever the reason
            pass
        with self._lock:
            self._port = None
            self._done = True
            if not self._abandoned:
                self._io = io
                return
        if io is not None and hasattr(io, "close"):
            _close_quietly(io)

    def take(self) -> tuple[bool, Any]:
        """(finished, what the call returned or None), never waiting for the call."""
        with self._lock:
            if not self._done:
                return False, None
            io, self._io = self._io, None
            return True, io

    def abandon(self) -> threading.Thread | None:
        """Give the attempt up; returns the thread that closes what it had opened, if any."""
        with self._lock:
            self._abandoned = True
            io, self._io = self._io, None
            port = self._port
        if io is not None and hasattr(io, "close"):  # opened, not taken yet: its close may sleep, so not here
            return _close_in_background(io)
        if port is not None:
            _shut(port)
        return None


class SerialPort:
    """Non-blocking, reconnecting byte port with a stable descriptor (see the module docstring).

    ``opener(spec, baud)`` opens the underlying I/O (tests pass fakes); ``clock`` is the wall
    clock the retry period is measured on. The first open raises SerialOpenError."""

    def __init__(self, spec: SerialSpec, default_baud: int = 57600, retry_s: float = DEFAULT_RETRY_S,
                 opener: Callable = open_io, clock: Callable[[], float] = time.monotonic):
        self.spec = spec
        self.baud = spec.baud or default_baud
        self.retry_s = float(retry_s)
        self.counters = PortCounters()
        self._opener = opener
        self._clock = clock
        self._pending = bytearray()
        self._quiet_r, self._quiet_w = os.pipe()  # nobody writes: select never fires on it
        self._fd = os.dup(self._quiet_r)
        self._io: Any = None  # the open port's I/O object (open_io), None while the port is down
        self._kept = None  # fd: kind, while down
        self._down_since: float | None = None  # wall time the link went down (None: up)
        self._retry_at = 0.0
        self._closed = False
        self._corked = False
        self.expect_hangup = False  # the other side said it is ending: a hang-up is logged at INFO
        self._probe: socket.socket | None = None  # a non-blocking connect while a TCP port is down
        self._probe_at = 0.0  # when it was started (given up after CONNECT_TIMEOUT_S)
        self._attempt: _Background | None = None  # rfc2217://: the open in flight on its thread
        self._closer: threading.Thread | None = None  # rfc2217://: the lost port's close, on its thread
        self._workers: list[threading.Thread] = []  # every thread started (wait_closed)
        # socket://: where reconnects go (the address the first open reached), the next one to
        # try, the failed connects in a row since they were learnt, and a lookup of the name on
        # its thread when they look stale
        self._targets: list[tuple[Any, ...]] = []
        self._target_i = 0
        self._misses = 0
        self._lookup: _Background | None = None
        try:
            self._attach(self._opener(spec, self.baud))
        except BaseException:
            self.close()
            raise
        if _tcp_address(spec.port) is not None:
            self._targets = _peer_targets(self._io)

    # -- state
    @property
    def url(self) -> str:
        return self.spec.url

    @property
    def connected(self) -> bool:
        return self._io is not None

    def fileno(self) -> int:
        """A descriptor that stays the same across reconnects (readable when the port is)."""
        return self._fd

    def bytes_waiting(self) -> int:
        """Bytes a descriptor-less port (``loop://``) holds: poll it, select cannot."""
        return self._io.waiting() if self._io is not None else 0

    # -- I/O
    def read(self, limit: int = READ_CHUNK_BYTES) -> bytes:
        """The bytes waiting now (never blocks); b"" when none or the port is down."""
        self._maybe_reconnect()
        if self._io is None:
            return b""
        try:
            self._flush()
            data = self._io.read(limit)
        except (OSError, serial.SerialException) as exc:
            self._lost(exc)
            return b""
        if data:
            self.counters.bytes_in += len(data)
            self._up()
        return data

    def write(self, data: bytes) -> int:
        """Queue ``data`` and write what the port takes now; returns the bytes accepted
        (queued or written). Bytes that find the port down are dropped and counted."""
        self._maybe_reconnect()
        data = bytes(data)
        if self._io is None:
            self.counters.dropped_out += len(data)
            return 0
        if len(self._pending) + len(data) > MAX_PENDING_BYTES:
            self.counters.dropped_out += len(data)
            return 0
        self._pending += data
        if self._corked:
            return len(data)
        try:
            self._flush()
        except (OSError, serial.SerialException) as exc:
            self._lost(exc)
        return len(data)

    def cork(self, on: bool) -> None:
        """While corked, writes only queue; uncorking writes the queue at once."""
        self._corked = bool(on)
        if not on and self._io is not None and self._pending:
            try:
                self._flush()
            except (OSError, serial.SerialException) as exc:
                self._lost(exc)

    def _flush(self) -> None:
        while self._pending:
            n = self._io.write(bytes(self._pending))
            if not n:
                return
            self.counters.bytes_out += n
            del self._pending[:n]
            self._up()

    # -- connection management
    def _attach(self, io) -> None:
        self._io = io
        fd = io.fileno()
        os.dup2(fd if fd is not None else self._quiet_r, self._fd, inheritable=False)

    def _lost(self, exc) -> None:
        exc = str(exc)  # not the exception: its traceback would keep the dead port alive
        self.counters.last_error = exc
        self.counters.dropped_out += len(self._pending)
        self._pending.clear()
        io, self._io = self._io, None
        os.dup2(self._quiet_r, self._fd, inheritable=False)
        if self.spec.kind == "fd":
            self._kept = io  # an inherited descriptor cannot be reopened: it is re-tried as it is
        elif io is not None and _opens_in_background(self.spec):
            self._closer = self._worker(_close_in_background(io))  # the next open waits for it
        elif io is not None:
            _close_quietly(io)
        self._retry_at = self._clock() + self.retry_s
        if self._down_since is None:  # a re-try that fails again is not a new disconnection
            self._down_since = self._clock()
            self.counters.disconnects += 1
            if self.expect_hangup:
                log.info("serial %s: closed by the other side at its end (%s)", self.url, exc)
            else:
                log.warning("serial %s: link lost (%s); retrying every %.1f s", self.url, exc, self.retry_s)

    def _up(self) -> None:
        if self._down_since is not None:
            down = self._clock() - self._down_since
            self._down_since = None
            self.counters.reconnects += 1
            log.warning("serial %s: link recovered after %.1f s (reconnect %d)", self.url, down,
                        self.counters.reconnects)

    def _maybe_reconnect(self) -> None:
        if self._io is not None or self._closed:
            return
        if self._attempt is not None:  # rfc2217://: an open on its thread, looked at, never waited for
            finished, io = self._attempt.take()
            if not finished:
                return
            self._attempt = None
            if io is not None:
                self._attach(io)
                return
        if self._clock() < self._retry_at:
            return
        self._retry_at = self._clock() + self.retry_s
        if _opens_in_background(self.spec) and self.spec.kind != "fd":
            spec, baud, opener = self.spec, self.baud, self._opener
            if opener is open_io:
                def open_fn(created):
                    return open_io(spec, baud, created=created)
            else:
                def open_fn(created):
                    return opener(spec, baud)
            self._attempt = _Background(open_fn, f"serialport open {self.url}", after=self._closer)
            self._worker(self._attempt.thread)
            return
        if self.spec.kind == "fd":
            io, self._kept = self._kept, None  # a pty master still hung up fails the next read again
        elif self._opener is open_io and _tcp_address(self.spec.port) is not None:
            io = self._connect_socket()  # socket://: a non-blocking connect, looked at each retry
        else:
            try:
                io = self._opener(self.spec, self.baud)
            except SerialOpenError:
                return
        if io is not None:
            self._attach(io)

    def _connect_socket(self):
        """socket://: reconnect without blocking. pyserial's connect blocks (5 s) on a server
        that does not complete the handshake (a full backlog, a host gone from the network),
        so the port starts a non-blocking connect at one retry and, once it has connected at a
        later one, becomes that socket; None until then. The connect goes to an address known
        already (the one the first open reached; no DNS lookup, which blocks, in the loop);
        the name is looked up again, on a thread, when connects to it fail (_missed)."""
        if self._probe is None:
            target = self._next_target()
            if target is None:
                return None  # no address known yet: the lookup is on its thread
            family, kind, proto, where = target
            try:
                self._probe = socket.socket(family, kind, proto)
                self._probe.setblocking(False)
                self._probe_at = self._clock()
                err = self._probe.connect_ex(where)
            except OSError as exc:
                self._close_probe()
                self._missed(exc.errno)
                return None
            if err not in (0, errno.EINPROGRESS, errno.EALREADY, errno.EWOULDBLOCK, errno.EINTR):
                self._close_probe()
                self._missed(err)
                return None
        if not select.select([], [self._probe], [], 0)[1]:
            if self._clock() - self._probe_at >= CONNECT_TIMEOUT_S:  # a SYN nobody answers: the kernel
                self._close_probe()  # would retry it for about 2 minutes; a miss, as a timed-out connect
                self._missed(errno.ETIMEDOUT)
            return None  # still connecting
        err = self._probe.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
        if err:
            self._close_probe()  # refused: a new try at the next retry
            self._missed(err)
            return None
        sock, self._probe = self._probe, None
        self._misses = 0
        try:
            return _socket_io(self.spec, self.baud, sock)
        except (serial.SerialException, ValueError):
            sock.close()
            return None

    def _next_target(self) -> tuple[Any, ...] | None:
        """The address the next socket:// connect goes to (taking a finished lookup's), or None
        while none is known (then a lookup is started, on its thread)."""
        if self._lookup is not None:
            finished, found = self._lookup.take()
            if finished:
                self._lookup = None
                if found:  # a lookup that failed leaves the addresses known as they were
                    self._targets, self._target_i = list(found), 0
        if not self._targets:
            self._start_lookup()
            return None
        return self._targets[self._target_i % len(self._targets)]

    def _missed(self, err: int | None) -> None:
        """A socket:// connect failed with ``err``: the next one goes to the next address known;
        the name is looked up again (on a thread) when every known address has failed with an
        error that says it is stale (the host is not there: unreachable, timed out), or after
        LOOKUP_AFTER_MISSES failures of any kind in a row (refused: the host there may no longer
        be the adapter)."""
        self._misses += 1
        self._target_i += 1
        stale = err in _STALE_ERRNOS and self._misses >= len(self._targets)
        if stale or self._misses >= LOOKUP_AFTER_MISSES:
            self._start_lookup()

    def _start_lookup(self) -> None:
        if self._lookup is not None:
            return  # one at a time
        host, number = _tcp_address(self.spec.port) or ("", 0)
        self._misses = 0
        self._lookup = _Background(lambda created: _look_up(host, number), f"serialport lookup {host}")
        self._worker(self._lookup.thread)

    def _close_probe(self) -> None:
        if self._probe is not None:
            self._probe.close()
            self._probe = None

    def _worker(self, thread: threading.Thread) -> threading.Thread:
        self._workers = [t for t in self._workers if t.is_alive()] + [thread]
        return thread

    def wait_closed(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for the threads an ``rfc2217://`` port left behind (the open
        in flight that :meth:`close` abandoned, the close of a lost port: pyserial's timeouts
        bound them, a few seconds); True when none is left. For tests and an orderly exit:
        the threads are daemons, so a process that ends does not wait for them."""
        end = time.monotonic() + timeout_s
        for thread in self._workers:
            thread.join(max(0.0, end - time.monotonic()))
        self._workers = [t for t in self._workers if t.is_alive()]
        return not self._workers

    def close(self) -> None:
        self._closed = True
        self._close_probe()
        if self._attempt is not None:
            closer = self._attempt.abandon()  # ends its connection; its thread closes what it opened
            if closer is not None:
                self._worker(closer)
            self._attempt = None
        if self._lookup is not None:
            self._lookup.abandon()
            self._lookup = None
        for io in (self._io, self._kept):
            if io is not None:
                try:
                    io.close()
                except Exception:  # noqa: BLE001
                    pass
        self._io = self._kept = None
        for fd in (self._fd, self._quiet_r, self._quiet_w):
            try:
                os.close(fd)
            except OSError:
                pass
        self._fd = self._quiet_r = self._quiet_w = -1


class MavSerialPort(mavutil.mavfile):
    """pymavlink connection over a :class:`SerialPort` (stream parsing, any amount per read)."""

    def __init__(self, port: SerialPort, source_system: int, source_component: int):
        self.port = port
        self.baud = port.baud
        self.autoreconnect = True
        mavutil.mavfile.__init__(self, port.fileno(), port.url, source_system=source_system,
                                 source_component=source_component, input=False)

    def recv(self, n=None):
        return self.port.read()

    def write(self, buf):
        return self.port.write(bytes(buf))

    def bytes_waiting(self) -> int:
        return self.port.bytes_waiting()

    def cork(self, on: bool) -> None:
        """Hold writes (True) and write them at once (False): :meth:`mavio.link.Link.batch`."""
        self.port.cork(on)

    def stream_pending(self) -> bool:
        """A whole frame is buffered (parse on before waiting), or a descriptor-less port
        (``loop://``) holds bytes. A partial frame is not pending: its rest comes later."""
        mav = self.mav
        return mav.buf_len() >= max(mav.expected_length, 8) or self.port.bytes_waiting() > 0

    def close(self):
        self.port.close()


def mavlink_serial(url: str, sysid: int, compid: int, baud: int) -> MavSerialPort | None:
    """A MavSerialPort for a serial connection string (``baud`` if it names none), or None
    if ``url`` is not a serial string. Raises SerialOpenError naming what is wrong."""
    spec = parse_serial_url(url)
    if spec is None:
        return None
    mavutil.set_dialect("common")  # as open_link asks pymavlink for its other links
    return MavSerialPort(SerialPort(spec, default_baud=baud), sysid, compid)
