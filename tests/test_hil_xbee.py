"""The emulated XBee modem (sim_bridge/xbee.py), the serial-node radio hub (sim_bridge/modemhub.py)
and the bandwidth budget (sim_bridge/uart_budget.py): pure, no processes, no ports.

Times are checked in character times c = 10 bits / baud; a byte written at t is in the DI
buffer at t + c, an RF packet forms RO = 3 c after the last byte or when 100 bytes are in.
"""

from __future__ import annotations

import ast
import collections
import os
from pathlib import Path

import pytest

from sim_bridge import uart_budget
from sim_bridge.modemhub import FrameStream, ModemHub
from sim_bridge.radio import RadioConfig, RadioMedium
from sim_bridge.xbee import XBeeConfig, XBeeConfigError, XBeeModem

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mav  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _modem(**kw) -> tuple[XBeeModem, float]:
    cfg = XBeeConfig(baud=9600, **kw)
    return XBeeModem(cfg), cfg.char_s


def _packets(m: XBeeModem, mac_sends: bool = True) -> list[tuple[float, int]]:
    """Every packet the modem forms, (time in s, size); the MAC sends each at once."""
    out = []
    while (t := m.next_packet_s()) is not None:
        p = m.take_packet(t)
        if mac_sends:
            m.mac_queue(0)
        out.append((t, len(p)))
    return out


# ------------------------------------------------------------------ UART timing

def test_a_character_is_ten_bits_at_the_baud_rate():
    assert XBeeConfig(baud=57600).char_s == pytest.approx(10 / 57600)
    assert XBeeConfig(baud=57600).bytes_per_s == pytest.approx(5760.0)
    assert XBeeConfig(baud=9600, ro_chars=3).ro_s == pytest.approx(3 * 10 / 9600)


def test_serial_output_leaves_one_byte_per_character_time():
    m, c = _modem()
    assert m.rf_receive(bytes(range(10)), 1.0)
    assert m.serial_output(1.0 + 0.5 * c) == b""
    assert m.serial_output(1.0 + 1.0 * c) == bytes([0])
    assert m.serial_output(1.0 + 4.0 * c) == bytes([1, 2, 3])
    assert m.do_bytes(1.0 + 4.0 * c) == 6
    assert m.serial_output(1.0 + 100 * c) == bytes(range(4, 10))
    assert m.counters.uart_out_bytes == 10


def test_back_to_back_rf_packets_queue_on_the_uart():
    m, c = _modem()
    m.rf_receive(b"a" * 5, 0.0)
    m.rf_receive(b"b" * 5, 1 * c)  # arrives while the first is still going out
    assert m.serial_output(5 * c) == b"aaaaa"
    assert m.serial_output(9 * c) == b"bbbb"  # the second starts when the first ends, not at 1 c
    assert m.serial_output(10 * c) == b"b"


def test_host_bytes_reach_the_modem_at_the_baud_rate():
    m, c = _modem()
    m.host_write(bytes(40), 0.0)
    assert m.txbuf_percent(0.0) == 100
    assert m.txbuf_percent(20 * c) == (100 * (202 - 20)) // 202
    assert m.txbuf_percent(40 * c) == (100 * (202 - 40)) // 202
    assert m.next_packet_s() == pytest.approx(43 * c)  # 40 characters + RO


# ------------------------------------------------------------------ packetization

def test_packet_forms_after_ro_character_times_of_silence():
    m, c = _modem()
    m.host_write(bytes(20), 0.0)
    m.host_write(bytes(20), 22 * c)  # a gap of 2 characters after the 20th byte: under RO = 3
    assert _packets(m) == [(pytest.approx(45 * c), 40)]
    assert m.counters.packets_timeout == 1 and m.counters.packets_full == 0


def test_a_gap_longer_than_ro_cuts_the_stream():
    m, c = _modem()
    m.host_write(bytes(20), 0.0)
    m.host_write(bytes(20), 24 * c)  # gap of 4 characters > RO
    assert _packets(m) == [(pytest.approx(23 * c), 20), (pytest.approx(47 * c), 20)]


def test_ro_setting_changes_the_timeout():
    m, c = _modem(ro_chars=10)
    m.host_write(bytes(20), 0.0)
    m.host_write(bytes(20), 24 * c)  # now under RO
    assert _packets(m) == [(pytest.approx(54 * c), 40)]


def test_a_packet_is_cut_at_100_payload_bytes():
    m, c = _modem()
    m.host_write(bytes(range(250)), 0.0)
    assert _packets(m) == [(pytest.approx(100 * c), 100), (pytest.approx(200 * c), 100),
                           (pytest.approx(253 * c), 50)]
    assert m.counters.packets_full == 2 and m.counters.packets_timeout == 1


def test_packets_keep_the_byte_stream_in_order():
    m, c = _modem()
    data = bytes(range(256)) * 2
    m.host_write(data, 0.0)
    got = b""
    while (t := m.next_packet_s()) is not None:
        got += m.take_packet(t)
        m.mac_queue(0)
    assert got == data


def test_take_packet_waits_for_its_time():
    m, c = _modem()
    m.host_write(bytes(10), 0.0)
    assert m.take_packet(12 * c) is None  # due at 13 c
    assert len(m.take_packet(13 * c)) == 10


def test_ro_zero_sends_every_byte_on_its_own():
    m, c = _modem(ro_chars=0)
    m.host_write(b"abc", 0.0)
    assert _packets(m) == [(pytest.approx(1 * c), 1), (pytest.approx(2 * c), 1), (pytest.approx(3 * c), 1)]


# ------------------------------------------------------------------ buffers

def test_di_overflow_drops_and_counts_bytes_while_the_mac_holds_packets():
    m, c = _modem()
    m.host_write(bytes(400), 0.0)
    sizes = [n for _, n in _packets(m, mac_sends=False)]  # the MAC never gets to send
    assert sizes == [100, 100, 2]  # 202 bytes of DI buffer, then every byte is lost
    assert m.counters.di_overflow == 198
    assert m.counters.di_bytes == 202
    assert m.txbuf_percent(1.0) == 0
    m.mac_queue(0)
    assert m.txbuf_percent(1.0) == 100


def test_txbuf_counts_packets_until_the_mac_has_sent_them():
    m, c = _modem()
    m.host_write(bytes(150), 0.0)
    assert m.txbuf_percent(50 * c) == (100 * 152) // 202
    assert len(m.take_packet(100 * c)) == 100
    assert m.txbuf_percent(150 * c) == (100 * (202 - 150)) // 202  # 100 in the MAC + 50 arrived
    m.mac_queue(1)
    assert m.txbuf_percent(150 * c) == (100 * (202 - 150)) // 202
    m.mac_queue(0)  # sent
    assert m.txbuf_percent(150 * c) == (100 * (202 - 50)) // 202


def test_a_refused_packet_leaves_the_di_buffer():
    m, c = _modem()
    m.host_write(bytes(100), 0.0)
    m.take_packet(1.0)
    m.handed(False)
    assert m.counters.mac_refused == 1
    assert m.txbuf_percent(1.0) == 100


def test_do_overflow_drops_whole_rf_packets():
    m, c = _modem()
    assert m.rf_receive(bytes(100), 0.0)
    assert m.rf_receive(bytes(100), 0.0)
    assert not m.rf_receive(bytes(100), 0.0)  # 300 > 202
    assert m.counters.do_overflow_packets == 1 and m.counters.do_overflow_bytes == 100
    assert m.rf_receive(bytes(100), 100 * c)  # 100 bytes drained by then
    assert m.counters.rf_packets_in == 4


def test_host_driver_buffer_limit_drops_the_excess():
    m, c = _modem(host_buffer_bytes=64)
    assert m.host_write(bytes(100), 0.0) == 64
    assert m.counters.host_dropped == 36
    assert m.host_write(bytes(10), 10 * c) == 10  # 10 characters have left the buffer since


def test_config_refuses_unknown_keys_and_bad_values_by_name():
    with pytest.raises(XBeeConfigError, match="xbee.RO is not an XBee setting; accepted: baud"):
        XBeeConfig.from_dict({"RO": 3})
    with pytest.raises(XBeeConfigError, match=r"xbee.max_payload_bytes=200 must be a whole number in 1..116"):
        XBeeConfig(max_payload_bytes=200)
    with pytest.raises(XBeeConfigError, match="di_buffer_bytes=50 must hold one packet"):
        XBeeConfig(di_buffer_bytes=50)
    assert XBeeConfig.from_dict({"ro_chars": 5}).ro_chars == 5


def test_xbee_model_is_pure():
    tree = ast.parse((ROOT / "sim_bridge" / "xbee.py").read_text())
    mods = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    mods |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    # stdlib, and the project's error classes and setting-table helpers (flightcore/errors.py,
    # flightcore/config.py: stdlib only)
    assert mods <= {"__future__", "dataclasses", "math", "numbers", "collections", "typing", "flightcore.errors",
                    "flightcore.config"}, mods


# ------------------------------------------------------------------ the hub with serial nodes

class FakeEndpoint:
    """A serial radio node's port in memory: ``inbox`` is what the companion wrote."""

    mode = "serial"

    def __init__(self, name):
        self.url = name
        self.peer = None
        self.inbox = bytearray()
        self.out = bytearray()
        self.port = type("Port", (), {"counters": type("C", (), {
            "bytes_in": 0, "bytes_out": 0, "dropped_out": 0, "disconnects": 0, "reconnects": 0})()})()

    def fileno(self):
        return -1

    def read_all(self):
        data, self.inbox = bytes(self.inbox), bytearray()
        return data

    def send(self, data):
        self.out += data
        return True

    def close(self):
        pass


class FakeUdp(FakeEndpoint):
    """A UDP node (the ground station) that sends nothing and keeps every datagram."""

    mode = "out"

    def __init__(self, name):
        super().__init__(name)
        self.out = []  # datagrams

    def recv_from_all(self, limit=1000):
        return []

    def send(self, data):
        self.out.append(bytes(data))
        return True


def _encoder(sysid, signed=False):
    m = mav.MAVLink(None, srcSystem=sysid, srcComponent=191)
    if signed:
        m.signing.secret_key = b"k" * 32
        m.signing.sign_outgoing = True
        m.signing.timestamp = 1
    return m


def _hub(n, gcs=False, baud=57600):
    eps = {i: FakeEndpoint(f"fake{i}") for i in range(1, n + 1)}
    udp = {}
    if gcs:
        udp[255] = FakeUdp("gcs")
    medium = RadioMedium(RadioConfig(), sorted(list(eps) + list(udp)), 0)
    return ModemHub(medium, udp, eps, XBeeConfig(baud=baud), None, 0.0), eps, udp


def _parse(data: bytes, signed=False) -> list:
    p = mav.MAVLink(None)
    p.robust_parsing = True
    if signed:
        p.signing.secret_key = b"k" * 32
    return [m for m in p.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"]


def _run(hub, eps, schedule, duration_s, tick_s=0.01):
    """schedule(k, t) -> {node: bytes} written by the companions at tick k."""
    for k in range(int(round(duration_s / tick_s))):
        t = k * tick_s
        for node, data in schedule(k, t).items():
            eps[node].inbox += data
        hub.read()
        hub.submit(t)
        hub.deliver(t)
    hub.deliver(duration_s + 1.0)


def test_frames_split_across_rf_packets_are_put_back_together():
    hub, eps, udp = _hub(2, gcs=True)
    enc = _encoder(1)
    frames = [bytes(mav.MAVLink_local_position_ned_message(k, 1.0, 2.0, -1.0, 0.1, 0.2, 0.3).pack(enc))
              for k in range(6)]
    assert sum(map(len, frames)) > 200  # at least three RF packets, frames cut across them
    _run(hub, eps, lambda k, t: {1: b"".join(frames)} if k == 0 else {}, 0.2)
    assert hub.modems[1].counters.packets >= 3
    got = [m for m in _parse(bytes(eps[2].out)) if m.get_type() == "LOCAL_POSITION_NED"]
    assert [m.time_boot_ms for m in got] == list(range(6))
    gcs_frames = udp[255].out  # the ground station's UDP socket gets whole frames, one per datagram
    assert [bytes(f) for f in gcs_frames if f[7] == 32] == frames


def test_radio_status_reaches_a_serial_node_with_the_modem_txbuf():
    hub, eps, _ = _hub(2)
    _run(hub, eps, lambda k, t: {}, 0.05)
    rs = [m for m in _parse(bytes(eps[1].out)) if m.get_type() == "RADIO_STATUS"]
    assert rs and rs[0].txbuf == 100 and rs[0].get_srcSystem() == 51
    stats = hub.stats()["nodes"]["1"]
    assert stats["modem"]["local_frames"] >= 1 and stats["serial"]["last_txbuf"] == 100


def test_a_radio_status_on_the_air_never_reaches_a_udp_node():
    """A UDP node's RADIO_STATUS is the hub's own: one a serial node put on the air (its host
    wrote it into a transparent modem) is cut out of what the ground station gets, counted;
    the frames around it still arrive. (Another serial node's modem passes it on as bytes,
    as a real transparent-mode modem would: docs/protocol.md, Signing.)"""
    hub, eps, udp = _hub(2, gcs=True)
    enc, radio = _encoder(1), mav.MAVLink(None, srcSystem=51, srcComponent=68)
    forged = bytes(mav.MAVLink_radio_status_message(200, 200, 0, 50, 50, 0, 0).pack(radio))
    hb = bytes(mav.MAVLink_heartbeat_message(2, 0, 0, 0, 4, 3).pack(enc))
    _run(hub, eps, lambda k, t: {1: hb + forged + hb} if k == 10 else {}, 0.5)
    gcs = _parse(b"".join(udp[255].out))
    assert [m.get_srcSystem() for m in gcs if m.get_type() == "HEARTBEAT"] == [1, 1]
    assert [m.txbuf for m in gcs if m.get_type() == "RADIO_STATUS"] == [100, 100]  # the hub's own, t = 0 and 1.5 s
    assert hub.counters.frames_dropped == {"radio_status": 1}


def _broadcasts(n, signed, stagger, duration_s=5.0):
    hub, eps, _ = _hub(n)
    enc = {i: _encoder(i, signed) for i in eps}
    sent = collections.Counter()

    def schedule(k, t):
        out = {}
        for i in eps:
            phase = (i - 1) * 10 // n if stagger else 0
            if (k - phase) % 10 == 0:
                msgs = [mav.MAVLink_local_position_ned_message(k, 1.0, 2.0, -1.0, 0.1, 0.2, 0.3),
                        mav.MAVLink_attitude_message(k, 0.01, 0.02, 0.5, 0.1, 0.1, 0.1)]
                out[i] = b"".join(bytes(m.pack(enc[i])) for m in msgs)
                sent[i] += len(msgs)
        return out

    _run(hub, eps, schedule, duration_s)
    got = sum(len([m for m in _parse(bytes(ep.out), signed) if m.get_srcSystem() != 51]) for ep in eps.values())
    return got / (sum(sent.values()) * (n - 1))


def test_simultaneous_signed_bursts_interleave_and_staggered_ones_do_not():
    """Signed LOCAL_POSITION_NED + ATTITUDE is 106 bytes: two RF packets per burst. When every
    vehicle bursts at once, a receiver's UART gets the packets interleaved and loses the
    frames cut between them; staggered bursts (companion.broadcast_slots) lose nothing."""
    together = _broadcasts(3, signed=True, stagger=False)
    apart = _broadcasts(3, signed=True, stagger=True)
    assert together < 0.9, together
    assert apart == 1.0


def test_frame_stream_skips_garbage_and_mangled_frames():
    enc = _encoder(3)
    good = bytes(mav.MAVLink_heartbeat_message(2, 0, 1, 2, 3, 3).pack(enc))
    bad = bytearray(good)
    bad[12] ^= 0xFF  # CRC no longer matches
    s = FrameStream()
    assert s.feed(b"\x00\x01" + bytes(bad) + good[:5]) == []
    assert s.feed(good[5:]) == [good]
    assert s.skipped_bytes == 2 + len(bad)  # the garbage and every byte of the mangled frame, none of good


# ------------------------------------------------------------------ budget

def test_payload_sizes_match_pymavlink():
    for name, size in uart_budget.PAYLOAD_BYTES.items():
        cls = getattr(mav, f"MAVLink_{name.lower()}_message")
        assert cls.unpacker.size == size, name


def test_budget_at_57600_baud():
    b = uart_budget.budget(57600, 3, 10.0)
    # per second: the state burst at 10 Hz, and at 1 Hz HEARTBEAT, POSITION_TARGET_LOCAL_NED, the
    # three link-health counters, GLOBAL_POSITION_INT, SYS_STATUS and CFG_VER + CFG_ID
    slow = 21 + 63 + 3 * 30 + 40 + 55 + 2 * 30
    assert b.uart_bytes_per_s == 5760.0
    assert b.tx_bytes_per_s == 80 * 10 + slow == 1129
    assert b.rx_bytes_per_s == 2 * 1129 + 21
    assert b.tx_load == pytest.approx(1129 / 5760)
    r, why = uart_budget.max_broadcast_rate_hz(57600, 3)
    assert why == "rx UART" and r == pytest.approx(((5760 - 21) / 2 - slow) / 80, abs=0.01)
    assert uart_budget.budget(57600, 3, r + 0.02).worst[1] > 1.0


def test_signed_budget_counts_the_modems_radio_status_unsigned():
    """The modem's RADIO_STATUS is never signed (docs/hardware.md): 21 bytes, not 34."""
    b = uart_budget.budget(57600, 3, 10.0, signed=True)
    assert b.tx_bytes_per_s == 106 * 10 + 34 + 76 + 3 * 43 + 53 + 68 + 2 * 43 == 1506
    assert b.rx_bytes_per_s == 2 * 1506 + 21


def test_budget_follows_the_companions_rates():
    """The slower messages at the scenario's rates: the link-health counters at 2 Hz add one
    more report of three NAMED_VALUE_INT (90 B) a second; GLOBAL_POSITION_INT at 0.1 Hz
    takes 36 B/s off."""
    from flightcore.companion_settings import CompanionConfig

    base = uart_budget.budget(57600, 3, 10.0).tx_bytes_per_s
    assert uart_budget.budget(57600, 3, 10.0, companion=CompanionConfig(health_rate_hz=2.0)).tx_bytes_per_s \
        == pytest.approx(base + 90)
    assert uart_budget.budget(57600, 3, 10.0, companion=CompanionConfig(global_rate_hz=0.1)).tx_bytes_per_s \
        == pytest.approx(base - 36)


def test_budget_counts_what_a_companion_puts_on_the_radio():
    """Three companions of paper-cyclic flown in process (tests/fleet_harness.py), their FC
    reporting a battery: what each writes on its radio over 10 s of steady flight is within
    the budget's full frames and not more than 8% under them (MAVLink 2 trims trailing zeros)."""
    from companion.config import Setup
    from companion.model import Port
    from fleet_harness import RadioFleet
    from mavio.link import mavlink2

    f = RadioFleet(Setup.load("paper-cyclic"))
    battery = mavlink2.MAVLink_sys_status_message(0, 0, 0, 0, 11100, 500, 90, 0, 0, 0, 0, 0, 0)
    for c in f.comps:
        c.receive(Port.AUTOPILOT, battery)
    sent = [0] * (f.n + 1)
    transmit = f.transmit

    def counted(node, msg):
        transmit(node, msg)
        if f.t >= 5.0:
            sent[node] += len(f.air[-1][1])

    f.transmit = counted
    f.run(15.0)
    budget = uart_budget.vehicle_bytes_per_s(10.0)
    for i in range(f.n):
        per_s = sent[i] / 10.0
        assert 0.92 * budget <= per_s <= budget, (i + 1, per_s, budget)


def test_up_budget_line_uses_the_modems_settings():
    """``up --serial --xbee bits_per_char=11`` (8N2): 57600 / 11 B/s per UART, not 8N1's 5760;
    ``--xbee ro_chars=0`` (every byte an RF packet) fills the channel many times over."""
    from flightcore.companion_settings import CompanionConfig
    from sim_bridge import hil
    from sim_bridge.xbee import XBeeConfig

    companion = CompanionConfig()
    line = hil.budget_note(3, XBeeConfig(), companion, signed=True)
    assert "(5760 B/s per UART)" in line and "sends 1506 B/s (26%)" in line, line
    line = hil.budget_note(3, XBeeConfig(bits_per_char=11), companion, signed=True)
    assert "(5236 B/s per UART)" in line and "receives 3033 B/s (58%)" in line, line
    packets = uart_budget.budget(57600, 3, 10.0, signed=True).channel_load
    assert f"channel {packets:.0%};" in hil.budget_note(3, XBeeConfig(), companion, signed=True)
    bytewise = uart_budget.budget(57600, 3, 10.0, signed=True, packet_bytes=1).channel_load
    assert bytewise > 10 * packets
    line = hil.budget_note(3, XBeeConfig(ro_chars=0), companion, signed=True)
    assert f"channel {bytewise:.0%};" in line and "at most 0.0 Hz" in line and "channel, signed" in line, line
    slower = hil.budget_note(3, XBeeConfig(), CompanionConfig(broadcast_rate_hz=5.0), signed=True)
    assert "broadcasts at 5 Hz" in slower and "sends 976 B/s" in slower, slower


def test_smaller_rf_packets_cost_more_channel():
    """Each packet pays its header, CSMA access and IFS: 40-byte packets (``--xbee
    max_payload_bytes=40``) take more of the channel than 100-byte ones for the same bytes."""
    assert uart_budget.budget(57600, 3, 10.0, packet_bytes=40).channel_load \
        > 1.2 * uart_budget.budget(57600, 3, 10.0).channel_load


def test_channel_binds_when_the_uart_is_fast():
    r, why = uart_budget.max_broadcast_rate_hz(115200, 2)
    assert why == "channel"
    assert uart_budget.budget(115200, 2, r).channel_load <= 1.0 < uart_budget.budget(115200, 2, r + 0.05).channel_load


def test_fc_link_needs_more_than_57600_baud_at_100_hz():
    down, up = uart_budget.fc_link_bytes_per_s(100.0)
    assert down == 80 * 100 + 21 + 55 + 66 and up == 93 * 100 + 21  # + the battery's SYS_STATUS, BATTERY_STATUS
    assert uart_budget.fc_min_baud(100.0) == 93210
    assert uart_budget.fc_min_baud(100.0, signed=True) > 115200 * 0.9


def test_budget_table_prints():
    text = uart_budget.markdown_tables()
    assert "| 57600 |" in text and "N=10" in text
