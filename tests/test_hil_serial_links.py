"""Serial links (mavio/serialport.py): connection strings, MAVLink over pseudo-terminals and
pyserial URLs, hang-ups and reconnects, and no descriptor left behind."""

from __future__ import annotations

import os
import select
import socket
import threading
import time
import tty

import pytest

from mavio.link import LinkAddressError, LinkError, open_link
from mavio.serialport import SerialOpenError, SerialPort, parse_serial_url

from procs import open_fds  # tests/ is on sys.path (pytest rootdir-relative import)




@pytest.fixture
def pty_pair():
    master, slave = os.openpty()
    tty.setraw(slave)
    tty.setraw(master)
    path = os.ttyname(slave)
    os.close(slave)
    yield master, path
    try:
        os.close(master)
    except OSError:
        pass


@pytest.mark.parametrize("url, kind, port, baud", [
    ("/dev/ttyUSB0,57600", "device", "/dev/ttyUSB0", 57600),
    ("/dev/ttyAMA0", "device", "/dev/ttyAMA0", None),
    ("COM3,115200", "device", "COM3", 115200),
    ("socket://127.0.0.1:5760", "url", "socket://127.0.0.1:5760", None),
    ("rfc2217://host:2217,57600", "url", "rfc2217://host:2217", 57600),
    ("loop://", "url", "loop://", None),
    ("fd:7", "fd", "7", None),
])
def test_serial_connection_strings(url, kind, port, baud):
    spec = parse_serial_url(url)
    assert (spec.kind, spec.port, spec.baud) == (kind, port, baud)


@pytest.mark.parametrize("url", ["udpin:127.0.0.1:14550", "udpout:1.2.3.4:5", "tcp:h:1", "", "log.tlog"])
def test_other_strings_are_left_to_pymavlink(url):
    assert parse_serial_url(url) is None


@pytest.mark.parametrize("url, words", [("/dev/ttyUSB0,fast", "baud 'fast'"), ("fd:x", "descriptor number"),
                                        ("tcp://127.0.0.1:5760", "tcp:// is not a pyserial URL"),
                                        ("foo://x,57600", "foo:// is not a pyserial URL")])
def test_bad_serial_strings_name_the_bad_part(url, words):
    with pytest.raises(SerialOpenError, match=words):
        parse_serial_url(url)


def test_a_tty_outside_dev_is_a_serial_device(pty_pair, tmp_path):
    """A socat-style link to a pty (``/tmp/ttyV0``) opens as a reconnecting SerialPort, not as
    pymavlink's serial port (which spun and printed "Device ... is dead" at the hang-up)."""
    master, path = pty_pair
    link_path = tmp_path / "ttyV0"
    link_path.symlink_to(path)
    spec = parse_serial_url(f"{link_path},57600")
    assert spec is not None and (spec.kind, spec.port, spec.baud) == ("device", str(link_path), 57600)
    assert parse_serial_url(str(tmp_path)) is None  # a directory or plain file is no device
    link = open_link(f"{link_path},57600", 1, 191)
    try:
        assert isinstance(link.conn.port, SerialPort)
        os.close(master)  # the other side hangs up: the port goes quiet and waits to reconnect
        assert link.drain() == []
        assert not link.conn.port.connected and link.conn.port.counters.disconnects == 1
    finally:
        link.close()


@pytest.mark.parametrize("url", ["tcp://127.0.0.1:5760", "foo://x"])
def test_an_unknown_url_scheme_is_a_malformed_string_not_an_unopenable_port(url):
    """A usage error (exit 2), as docs/companion.md says of a bad connection string: it was
    LinkOpenError (exit 1), "protocol 'foo' not known" from pyserial."""
    with pytest.raises(LinkAddressError, match="is not a pyserial URL"):
        open_link(url, 1, 191)


def test_a_device_that_is_not_a_tty_is_named_as_such(tmp_path):
    """It was pyserial's "Could not configure port: (25, 'Inappropriate ioctl for device')"."""
    with pytest.raises(LinkError, match="/dev/null is not a terminal \\(tty\\) device"):
        open_link("/dev/null,57600", 1, 191)
    plain = tmp_path / "ttyS0"
    plain.write_text("")
    with pytest.raises(LinkAddressError, match="ttyS0 is a regular file, not a serial device"):
        open_link(f"{plain},57600", 1, 191)


def test_open_link_reports_a_missing_device():
    with pytest.raises(LinkError, match="/dev/does-not-exist"):
        open_link("/dev/does-not-exist,57600", 1, 191)


def test_mavlink_both_ways_over_a_pseudo_terminal(pty_pair):
    master, path = pty_pair
    before = open_fds()
    bridge = open_link(f"fd:{os.dup(master)}", 1, 1)
    companion = open_link(f"{path},921600", 1, 191)
    try:
        for k in range(20):
            bridge.send(bridge.mav.attitude_encode(k, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0))
        companion.send(companion.mav.heartbeat_encode(18, 8, 0, 0, 4))
        got, end = [], time.monotonic() + 2.0
        while len(got) < 20 and time.monotonic() < end:
            select.select([companion.fileno()], [], [], 0.05)
            got += companion.drain()
        assert [m.time_boot_ms for m in got] == list(range(20))
        end = time.monotonic() + 2.0
        hb = []
        while not hb and time.monotonic() < end:
            select.select([bridge.fileno()], [], [], 0.05)
            hb = [m for m in bridge.drain() if m.get_type() == "HEARTBEAT"]
        assert hb and hb[0].get_srcComponent() == 191
    finally:
        bridge.close()
        companion.close()
    assert not open_fds() - before, "descriptors left open"


def test_a_partial_frame_is_not_pending(pty_pair):
    master, path = pty_pair
    link = open_link(f"{path},57600", 1, 191)
    try:
        frame = bytes(link.mav.heartbeat_encode(18, 8, 0, 0, 4).pack(link.mav))
        os.write(master, frame[:7])
        time.sleep(0.05)
        assert link.drain() == [] and not link.pending()
        os.write(master, frame[7:])
        time.sleep(0.05)
        assert [m.get_type() for m in link.drain()] == ["HEARTBEAT"]
    finally:
        link.close()


def test_loop_url_has_no_descriptor_but_is_polled():
    link = open_link("loop://", 4, 191)
    try:
        link.send(link.mav.heartbeat_encode(18, 8, 0, 0, 4))
        assert link.pending()
        assert [m.get_srcSystem() for m in link.drain()] == [4]
    finally:
        link.close()


def test_pty_hang_up_is_survived_and_the_port_recovers_when_reopened(pty_pair):
    """The companion closes its end and opens it again: the bridge's side sees EIO, goes quiet
    (no busy select), and carries bytes again once the other side is back."""
    master, path = pty_pair
    now = [0.0]  # the retry period runs on this clock, not the wall's
    bridge = SerialPort(parse_serial_url(f"fd:{os.dup(master)}"), retry_s=0.5, clock=lambda: now[0])
    os.close(master)
    comp = SerialPort(parse_serial_url(f"{path},57600"))
    try:
        comp.write(b"one")
        time.sleep(0.05)
        assert bridge.read() == b"one"
        comp.close()
        time.sleep(0.05)
        assert bridge.read() == b"" and not bridge.connected
        assert bridge.counters.disconnects == 1
        assert select.select([bridge.fileno()], [], [], 0.05)[0] == []  # quiet while down
        comp = SerialPort(parse_serial_url(f"{path},57600"))
        comp.write(b"two")
        now[0] += 0.4
        assert bridge.read() == b"" and not bridge.connected  # within the retry period: no reopen
        now[0] += 0.2
        end, got = time.monotonic() + 2.0, b""
        while not got and time.monotonic() < end:  # reopened by this read; the bytes may still be in flight
            got = bridge.read()
            if not got:
                select.select([bridge.fileno()], [], [], 0.05)
        assert got == b"two"
        assert bridge.counters.reconnects == 1 and bridge.counters.disconnects == 1
        bridge.write(b"back")
        time.sleep(0.05)
        assert comp.read() == b"back"
    finally:
        bridge.close()
        comp.close()


class DroppingServer:
    """A TCP server for ``socket://`` that echoes bytes back, and can drop its client and stop
    listening for a while (a serial-over-IP adapter rebooting)."""

    def __init__(self, host: str = "127.0.0.1", port: int | None = None):
        self.host = host
        self.port = port or self._free_port(host)
        self.sock = None
        self.conn = None
        self._stop = False
        self.listen()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    @staticmethod
    def _free_port(host: str) -> int:
        with socket.socket() as s:
            s.bind((host, 0))
            return s.getsockname()[1]

    def listen(self):
        s = socket.socket()
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((self.host, self.port))
        s.listen(1)
        s.settimeout(0.02)
        self.sock = s

    def drop(self):
        for s in (self.conn, self.sock):
            if s is not None:
                s.close()
        self.conn = self.sock = None

    def _loop(self):
        while not self._stop:
            sock, conn = self.sock, self.conn
            if sock is not None and conn is None:
                try:
                    c, _ = sock.accept()
                    c.settimeout(0.02)
                    self.conn = c
                except (OSError, socket.timeout):
                    pass
            elif conn is not None:
                try:
                    data = conn.recv(4096)
                    if data:
                        conn.sendall(data)
                except (OSError, socket.timeout):
                    pass
            else:
                time.sleep(0.01)

    def close(self):
        self._stop = True
        self.thread.join(2)
        self.drop()


def test_socket_url_reconnects_after_the_server_drops_and_comes_back():
    before = open_fds()
    server = DroppingServer()
    link = open_link(f"socket://127.0.0.1:{server.port}", 5, 191)
    try:
        def exchange(k, timeout_s=3.0):
            end = time.monotonic() + timeout_s
            while time.monotonic() < end:
                link.send(link.mav.heartbeat_encode(18, 8, 0, k, 4))
                select.select([link.fileno()], [], [], 0.1)
                if [m for m in link.drain() if m.get_type() == "HEARTBEAT" and m.custom_mode == k]:
                    return True
            return False

        assert exchange(1)
        server.drop()
        time.sleep(0.3)
        assert not exchange(2, timeout_s=0.5)  # down: sends are dropped, nothing comes back
        port = link.conn.port
        assert port.counters.disconnects == 1 and not port.connected
        server.listen()
        assert exchange(3)  # reopened within the retry period, messages flow again
        assert port.counters.reconnects == 1 and port.counters.dropped_out > 0
    finally:
        link.close()
        server.close()
    left = {f: os.readlink(f"/proc/self/fd/{f}") for f in open_fds() - before}
    assert not open_fds() - before, left



def _flood(port, writes: int = 4000, size: int = 4096) -> bool:
    """Write ``writes`` x ``size`` bytes (16 MB: more than any loopback socket buffers hold)
    from a thread; True if the writes ended within 60 s (a guard against a hang, not a
    measurement)."""
    done = threading.Event()

    def flood():
        for _ in range(writes):
            port.write(b"x" * size)
        done.set()

    writer = threading.Thread(target=flood, daemon=True)
    writer.start()
    writer.join(60.0)
    return done.is_set()

def test_socket_url_whose_peer_stops_reading_does_not_hang_the_writer():
    """A socket:// peer that is connected but reads nothing: once the kernel's buffers are
    full the writes queue and then drop, counted. pyserial's own non-blocking write retried
    EAGAIN forever (the companion or bridge hung in it at full CPU)."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    accepted = []
    threading.Thread(target=lambda: accepted.append(srv.accept()[0]), daemon=True).start()
    port = SerialPort(parse_serial_url(f"socket://127.0.0.1:{srv.getsockname()[1]}"))
    ended = _flood(port)
    try:
        assert ended, "SerialPort.write hung on a socket:// peer that does not read"
        assert port.connected and port.counters.disconnects == 0
        assert port.counters.dropped_out > 0
        assert port.counters.bytes_out + port.counters.dropped_out <= 4000 * 4096
    finally:
        port.close()
        for c in accepted:
            c.close()
        srv.close()


def test_rfc2217_url_whose_peer_stops_reading_does_not_stall_the_writer():
    """The same for rfc2217://, whose pyserial write is a blocking sendall: it stalled the
    caller for its 5 s socket timeout and then took the link for lost."""
    import serial.rfc2217

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    reading = threading.Event()
    reading.set()
    held = []

    def rfc2217_server():  # answers the option negotiation, then stops reading
        conn, _ = srv.accept()
        held.append(conn)

        class Out:
            write = staticmethod(conn.sendall)

        manager = serial.rfc2217.PortManager(serial.serial_for_url("loop://"), Out())
        conn.settimeout(0.05)
        while reading.is_set():
            try:
                data = conn.recv(1024)
            except socket.timeout:
                continue
            if not data:
                return
            for _ in manager.filter(data):
                pass

    threading.Thread(target=rfc2217_server, daemon=True).start()
    port = SerialPort(parse_serial_url(f"rfc2217://127.0.0.1:{srv.getsockname()[1]}"))
    reading.clear()
    ended = _flood(port)
    try:
        assert ended, "SerialPort.write hung on an rfc2217:// peer that does not read"
        assert port.connected and port.counters.disconnects == 0, port.counters
        assert port.counters.dropped_out > 0
    finally:
        port.close()
        for c in held:
            c.close()
        srv.close()


def test_socket_url_reconnect_does_not_block_on_a_server_that_does_not_answer(monkeypatch):
    """A server that does not complete the TCP handshake (its backlog is full, or the host left
    the network): the reconnect is a non-blocking connect looked at once per retry, not
    pyserial's blocking open (5 s each try, twice per read + write); once the handshake
    completes the port is that socket."""
    import serial

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(0)
    address = srv.getsockname()
    first = []
    threading.Thread(target=lambda: first.append(srv.accept()[0]), daemon=True).start()
    now = [0.0]
    port = SerialPort(parse_serial_url(f"socket://{address[0]}:{address[1]}"), clock=lambda: now[0])
    fillers = []
    blocking_opens = []
    real_for_url = serial.serial_for_url

    def for_url(url, *args, **kw):
        if not kw.get("do_not_open"):
            blocking_opens.append(url)
            raise serial.SerialException(f"{url}: a blocking open, refused by this test")
        return real_for_url(url, *args, **kw)

    try:
        end = time.monotonic() + 10.0
        while not first and time.monotonic() < end:
            time.sleep(0.01)
        for _ in range(3):  # fill the backlog: the kernel drops further SYNs
            f = socket.socket()
            f.setblocking(False)
            f.connect_ex(address)
            fillers.append(f)
        first[0].close()
        _until_lost(port, 10.0)
        monkeypatch.setattr(serial, "serial_for_url", for_url)
        for _ in range(20):  # 20 retry periods with the server not answering
            now[0] += 1.0
            port.read()
            port.write(b"x")
        assert blocking_opens == [] and not port.connected
        for f in fillers:
            f.close()
        srv.settimeout(0.5)
        try:  # the one filler the backlog held: room for the port's connect (the kernel retries its SYN)
            first.append(srv.accept()[0])
        except OSError:
            pass
        end = time.monotonic() + 30.0
        while not port.connected and time.monotonic() < end:
            now[0] += 1.0
            port.read()
            time.sleep(0.05)
        assert port.connected
        port.write(b"y")
        assert port.counters.reconnects == 1 and port.counters.disconnects == 1
        assert blocking_opens == []
    finally:
        port.close()
        for f in fillers + first:
            f.close()
        srv.close()


def test_closing_ports_leaves_no_descriptor(pty_pair):
    master, path = pty_pair
    before = open_fds()
    for _ in range(20):
        p = SerialPort(parse_serial_url(f"{path},57600"))
        p.write(b"x")
        p.close()
    assert not open_fds() - before, "descriptors left open"
    with pytest.raises(SerialOpenError):
        SerialPort(parse_serial_url("/dev/does-not-exist,57600"))
    assert not open_fds() - before, "descriptors left open"


def test_serve_banner_names_every_fc_link_when_some_are_replaced():
    """``--fc-link 2=/dev/pts/6,921600`` is listed; "udpin:...:14601 .. udpin:...:14603" hid it."""
    from sim_bridge.serve import fc_banner

    template = {i: f"udpin:127.0.0.1:{14600 + i}" for i in (1, 2, 3)}
    assert fc_banner(template, False) == "FC links udpin:127.0.0.1:14601 .. udpin:127.0.0.1:14603"
    assert fc_banner({**template, 2: "/dev/pts/6,921600"}, True) == (
        "FC links 1=udpin:127.0.0.1:14601, 2=/dev/pts/6,921600, 3=udpin:127.0.0.1:14603")


def test_serve_banner_names_the_radio_links_in_use():
    """Under `up --serial` every radio node is a pty: the banner lists no UDP radio port."""
    from sim_bridge.serve import radio_banner

    serial = radio_banner(3, "127.0.0.1", 14700, {1: "fd:5", 2: "fd:9", 3: "fd:14"}, 57600)
    assert serial == "radio XBee-emulated serial 1=fd:5, 2=fd:9, 3=fd:14 (57600 baud)"
    assert "udpin" not in serial
    assert radio_banner(3, "127.0.0.1", 14700, {}, 57600) == "radio udpin:127.0.0.1:14701 .. 14703"
    mixed = radio_banner(3, "0.0.0.0", 14700, {2: "socket://10.0.0.7:4001"}, 57600)
    assert mixed == ("radio 1=udpin:0.0.0.0:14701, 3=udpin:0.0.0.0:14703, "
                     "XBee-emulated serial 2=socket://10.0.0.7:4001 (57600 baud)")


class Rfc2217Server:
    """A local RFC 2217 server: each client it accepts is answered as pyserial's PortManager
    answers (over a loop:// port, so it echoes), or, with ``negotiate`` cleared, held open and
    never answered (a TCP port that accepts but speaks no RFC 2217: the client's option
    negotiation waits out its timeout). ``drop()`` closes the clients it holds."""

    def __init__(self):
        self.srv = socket.socket()
        self.srv.bind(("127.0.0.1", 0))
        self.srv.listen(4)
        self.srv.settimeout(0.02)
        self.port = self.srv.getsockname()[1]
        self.negotiate = threading.Event()
        self.negotiate.set()
        self.accepted = 0
        self.conns: list[socket.socket] = []
        self.ended: list[socket.socket] = []  # clients whose end was seen (EOF)
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._accept, daemon=True)]
        self._threads[0].start()

    def _accept(self):
        while not self._stop.is_set():
            try:
                conn, _ = self.srv.accept()
            except (OSError, socket.timeout):
                continue
            self.conns.append(conn)
            self.accepted += 1
            t = threading.Thread(target=self._serve, args=(conn, self.negotiate.is_set()), daemon=True)
            self._threads.append(t)
            t.start()

    def _serve(self, conn, negotiate):
        import serial.rfc2217

        class Out:
            write = staticmethod(conn.sendall)

        manager = serial.rfc2217.PortManager(serial.serial_for_url("loop://"), Out()) if negotiate else None
        conn.settimeout(0.02)
        while not self._stop.is_set():
            try:
                data = conn.recv(1024)
                if manager is not None:
                    for b in manager.filter(data):
                        conn.sendall(b)
                    echo = manager.serial.read(manager.serial.in_waiting)
                    if echo:
                        conn.sendall(echo)
            except socket.timeout:
                continue
            except OSError:
                data = b""
            if not data:
                self.ended.append(conn)
                return

    def drop(self):
        for c in self.conns:
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        self.conns = []

    def close(self):
        self._stop.set()
        for t in self._threads:
            t.join(2)
        self.drop()
        for c in self.ended:
            c.close()
        self.srv.close()


# a read, write or close that does not wait for a blocking call returns well within this on a
# loaded 2-CPU host (a descheduled process or a busy GIL costs tens of ms); each blocking call
# these tests guard against takes at least 0.3 s (pyserial's close sleep, the slow resolver
# below, the rfc2217 negotiation's 3 s), so a regression still fails every time
NO_STALL_S = 0.25


def _until_lost(port, timeout_s: float) -> None:
    """Read ``port`` until it has noticed that its peer went (at most ``timeout_s``)."""
    end = time.monotonic() + timeout_s
    while port.connected and time.monotonic() < end:
        port.read()
        time.sleep(0.01)
    assert not port.connected, f"the port did not notice the lost peer within {timeout_s:g} s"


def _timed(call, *args) -> float:
    t0 = time.monotonic()
    call(*args)
    return time.monotonic() - t0


def test_rfc2217_reconnect_does_not_block_on_a_server_that_does_not_negotiate():
    """pyserial's rfc2217:// open is a blocking TCP connect and then an option negotiation that
    waits up to 3 s for the answers: run in the caller's read(), it stalled a 100 Hz loop for
    ~3.3 s per try. The open runs on a thread of its own; every read and write while it is in
    flight returns at once (NO_STALL_S), one attempt at a time; close() abandons it (its connection is
    ended at once) and wait_closed() sees its thread end."""
    before_fds, before_threads = open_fds(), set(threading.enumerate())
    server = Rfc2217Server()
    port = SerialPort(parse_serial_url(f"rfc2217://127.0.0.1:{server.port}"), retry_s=0.05)
    try:
        assert port.connected and server.accepted == 1
        server.negotiate.clear()  # from now on it accepts and never answers
        server.drop()
        worst, end = 0.0, time.monotonic() + 10.0
        while port.connected and time.monotonic() < end:
            worst = max(worst, _timed(port.read), _timed(port.write, b"x"))
            time.sleep(0.01)
        assert not port.connected and port.counters.disconnects == 1
        end = time.monotonic() + 1.0  # 20 retry periods, an attempt in flight the whole time
        while time.monotonic() < end:
            worst = max(worst, _timed(port.read), _timed(port.write, b"x"))
            time.sleep(0.01)
        assert worst < NO_STALL_S, f"a read or write took {worst * 1000:.0f} ms during the reconnect"
        assert server.accepted == 2, "one attempt in flight at a time (it waits 3 s for an answer)"
        assert not port.connected and port.counters.reconnects == 0
        held = server.conns[-1]
        assert _timed(port.close) < NO_STALL_S
        end = time.monotonic() + 2.0
        while held not in server.ended and time.monotonic() < end:
            time.sleep(0.01)
        assert held in server.ended, "close() left the abandoned attempt's connection open"
        assert port.wait_closed(15.0)
    finally:
        port.close()
        port.wait_closed(15.0)
        server.close()
    assert not open_fds() - before_fds, "descriptors left open"  # (others' may close meanwhile: GC)
    assert {t for t in threading.enumerate() if t.is_alive()} <= before_threads


def test_rfc2217_reconnect_hands_the_port_over_from_its_thread(caplog):
    """The server drops its client and takes the next one: the port reopens on its thread
    (closing the dead port there too: pyserial's close sleeps 0.3 s), the caller's loop picks
    the open port up, bytes flow again and the recovery is logged, as for any other port."""
    before_fds = open_fds()
    server = Rfc2217Server()
    port = SerialPort(parse_serial_url(f"rfc2217://127.0.0.1:{server.port}"), retry_s=0.05)
    fd = port.fileno()
    try:
        server.drop()
        worst, got, end = 0.0, b"", time.monotonic() + 15.0
        with caplog.at_level("WARNING", logger="mavio"):
            while got != b"back" and time.monotonic() < end:
                worst = max(worst, _timed(port.write, b"back" if port.connected else b"-"))
                select.select([port.fileno()], [], [], 0.01)
                t0 = time.monotonic()
                got += port.read()
                worst = max(worst, time.monotonic() - t0)
                if got and got != b"back"[:len(got)]:
                    got = b""  # bytes of the first connection's echo, or of a write before the port was up
        assert got == b"back"
        assert worst < NO_STALL_S, f"a read or write took {worst * 1000:.0f} ms during the reconnect"
        assert port.connected and port.fileno() == fd
        assert port.counters.disconnects == 1 and port.counters.reconnects == 1
        assert any("link recovered after" in r.getMessage() for r in caplog.records)
    finally:
        port.close()
        port.wait_closed(15.0)
        server.close()
    assert not open_fds() - before_fds, "descriptors left open"  # (others' may close meanwhile: GC)


def _echoed(port, data: bytes, now: list[float], timeout_s: float = 5.0) -> bool:
    """Write ``data`` (advancing the port's clock a retry period at a time) until it comes back."""
    got, end = b"", time.monotonic() + timeout_s
    while time.monotonic() < end:
        now[0] += 1.0
        if not got:
            port.write(data)
        select.select([port.fileno()], [], [], 0.02)
        got += port.read()
        if data in got:
            return True
    return False


def test_socket_url_reconnect_does_not_look_the_host_name_up_again(monkeypatch):
    """socket://localhost:PORT: the name is resolved once, by the first open; reconnects go to
    the address that open reached, with no getaddrinfo (a DNS lookup, blocking on a slow or
    absent resolver) in the caller's loop at each retry."""
    before = open_fds()
    server = DroppingServer()
    now = [0.0]
    port = SerialPort(parse_serial_url(f"socket://localhost:{server.port}"), clock=lambda: now[0])
    lookups = []
    real_getaddrinfo = socket.getaddrinfo

    def counting(host, *args, **kw):
        lookups.append(host)
        return real_getaddrinfo(host, *args, **kw)

    monkeypatch.setattr(socket, "getaddrinfo", counting)
    try:
        assert _echoed(port, b"one", now)
        server.drop()
        _until_lost(port, 5.0)
        for _ in range(5):  # five retries, each refused
            now[0] += 1.0
            port.read()
            port.write(b"x")
            time.sleep(0.01)
        assert not port.connected
        server.listen()
        assert _echoed(port, b"two", now)
        assert port.counters.disconnects == 1 and port.counters.reconnects == 1
        assert lookups == []
    finally:
        port.close()
        server.close()
    assert not open_fds() - before, "descriptors left open"


@pytest.mark.parametrize("gone", ["refused", "unreachable"])
def test_socket_url_looks_the_name_up_again_off_the_loop_when_the_address_stops_answering(monkeypatch, gone):
    """The adapter is back at another address (a new DHCP lease; here 127.0.0.2): connects to
    the address the name had fail, so the name is looked up again, on a thread: the resolver
    takes 0.3 s a lookup here and no read or write waits for it (each returns within NO_STALL_S);
    the port reconnects at the new address. An unreachable address (the host left it) is
    looked up again at the first failure; a refused one (a host is there, perhaps another)
    after LOOKUP_AFTER_MISSES of them in a row."""
    import errno

    from mavio.serialport import LOOKUP_AFTER_MISSES

    before = open_fds()
    server = DroppingServer()
    number = server.port
    where = ["127.0.0.1"]
    lookups: list[bool] = []  # per lookup of the adapter's name: made on the caller's thread?
    real_getaddrinfo = socket.getaddrinfo

    def slow_resolver(host, *args, **kw):
        if host == "adapter.test":
            lookups.append(threading.current_thread() is threading.main_thread())
            time.sleep(0.3)
            host = where[0]
        return real_getaddrinfo(host, *args, **kw)

    monkeypatch.setattr(socket, "getaddrinfo", slow_resolver)
    now = [0.0]
    port = SerialPort(parse_serial_url(f"socket://adapter.test:{number}"), clock=lambda: now[0])
    moved = None
    try:
        assert lookups == [True]  # the first open resolves the name (the program is starting)
        assert _echoed(port, b"one", now)
        real_connect_ex = socket.socket.connect_ex

        def connect_ex(sock, address):  # the kernel's answer for a host gone from the network
            if gone == "unreachable" and address == ("127.0.0.1", number):
                return errno.EHOSTUNREACH
            return real_connect_ex(sock, address)

        monkeypatch.setattr(socket.socket, "connect_ex", connect_ex)
        server.close()
        moved = DroppingServer("127.0.0.2", number)
        where[0] = "127.0.0.2"
        worst, end, retries, retries_to_lookup = 0.0, time.monotonic() + 20.0, 0, None
        while port.counters.reconnects == 0 and time.monotonic() < end:
            now[0] += 0.5  # a retry period
            worst = max(worst, _timed(port.read), _timed(port.write, b"ping"))
            time.sleep(0.01)
            retries += not port.connected
            # the lookup started (its thread may not have run yet on a loaded host)
            if retries_to_lookup is None and (port._lookup is not None or len(lookups) > 1):
                retries_to_lookup = retries
        assert port.counters.disconnects == 1 and port.counters.reconnects == 1
        assert retries_to_lookup is not None
        if gone == "unreachable":
            assert retries_to_lookup <= 2
        else:
            assert LOOKUP_AFTER_MISSES <= retries_to_lookup <= LOOKUP_AFTER_MISSES + 2
        assert worst < NO_STALL_S, f"a read or write took {worst * 1000:.0f} ms during the reconnect"
        assert len(lookups) >= 2 and not any(lookups[1:]), lookups  # looked up again, never in the loop
        assert _echoed(port, b"two", now) and moved.conn is not None
    finally:
        port.close()
        port.wait_closed(5.0)
        server.close()
        if moved is not None:
            moved.close()
    assert not open_fds() - before, "descriptors left open"


def test_socket_url_link_loss_does_not_stall_the_caller():
    """The read that finds a socket:// server gone closes the port: pyserial's close sleeps
    0.3 s after it ("for quick reconnects"), 30 periods of a 100 Hz loop; the port closes its
    socket itself and that read returns at once (NO_STALL_S)."""
    before = open_fds()
    server = DroppingServer()
    now = [0.0]
    port = SerialPort(parse_serial_url(f"socket://127.0.0.1:{server.port}"), clock=lambda: now[0])
    try:
        assert _echoed(port, b"one", now)
        server.drop()
        worst, end = 0.0, time.monotonic() + 5.0
        while port.connected and time.monotonic() < end:
            worst = max(worst, _timed(port.read))
            time.sleep(0.01)
        assert not port.connected and port.counters.disconnects == 1
        assert worst < NO_STALL_S, f"the read that found the link lost took {worst * 1000:.0f} ms"
    finally:
        port.close()
        server.close()
    assert not open_fds() - before, "descriptors left open"


def test_socket_url_reconnect_that_is_never_answered_times_out_and_looks_the_name_up_again():
    """The adapter's old address no longer answers at all (a host gone from the network, or
    here a listener whose backlog is full: the SYN is dropped): the kernel would retry that
    connect for about 2 minutes, each retry only looking at it. After CONNECT_TIMEOUT_S it is
    given up as a timed-out connect, so the address counts as stale and the name is looked
    up again (on its thread)."""
    from mavio import serialport

    timeout_s = getattr(serialport, "CONNECT_TIMEOUT_S", 5.0)
    before = open_fds()
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    number = srv.getsockname()[1]
    now = [0.0]
    port = SerialPort(parse_serial_url(f"socket://127.0.0.1:{number}"), clock=lambda: now[0])
    conn, _ = srv.accept()
    full = socket.socket()
    try:
        conn.close()
        srv.close()
        _until_lost(port, 5.0)
        srv = socket.socket()  # back on the port, never accepting, its one backlog place taken
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind(("127.0.0.1", number))
        srv.listen(0)
        full.connect(("127.0.0.1", number))
        started = None
        for _ in range(int(4 * timeout_s / 0.5)):  # retry periods on the port's clock
            now[0] += 0.5
            port.read()
            time.sleep(0.005)
            if port._lookup is not None:  # started (now, or at the latest by this retry)
                started = now[0]
                break
        assert not port.connected
        assert started is not None, "a connect nobody answers was waited on for ever"
        assert timeout_s <= started <= timeout_s + 2.0
    finally:
        port.close()
        port.wait_closed(5.0)
        full.close()
        srv.close()
    assert not open_fds() - before, "descriptors left open"


def test_rfc2217_reopen_waits_for_the_lost_ports_close_only_so_long(monkeypatch):
    """The reopen waits for the lost port's close (a server may take one client at a time),
    but not for ever: a close that hangs delays the reopen by CLOSE_WAIT_S, no more."""
    from mavio import serialport

    monkeypatch.setattr(serialport, "CLOSE_WAIT_S", 0.2, raising=False)
    hang = threading.Event()
    opened = []

    class IO:
        def __init__(self, first):
            self.first = first

        def fileno(self):
            return None

        def read(self, n):
            if self.first:
                raise OSError("connection reset")
            return b"up"

        def write(self, data):
            return len(data)

        def waiting(self):
            return 0

        def close(self):
            if self.first:
                hang.wait(30.0)  # a close that never returns (released at the end)

    def opener(spec, baud):
        opened.append(len(opened))
        return IO(first=len(opened) == 1)

    now = [0.0]
    port = SerialPort(parse_serial_url("rfc2217://127.0.0.1:1"), opener=opener, clock=lambda: now[0])
    try:
        assert port.read() == b"" and not port.connected  # lost; its close hangs on its thread
        got, end = b"", time.monotonic() + 5.0
        while not got and time.monotonic() < end:
            now[0] += 1.0
            got = port.read()
            time.sleep(0.02)
        assert got == b"up", "the reopen waited for a close that hangs"
        assert len(opened) == 2
    finally:
        hang.set()
        port.close()
        port.wait_closed(5.0)
