"""``mavio.link.open_link`` refuses what it cannot open as written, and a udpin port that is
taken (the companion, the ground station and the bridge all open their links there).

* a socket connection string with a port out of range (udpout, tcp too, not only udpin),
  or a string that is neither a connection string nor a device: LinkAddressError (exit 2);
* a udpin port another process listens on, even with SO_REUSEADDR as pymavlink binds:
  LinkOpenError "in use" naming the port (exit 1), and our bound port refuses later binds.
"""

from __future__ import annotations

import socket
import subprocess
import sys

import pytest

from mavio.link import LinkAddressError, LinkOpenError, open_link

HOST = "127.0.0.1"


@pytest.fixture
def held():
    """A udpin link on a free loopback port; yields (link, port)."""
    link = open_link(f"udpin:{HOST}:0", 1, 1, whole_datagrams=True)
    try:
        yield link, link.conn.port.getsockname()[1]
    finally:
        link.close()


@pytest.mark.parametrize("url, needle", [
    ("udpout:127.0.0.1:99999", "port 99999 must be in 1..65535"),
    ("udpout:127.0.0.1:0", "port 0 must be in 1..65535"),
    ("udpout:127.0.0.1:-1", "port -1 must be in 1..65535"),
    ("udpbcast:127.0.0.1:70000", "port 70000"),
    ("tcp:127.0.0.1:99999", "port 99999 must be in 1..65535"),
    ("tcpin:127.0.0.1:99999", "port 99999 must be in 0..65535"),
    ("udpin:127.0.0.1:99999", "port 99999 must be in 0..65535"),
    ("udpout:127.0.0.1:http", "port 'http' is not a number"),
    ("udpout::14550", "must look like udpout:HOST:PORT"),
    ("127.0.0.1:99999", "port 99999"),
    ("garbage", "'garbage' is not one"),
    ("nosuchfile.tlog", "'nosuchfile.tlog' is not one"),
    ("/", "is a directory"),
])
def test_a_connection_string_that_cannot_be_opened_as_written_is_a_usage_error(url, needle):
    with pytest.raises(LinkAddressError) as exc:
        open_link(url, 1, 1)
    assert needle in str(exc.value) and repr(url) in str(exc.value)


def test_an_absent_serial_device_stays_a_run_failure():
    with pytest.raises(LinkOpenError):
        open_link("/dev/ttyNOSUCHDEVICE0,57600", 1, 1)


def test_a_udpin_port_held_by_another_link_is_in_use(held):
    _, port = held
    with pytest.raises(LinkOpenError, match=f"UDP port {port} on 127.0.0.1 is in use"):
        open_link(f"udpin:{HOST}:{port}", 2, 1)


@pytest.mark.parametrize("reuse", [True, False])
def test_a_udpin_port_held_by_any_socket_is_in_use(reuse):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    if reuse:  # as pymavlink's own udpin sockets bind
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind((HOST, 0))
    try:
        port = s.getsockname()[1]
        with pytest.raises(LinkOpenError, match=f"UDP port {port} .* in use"):
            open_link(f"udpin:{HOST}:{port}", 1, 1)
    finally:
        s.close()


def test_our_udpin_port_refuses_a_later_reusing_bind_and_still_works(held):
    link, port = held
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        with pytest.raises(OSError):
            s.bind((HOST, port))
    finally:
        s.close()
    assert link.fileno() == link.conn.port.fileno()
    peer = open_link(f"udpout:{HOST}:{port}", 7, 1)
    try:
        peer.send(peer.mav.heartbeat_encode(1, 1, 0, 0, 0))
        msg = link.recv(2.0)
        assert msg is not None and msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == 7
    finally:
        peer.close()


def test_a_closed_udpin_port_can_be_opened_again(held):
    link, port = held
    link.close()
    again = open_link(f"udpin:{HOST}:{port}", 1, 1)
    again.close()


def _companion(autopilot: str, radio: str, silent_s: float = 3.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "companion.cli", "--sysid", "1", "--autopilot", autopilot,
                           "--radio", radio, "--exit-after-silent", str(silent_s)],
                          capture_output=True, text=True, timeout=60)


def test_a_companion_on_a_taken_udpin_port_exits_1_naming_it(held):
    _, port = held
    p = _companion(f"udpin:{HOST}:{port}", f"udpout:{HOST}:15401")
    assert p.returncode == 1, p.stderr
    last = p.stderr.strip().splitlines()[-1]
    assert "--autopilot" in last and f"UDP port {port}" in last and "in use" in last and "Traceback" not in p.stderr


def test_a_companion_that_hears_nothing_from_its_bridge_says_where_it_sends():
    """A bridge on another machine that never answers (not started, another port or host, a
    firewall, another key): the companion's log names the link and what to check, once."""
    p = _companion(f"udpout:{HOST}:15402", f"udpout:{HOST}:15403", silent_s=11.0)
    assert p.returncode == 0, p.stderr
    hint = [line for line in p.stderr.splitlines() if "nothing received on the autopilot link" in line]
    assert len(hint) == 1, p.stderr
    assert f"udpout:{HOST}:15402" in hint[0] and "--key" in hint[0]


def test_a_companion_with_an_out_of_range_udpout_port_exits_2():
    p = _companion(f"udpout:{HOST}:99999", f"udpout:{HOST}:15401")
    assert p.returncode == 2, p.stderr
    assert "port 99999" in p.stderr.strip().splitlines()[-1] and "Traceback" not in p.stderr


@pytest.mark.parametrize("url, needle", [("garbage", "'garbage'"), ("udpout:127.0.0.1:99999", "port 99999")])
def test_groundstation_refuses_a_bad_connection_string_and_writes_no_tlog(tmp_path, url, needle):
    tlog = tmp_path / "gcs.tlog"
    p = subprocess.run([sys.executable, "-m", "groundstation.cli", "--connect", url, "--tlog", str(tlog),
                        "--headless", "--exit-after", "5"], capture_output=True, text=True, timeout=60,
                       cwd=tmp_path)
    assert p.returncode == 2, p.stderr
    last = p.stderr.strip().splitlines()[-1]
    assert "--connect" in last and needle in last and "Traceback" not in p.stderr
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("flag, url, needle", [("--radio", "garbage", "'garbage' is not one"),
                                               ("--radio", "/dev/ttyUSB0,fast", "baud 'fast'"),
                                               ("--autopilot", "tcp:127.0.0.1:0", "port 0"),
                                               # a mistyped bridge host (separate machines): every send
                                               # failed at debug level and it waited for ever
                                               ("--autopilot", "udpout:bridge-host.invalid:14601",
                                                "host 'bridge-host.invalid' does not resolve"),
                                               ("--radio", "udpout:bridge-host.invalid:14701",
                                                "host 'bridge-host.invalid' does not resolve")])
def test_a_companion_refuses_a_bad_link_by_its_flag(flag, url, needle):
    links = {"--autopilot": f"udpout:{HOST}:15400", "--radio": f"udpout:{HOST}:15401", flag: url}
    p = _companion(links["--autopilot"], links["--radio"])
    assert p.returncode == 2, p.stderr
    last = p.stderr.strip().splitlines()[-1]
    assert last.startswith(f"companion: error: {flag}: ") and needle in last and "Traceback" not in p.stderr


def test_a_bridge_whose_fc_port_is_taken_exits_1_naming_the_vehicle_and_the_flag(held, tmp_path):
    _, port = held  # vehicle 2's FC port of --base-port port - 2
    p = subprocess.run([sys.executable, "-m", "sim_bridge.cli", "serve", "--scenario", "paper-cyclic",
                        "--base-port", str(port - 2), "--no-radio", "--out", str(tmp_path / "run"),
                        "--startup-timeout", "5"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 1, p.stderr
    last = p.stderr.strip().splitlines()[-1]
    assert "FC link of vehicle 2" in last and f"UDP port {port}" in last and "in use" in last, last
    assert "--base-port" in last and "Traceback" not in p.stderr


def test_a_udpout_host_is_not_refused_while_the_resolver_cannot_answer_yet(monkeypatch):
    """A companion started at boot, before its network or DNS is up: getaddrinfo fails with
    EAI_AGAIN ("Temporary failure in name resolution"), which says nothing about the name;
    the link opens (pymavlink resolves the host at each send) instead of exit 2. A name the
    resolver says does not exist (EAI_NONAME) is still refused."""
    from mavio.link import check_url

    def resolver(error):
        def getaddrinfo(host, *args, **kw):
            raise socket.gaierror(error, "resolver says no")
        return getaddrinfo

    monkeypatch.setattr(socket, "getaddrinfo", resolver(socket.EAI_AGAIN))
    assert check_url("udpout:bridge.local:14601") == ("udpout:", "bridge.local", 14601)
    monkeypatch.setattr(socket, "getaddrinfo", resolver(socket.EAI_NONAME))
    with pytest.raises(LinkAddressError, match="host 'bridge.local' does not resolve"):
        check_url("udpout:bridge.local:14601")


def test_an_address_not_available_is_named_as_not_this_hosts_only_for_an_address_it_binds(monkeypatch):
    """EADDRNOTAVAIL from a udpin bind: another machine's address (usage error, exit 2). From
    a tcp: client's connect (no local port left) it says nothing about the address given: a
    run failure with the system's words, not 'not an address of this host'."""
    import errno

    from pymavlink import mavutil

    def unavailable(url, **kw):
        raise OSError(errno.EADDRNOTAVAIL, "Cannot assign requested address")

    monkeypatch.setattr(mavutil, "mavlink_connection", unavailable)
    with pytest.raises(LinkAddressError, match="10.0.0.9 is not an address of this host"):
        open_link("udpin:10.0.0.9:14601", 1, 1)
    with pytest.raises(LinkOpenError) as exc:
        open_link("tcp:10.0.0.9:5760", 1, 1)
    assert "not an address of this host" not in str(exc.value)
    assert "Cannot assign requested address" in str(exc.value)
