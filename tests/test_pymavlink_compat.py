"""The pymavlink internals that mavio touches are still there (pyproject.toml bounds the
version; this test says what breaks first on a new one).

mavio.link.Link reads a ``mavudp``'s socket and peer table (``port``, ``udp_server``,
``clients``, ``clients_last_alive``), feeds datagrams to the parser by hand
(``parse_buffer``, ``buf``, ``buf_index``, ``buf_len``, ``expected_length``) and posts
messages (``post_message``), swaps the writer's ``file`` for one batch; mavio.guard wraps
``decode`` and reads ``mavlink_map``, ``x25crc``, ``crc_extra``; mavio.signing replaces
``check_signature`` and ``send`` and sets the ``signing`` fields; mavio.fastpath reads the hot
message classes' layout (``unpacker``, ``orders``, ``lengths``, ...) and moves the parser's counters.
"""

from __future__ import annotations

import inspect
import os
import socket

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from mavio.link import open_link  # noqa: E402

PARSER_ATTRIBUTES = ("buf", "buf_index", "expected_length", "robust_parsing", "signing", "file", "decode",
                     "check_signature", "send", "parse_buffer", "buf_len", "seq")
SIGNING_FIELDS = ("secret_key", "sign_outgoing", "link_id", "timestamp", "allow_unsigned_callback")


def _free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_the_module_level_names_mavio_uses_exist():
    assert isinstance(mavutil.UDP_MAX_PACKET_LEN, int) and mavutil.UDP_MAX_PACKET_LEN >= 1400
    assert mavlink2.HEADER_LEN_V1 == 6
    assert mavlink2.MAVLINK_MSG_ID_UNKNOWN == -2
    assert issubclass(mavlink2.MAVError, Exception)
    assert mavlink2.mavlink_map[mavlink2.MAVLINK_MSG_ID_HEARTBEAT].crc_extra == 50
    crc = mavlink2.x25crc(b"\x01\x02")
    crc.accumulate(b"\x03")
    assert 0 <= crc.crc < 1 << 16
    params = inspect.signature(mavutil.mavlink_connection).parameters
    for name in ("source_system", "source_component", "baud", "input", "autoreconnect", "dialect"):
        assert name in params, name


def test_a_udpin_link_has_the_internals_link_reads_and_parses_by_hand():
    port = _free_port()
    link = open_link(f"udpin:127.0.0.1:{port}", 1, 191, whole_datagrams=True)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.bind(("127.0.0.1", 0))
    try:
        conn = link.conn
        assert isinstance(conn, mavutil.mavudp) and conn.udp_server is True
        assert isinstance(conn.port, socket.socket)
        assert isinstance(conn.clients, set) and isinstance(conn.clients_last_alive, dict)
        assert callable(conn.post_message) and conn.first_byte is False
        mav = conn.mav
        for name in PARSER_ATTRIBUTES:
            assert hasattr(mav, name), name
        for name in SIGNING_FIELDS:
            assert hasattr(mav.signing, name), name
        assert mav.buf_len() == 0 and mav.expected_length == mavlink2.HEADER_LEN_V1 + 2
        # one datagram through Link's own reading and parsing path, and a peer learnt from it
        frame = mavlink2.MAVLink(None, srcSystem=2, srcComponent=1).heartbeat_encode(2, 0, 0, 0, 0).pack(
            mavlink2.MAVLink(None, srcSystem=2, srcComponent=1))
        tx.sendto(frame, ("127.0.0.1", port))
        msg = link.recv(2.0)
        assert msg is not None and msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == 2
        assert conn.clients == {tx.getsockname()}
        assert "HEARTBEAT" in conn.messages  # post_message kept pymavlink's own bookkeeping
    finally:
        tx.close()
        link.close()


def test_the_internals_the_fast_path_reads_are_there():
    """mavio.fastpath packs and decodes the hot messages from the message classes' own
    layout and moves the parser's and the signing's counters as pymavlink does."""
    from mavio import fastpath

    for cls in fastpath.HOT_MESSAGES:
        for name in ("id", "msgname", "crc_extra", "unpacker", "ordered_fieldnames", "array_lengths", "lengths",
                     "orders", "fieldtypes", "fieldnames"):
            assert hasattr(cls, name), (cls.__name__, name)
        assert len(cls.orders) == len(cls.fieldnames) == len(cls.lengths)
        assert cls.unpacker.size == sum(
            {"float": 4, "uint32_t": 4, "uint64_t": 8, "uint8_t": 1}[t] * max(1, n)
            for t, n in zip([cls.fieldtypes[cls.fieldnames.index(f)] for f in cls.ordered_fieldnames],
                            cls.array_lengths))
    mav = mavlink2.MAVLink(None)
    for name in ("total_bytes_received", "total_packets_received", "total_receive_errors", "total_packets_sent",
                 "total_bytes_sent", "callback", "send_callback", "srcSystem", "srcComponent"):
        assert hasattr(mav, name), name
    for name in ("sig_count", "goodsig_count", "badsig_count", "unsigned_count", "reject_count"):
        assert isinstance(getattr(mav.signing, name), int), name
    assert callable(mavlink2.MAVLink_header) and callable(mavlink2.MAVLink_bad_data)
    assert mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN == 13 and mavlink2.MAVLINK_IFLAG_SIGNED == 1
