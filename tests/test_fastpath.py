"""mavio.fastpath against pymavlink: the same frames, the same decoded messages, the same
counters, signed and unsigned; and mavio.link's use of it over a real loopback socket."""

from __future__ import annotations

import os
import socket
import time

os.environ.setdefault("MAVLINK20", "1")

import pytest  # noqa: E402
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from mavio import fastpath  # noqa: E402
from mavio.link import open_link  # noqa: E402
from mavio.signing import Signer  # noqa: E402

KEY = bytes(range(32))
F32 = st.floats(width=32, allow_nan=False)
U32 = st.integers(0, 2**32 - 1)
U64 = st.integers(0, 2**64 - 1)
ZEROISH = st.one_of(st.just(0.0), F32)  # zeros at the end exercise the payload cut


_ENC = mavlink2.MAVLink(None)


def _msg(kind: str, fields: list):
    return getattr(_ENC, kind.lower() + "_encode")(*fields)


def _pair(sysid=7, compid=191, signed=False, seq=0, stamp=123456789):
    """Two packers in the same state: one for pymavlink, one for the fast path."""
    out = []
    for _ in range(2):
        mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        mav.seq = seq
        if signed:
            mav.signing.secret_key = KEY
            mav.signing.sign_outgoing = True
            mav.signing.link_id = 3
            mav.signing.timestamp = stamp
        out.append(mav)
    return out


MSGS = st.one_of(
    st.tuples(st.just("ATTITUDE"), st.tuples(U32, *[ZEROISH] * 6)),
    st.tuples(st.just("LOCAL_POSITION_NED"), st.tuples(U32, *[ZEROISH] * 6)),
    st.tuples(st.just("HIL_ACTUATOR_CONTROLS"),
              st.tuples(U64, st.lists(ZEROISH, min_size=16, max_size=16), st.integers(0, 255), U64)),
)


@settings(max_examples=300, deadline=None)
@given(MSGS, st.booleans(), st.integers(0, 255), st.integers(1, 255), st.integers(0, 255))
def test_a_fast_frame_is_pymavlinks_frame(kind_fields, signed, seq, sysid, compid):
    kind, fields = kind_fields
    ref_mav, fast_mav = _pair(sysid, compid, signed, seq)
    ref_msg, fast_msg = _msg(kind, list(fields)), _msg(kind, list(fields))
    ref = ref_msg.pack(ref_mav)
    fast = fastpath.pack(fast_mav, fast_msg)
    assert fast == ref
    assert fast_mav.signing.timestamp == ref_mav.signing.timestamp  # one step per signed frame
    assert fast_msg._msgbuf == ref_msg._msgbuf and fast_msg._payload == ref_msg._payload
    assert fast_msg._crc == ref_msg._crc
    assert vars(fast_msg._header) == vars(ref_msg._header)


SCALAR_MSGS = st.one_of(
    st.tuples(st.just("ATTITUDE"), st.tuples(U32, *[ZEROISH] * 6)),
    st.tuples(st.just("LOCAL_POSITION_NED"), st.tuples(U32, *[ZEROISH] * 6)),
)


@settings(max_examples=200, deadline=None)
@given(SCALAR_MSGS, st.booleans(), st.integers(0, 255))
def test_packing_fields_without_a_message_gives_pymavlinks_frame(kind_fields, signed, seq):
    kind, fields = kind_fields
    ref_mav, fast_mav = _pair(9, 1, signed, seq)
    ref = _msg(kind, list(fields)).pack(ref_mav)
    cls = type(_msg(kind, list(fields)))
    assert fastpath.covers_fields(cls)
    assert fastpath.pack_fields(fast_mav, cls, fields) == ref
    assert fast_mav.signing.timestamp == ref_mav.signing.timestamp


def test_pack_fields_takes_only_scalar_hot_messages():
    mav = mavlink2.MAVLink(None)
    assert not fastpath.covers_fields(mavlink2.MAVLink_hil_actuator_controls_message)
    assert not fastpath.covers_fields(mavlink2.MAVLink_heartbeat_message)
    with pytest.raises(ValueError, match="HIL_ACTUATOR_CONTROLS"):
        fastpath.pack_fields(mav, mavlink2.MAVLink_hil_actuator_controls_message, (0, [0.0] * 16, 0, 0))
    with pytest.raises(KeyError):
        fastpath.pack_fields(mav, mavlink2.MAVLink_heartbeat_message, (2, 0, 0, 0, 0))


def _decoder(signed: bool, signer: Signer | None = None):
    mav = mavlink2.MAVLink(None)
    mav.robust_parsing = True
    if signer is not None:
        signer.attach(mav)
    elif signed:
        mav.signing.secret_key = KEY
    return mav


def _same_message(a, b) -> None:
    assert type(a) is type(b)
    assert a.to_dict() == b.to_dict()
    for attr in ("_signed", "_link_id", "_msgbuf", "_payload", "_crc", "_type", "_fieldnames"):
        assert getattr(a, attr) == getattr(b, attr), attr
    assert vars(a._header) == vars(b._header)
    # every other attribute too (a string's raw bytes, extension fields)
    assert {k: v for k, v in vars(a).items() if k != "_header"} == {k: v for k, v in vars(b).items() if k != "_header"}


PARSER_COUNTERS = ("total_bytes_received", "total_packets_received", "total_receive_errors")
SIGNING_COUNTERS = ("sig_count", "goodsig_count", "badsig_count", "unsigned_count", "reject_count")


def _counters(mav) -> tuple:
    return (tuple(getattr(mav, c) for c in PARSER_COUNTERS), tuple(getattr(mav.signing, c) for c in SIGNING_COUNTERS))


@settings(max_examples=300, deadline=None)
@given(MSGS, st.booleans(), st.integers(0, 255))
def test_pymavlink_decodes_a_fast_frame_and_the_fast_decoder_agrees(kind_fields, signed, seq):
    kind, fields = kind_fields
    _, tx = _pair(9, 1, signed, seq, stamp=Signer(KEY).now())
    frame = fastpath.pack(tx, _msg(kind, list(fields)))
    ref_mav = _decoder(signed, Signer(KEY) if signed else None)
    fast_mav = _decoder(signed, Signer(KEY) if signed else None)
    got = ref_mav.parse_buffer(frame)
    assert got is not None and len(got) == 1 and got[0].get_type() == kind
    fast = fastpath.decode_frame(fast_mav, frame)
    assert fast is not None
    _same_message(fast, got[0])
    assert fast.get_signed() is signed
    assert _counters(fast_mav) == _counters(ref_mav)


_INTS = {"uint8_t": (0, 255), "int8_t": (-128, 127), "uint16_t": (0, 2**16 - 1), "int16_t": (-2**15, 2**15 - 1),
         "uint32_t": (0, 2**32 - 1), "int32_t": (-2**31, 2**31 - 1), "uint64_t": (0, 2**64 - 1),
         "int64_t": (-2**63, 2**63 - 1)}


def _field(kind: str, n: int):
    """Random values of one declared field of type ``kind`` (array length ``n``, 0: scalar)."""
    if kind == "char":
        return st.binary(max_size=n)  # NULs and bytes outside ASCII included
    base = ZEROISH if kind == "float" else st.floats(allow_nan=False) if kind == "double" else st.integers(*_INTS[kind])
    return st.lists(base, min_size=n, max_size=n) if n else base


def _fields_of(cls):
    length = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    return st.tuples(*[_field(kind, length[name]) for name, kind in zip(cls.fieldnames, cls.fieldtypes)])


DECODED = st.sampled_from(fastpath.DECODED_MESSAGES).flatmap(lambda cls: st.tuples(st.just(cls), _fields_of(cls)))


@settings(max_examples=400, deadline=None)
@given(DECODED, st.booleans(), st.integers(0, 255))
def test_the_fast_decoder_reads_pymavlinks_frames_of_the_other_decoded_messages(cls_fields, signed, seq):
    """HEARTBEAT, SYS_STATUS, BATTERY_STATUS, ... (strings, arrays, extensions): packed by
    pymavlink, decoded by pymavlink's parser and by decode_frame into the same message."""
    cls, fields = cls_fields
    _, tx = _pair(9, 1, signed, seq, stamp=Signer(KEY).now())
    frame = bytes(cls(*fields).pack(tx))
    ref_mav = _decoder(signed, Signer(KEY) if signed else None)
    fast_mav = _decoder(signed, Signer(KEY) if signed else None)
    got = ref_mav.parse_buffer(frame)
    assert got is not None and len(got) == 1 and type(got[0]) is cls
    fast = fastpath.decode_frame(fast_mav, frame)
    assert fast is not None
    _same_message(fast, got[0])
    assert _counters(fast_mav) == _counters(ref_mav)


def _signed_frame(kind="ATTITUDE", stamp=None, key=KEY, sysid=4):
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.timestamp = Signer(KEY).now() if stamp is None else stamp
    fields = {"ATTITUDE": [10, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6],
              "LOCAL_POSITION_NED": [10, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3],
              "HIL_ACTUATOR_CONTROLS": [10_000, [1.0, 0.1, 0.2, 0.3] + [0.0] * 12, 128, 0]}[kind]
    return _msg(kind, fields).pack(mav)


@pytest.mark.parametrize("case", ["wrong_key", "replay", "future", "unsigned_on_signed_link", "bad_crc",
                                  "bad_flags", "short", "long"])
def test_a_refused_or_odd_frame_is_refused_the_same_way_or_left_to_pymavlink(case):
    now = Signer(KEY).now()
    frame = bytearray(_signed_frame())
    if case == "wrong_key":
        frame = bytearray(_signed_frame(key=bytes(32)))
    elif case == "future":
        frame = bytearray(_signed_frame(stamp=now + 3600 * 100_000))
    elif case == "unsigned_on_signed_link":
        mav = mavlink2.MAVLink(None, srcSystem=4, srcComponent=1)
        frame = bytearray(_msg("ATTITUDE", [10, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6]).pack(mav))
    elif case == "bad_crc":
        frame[12] ^= 0xFF
    elif case == "bad_flags":
        frame[2] |= 0x02
    elif case == "short":
        frame = frame[:-1]
    elif case == "long":
        frame += b"\x00"
    results = []
    for fast in (False, True):
        signer = Signer(KEY)
        mav = _decoder(True, signer)
        if case == "replay":  # the stream has seen this stamp already
            assert mav.parse_buffer(bytes(frame))[0].get_type() == "ATTITUDE"
        if fast:
            m = fastpath.decode_frame(mav, bytes(frame))
            if m is None:  # not for the fast path: nothing was checked or counted
                assert signer.counters.as_dict() == Signer(KEY).counters.as_dict() or case == "replay"
                assert case in ("unsigned_on_signed_link", "bad_crc", "bad_flags", "short", "long")
                m = (mav.parse_buffer(bytes(frame)) or [None])[0]
        else:
            m = (mav.parse_buffer(bytes(frame)) or [None])[0]
        results.append((None if m is None else (m.get_type(), getattr(m, "reason", None)),
                        _counters(mav), signer.counters.as_dict()))
    assert results[0] == results[1]
    if case in ("wrong_key", "replay", "future"):
        assert results[1][0] == ("BAD_DATA", "Invalid signature")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_link_sends_fast_frames_a_pymavlink_parser_reads_and_reads_a_mixed_datagram_in_order():
    port = _free_port()
    rx = open_link(f"udpin:127.0.0.1:{port}", 1, 1, whole_datagrams=True, signer=Signer(KEY))
    tx = open_link(f"udpout:127.0.0.1:{port}", 2, 191, signer=Signer(KEY))
    try:
        with tx.batch():  # one datagram: a hot frame, a pymavlink one, hot ones again
            tx.send(tx.mav.attitude_encode(5, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0))
            tx.send(tx.mav.heartbeat_encode(2, 0, 0, 0, 0))
            tx.send(tx.mav.local_position_ned_encode(5, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0))
            tx.send(tx.mav.hil_actuator_controls_encode(5000, [1.0, 0.0, 0.0, 0.0] + [0.0] * 12, 128, 0))
        assert tx.counters.sent == 4 and tx.mav.seq == 4 and tx.mav.total_packets_sent == 4
        got = [rx.recv(2.0)] + rx.drain()
        assert [m.get_type() for m in got] == ["ATTITUDE", "HEARTBEAT", "LOCAL_POSITION_NED",
                                               "HIL_ACTUATOR_CONTROLS"]
        assert [m.get_seq() for m in got] == [0, 1, 2, 3]
        assert all(m.get_signed() for m in got)
        assert got[2].z == pytest.approx(-3.0, abs=1e-6) and got[3].controls[0] == pytest.approx(1.0, abs=1e-6)
        assert rx.signer.counters.accepted == 4 and rx.counters.bad_frames == 0
        assert "LOCAL_POSITION_NED" in rx.conn.messages and rx.conn.mav_loss == 0  # post_message ran
        # a pymavlink parser with the key reads the same frames from their bytes
        ref = _decoder(True, Signer(KEY))
        again = ref.parse_buffer(b"".join(bytes(m._msgbuf) for m in got))
        assert [m.to_dict() for m in again] == [m.to_dict() for m in got]
    finally:
        tx.close()
        rx.close()


def test_a_datagram_with_garbage_after_a_hot_frame_keeps_the_frame_and_counts_the_garbage():
    port = _free_port()
    rx = open_link(f"udpin:127.0.0.1:{port}", 1, 1, whole_datagrams=True, signer=Signer(KEY))
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        good = _signed_frame("LOCAL_POSITION_NED", sysid=2)
        s.sendto(good + b"\x01\x02\x03" + good[:20], ("127.0.0.1", port))
        got = [rx.recv(2.0)] + rx.drain()
        assert [m.get_type() for m in got if m is not None] == ["LOCAL_POSITION_NED"]
        assert rx.counters.drops.get("bad_prefix", 0) >= 1 and rx.counters.drops.get("truncated") == 1
    finally:
        s.close()
        rx.close()



def test_a_direct_reader_takes_its_messages_as_they_are_parsed_and_leaves_the_rest_queued_in_order():
    """Link.set_direct: each frame of a direct id goes to the reader with its sender and
    declared fields (checked and counted as recv counts it); one it declines is queued, as
    a LeanMessage, in its datagram's order with the other messages; a frame whose signature
    fails never reaches it (counted as before); and the udpin link learns its peer from a
    datagram whose only valid frames were taken."""
    port = _free_port()
    rx = open_link(f"udpin:127.0.0.1:{port}", 1, 1, whole_datagrams=True, signer=Signer(KEY))
    tx = open_link(f"udpout:127.0.0.1:{port}", 2, 191, signer=Signer(KEY))
    ids = (mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink2.MAVLINK_MSG_ID_ATTITUDE)
    rx.set_lean(ids)
    taken: list = []

    def take(msgid, src, comp, fields):
        taken.append((msgid, src, comp, tuple(fields)))
        return msgid == mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED and fields[0] < 100

    rx.set_direct(ids, take)
    try:
        with tx.batch():  # one datagram: taken, pymavlink's, taken, declined
            tx.send(tx.mav.local_position_ned_encode(5, 1.0, 2.0, -3.0, 0.5, 0.0, 0.0))
            tx.send(tx.mav.heartbeat_encode(2, 0, 0, 0, 0))
            tx.send(tx.mav.local_position_ned_encode(6, 1.5, 2.5, -3.5, 0.0, 0.0, 0.0))
            tx.send(tx.mav.attitude_encode(7, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0))
        got = [rx.recv(2.0)] + rx.drain()
        assert [m.get_type() for m in got] == ["HEARTBEAT", "ATTITUDE"]
        assert isinstance(got[1], fastpath.LeanMessage) and got[1].get_seq() == 3 and got[1].get_signed()
        assert [t[:3] for t in taken] == [(32, 2, 191), (32, 2, 191), (30, 2, 191)]
        assert taken[1][3] == pytest.approx((6, 1.5, 2.5, -3.5, 0.0, 0.0, 0.0), abs=1e-6)
        assert rx.counters.received == 4 and rx.counters.by_type == {"LOCAL_POSITION_NED": 2, "HEARTBEAT": 1,
                                                                     "ATTITUDE": 1}
        assert rx.signer.counters.accepted == 4 and rx.mav.total_packets_received == 4
        assert len(rx.conn.clients) == 1  # the peer was learnt
        # a peer learnt from a datagram of taken frames only
        rx.conn.clients, rx._peers = set(), None
        tx.send(tx.mav.local_position_ned_encode(8, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0))
        assert rx.recv(2.0) is None and taken[-1][3][0] == 8 and len(rx.conn.clients) == 1
        # a forged signature: dropped and counted, never offered
        bad = bytearray(_signed_frame("LOCAL_POSITION_NED", sysid=2))
        bad[-1] ^= 0xFF
        n = len(taken)
        tx.conn.write(bytes(bad))
        assert rx.recv(2.0) is None and len(taken) == n
        assert rx.signer.counters.bad_signature == 1 and rx.counters.drops.get("signature") == 1
        rx.set_direct(ids, None)  # off again: every message queued
        tx.send(tx.mav.local_position_ned_encode(9, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0))
        m = rx.recv(2.0)
        assert m is not None and m.get_type() == "LOCAL_POSITION_NED" and len(taken) == n
        with pytest.raises(ValueError, match="whole datagrams"):
            tx.set_direct(ids, take)
    finally:
        tx.close()
        rx.close()


def test_a_screen_drops_unwanted_frames_before_any_check_and_counts_them():
    """Link.set_screen: a frame of a screened id that its reader does not want is dropped
    unchecked (no signature check, no decode: the signer counts nothing for it, a forged one
    included) and counted in counters.screened; a wanted one is checked and read as before."""
    port = _free_port()
    rx = open_link(f"udpin:127.0.0.1:{port}", 1, 1, whole_datagrams=True, signer=Signer(KEY))
    tx = open_link(f"udpout:127.0.0.1:{port}", 2, 191, signer=Signer(KEY))
    shown: list = []
    rx.set_screen([mavlink2.MAVLINK_MSG_ID_NAMED_VALUE_INT],
                  lambda frame: shown.append(bytes(frame)) or frame[18:22] == b"CFG_")
    try:
        with tx.batch():
            tx.send(tx.mav.named_value_int_encode(5, b"SIG_DROP", 3))
            tx.send(tx.mav.named_value_int_encode(5, b"CFG_VER", 2))
            tx.send(tx.mav.heartbeat_encode(2, 0, 0, 0, 0))
        got = [rx.recv(2.0)] + rx.drain()
        assert [m.get_type() for m in got] == ["NAMED_VALUE_INT", "HEARTBEAT"] and got[0].value == 2
        assert len(shown) == 2 and rx.counters.screened == 1 and rx.counters.received == 2
        assert rx.signer.counters.accepted == 2 and rx.mav.total_packets_received == 2
        forged = bytearray(bytes(shown[0]))
        forged[-1] ^= 0xFF  # a bad signature nobody checks: screened out all the same
        tx.conn.write(bytes(forged))
        assert rx.recv(2.0) is None and rx.counters.screened == 2 and rx.signer.counters.bad_signature == 0
        with pytest.raises(ValueError, match="whole datagrams"):
            tx.set_screen([mavlink2.MAVLINK_MSG_ID_NAMED_VALUE_INT], lambda frame: True)
    finally:
        tx.close()
        rx.close()


def test_send_fields_sends_what_a_batch_of_sends_sends():
    """Link.send_fields against Link.batch + send on two links in the same state: the same
    datagrams byte for byte, the same sequence numbers and counters; a class it does not
    pack goes through send; inside a batch its frames join the batch's datagram."""
    att = (mavlink2.MAVLink_attitude_message, (5, 0.1, -0.2, 3.0, 0.0, 0.01, 0.0))
    lpn = (mavlink2.MAVLink_local_position_ned_message, (5, 1.0, 2.0, -3.0, 0.5, 0.0, 0.0))
    hil = (mavlink2.MAVLink_hil_actuator_controls_message, (5000, [1.0, 0.0, 0.0, 0.0] + [0.0] * 12, 128, 0))
    hb = (mavlink2.MAVLink_heartbeat_message, (2, 0, 0, 0, 0, 2))

    def by_sends(tx):
        for group in ((att, lpn), (lpn, hil), (hb, att)):
            with tx.batch():
                for cls, fields in group:
                    tx.send(cls(*fields))

    def by_fields(tx):
        tx.send_fields((att, lpn))
        tx.send_fields((lpn, hil))
        with tx.batch():
            tx.send(hb[0](*hb[1]))
            tx.send_fields((att,))

    got = []
    for how in (by_sends, by_fields):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx:
            rx.bind(("127.0.0.1", 0))
            rx.settimeout(2.0)
            tx = open_link(f"udpout:127.0.0.1:{rx.getsockname()[1]}", 2, 191)
            try:
                how(tx)
                got.append(([rx.recv(4096) for _ in range(3)], tx.counters.sent, tx.mav.seq,
                            tx.mav.total_packets_sent, tx.mav.total_bytes_sent))
            finally:
                tx.close()
    assert got[1] == got[0]
    assert got[0][1:4] == (6, 6, 6)
    frames = _decoder(False).parse_buffer(b"".join(got[1][0]))
    assert [m.get_type() for m in frames] == ["ATTITUDE", "LOCAL_POSITION_NED", "LOCAL_POSITION_NED",
                                              "HIL_ACTUATOR_CONTROLS", "HEARTBEAT", "ATTITUDE"]
    assert frames[1].z == pytest.approx(-3.0, abs=1e-6) and frames[0].yaw == pytest.approx(3.0, abs=1e-6)


def test_drain_reads_at_most_the_datagrams_it_is_told_and_no_failed_read():
    """A whole-datagram link drained with reads=1 returns one datagram's messages and reads the
    socket once (no failed read after it); the rest wait, in order, for the next drain."""
    port = _free_port()
    rx = open_link(f"udpin:127.0.0.1:{port}", 1, 1, whole_datagrams=True)
    tx = open_link(f"udpout:127.0.0.1:{port}", 2, 191)
    att = (mavlink2.MAVLink_attitude_message, (5, 0.1, -0.2, 3.0, 0.0, 0.01, 0.0))
    lpn = (mavlink2.MAVLink_local_position_ned_message, (5, 1.0, 2.0, -3.0, 0.5, 0.0, 0.0))
    reads = []
    read = rx._read_datagram

    def counted():
        data = read()
        reads.append(len(data))
        return data

    rx._read_datagram = counted  # type: ignore[method-assign]
    try:
        tx.send_fields((att, lpn))
        tx.send_fields((lpn,))
        tx.send_fields((att, lpn))
        select_readable(rx, 2.0)
        time.sleep(0.05)  # all three datagrams in the socket
        first = rx.drain(reads=1)
        assert [m.get_type() for m in first] == ["ATTITUDE", "LOCAL_POSITION_NED"]
        assert len(reads) == 1 and reads[0] > 0 and not rx.pending()
        assert rx.drain(reads=0) == [] and len(reads) == 1
        assert [m.get_type() for m in rx.drain(reads=1)] == ["LOCAL_POSITION_NED"]
        rest = rx.drain()  # until the socket has none: one more read finds nothing
        assert [m.get_type() for m in rest] == ["ATTITUDE", "LOCAL_POSITION_NED"]
        assert [n > 0 for n in reads] == [True, True, True, False]
        assert [m.get_seq() for m in first + rest] == [0, 1, 3, 4]
    finally:
        tx.close()
        rx.close()


def select_readable(link, timeout_s: float) -> None:
    import select

    r, _, _ = select.select([link.fileno()], [], [], timeout_s)
    assert r, "nothing arrived"



def _runner_on_udp(peer_compid: int):
    """Paper-cyclic vehicle 1's runner on an autopilot and a radio link (udpin, whole
    datagrams), and a sender (sysid 2, ``peer_compid``) towards each."""
    from companion.runner import Runner
    from companion.vehicle import Companion

    links, peers = {}, {}
    for name in ("ap", "radio"):
        port = _free_port()
        links[name] = open_link(f"udpin:127.0.0.1:{port}", 1, 191, whole_datagrams=True)
        peers[name] = open_link(f"udpout:127.0.0.1:{port}", 2, peer_compid)
    c = Companion.from_scenario(1, "paper-cyclic")
    return c, Runner(c, links["ap"], links["radio"]), links, peers


def test_the_companion_loop_reads_its_autopilot_a_datagram_per_pass_and_the_radio_until_empty():
    """companion.runner: a pass over the autopilot link reads one datagram (no failed read
    after it), the next pass the next, each message once and in order; the radio link is read
    until it is empty (in lockstep every frame sent before a state is handled before its step)."""
    from companion.model import Port

    att = (mavlink2.MAVLink_attitude_message, (5, 0.1, -0.2, 3.0, 0.0, 0.0, 0.0))
    hb = (mavlink2.MAVLink_heartbeat_message, (2, 0, 0, 0, 0, 2))
    c, runner, links, peers = _runner_on_udp(peer_compid=1)
    seen = []
    c.receive = lambda p, msg: seen.append((p, msg.get_seq())) or []  # type: ignore[method-assign]
    reads = {name: 0 for name in links}
    for name, link in links.items():
        def counted(read=link._read_datagram, name=name):
            reads[name] += 1
            return read()
        link._read_datagram = counted  # type: ignore[method-assign]
    try:
        for name in ("ap", "radio"):
            peers[name].send_fields((att, att))
            peers[name].send_fields((hb,))
            select_readable(links[name], 2.0)
        time.sleep(0.05)
        runner._drain(Port.AUTOPILOT)
        assert seen == [(Port.AUTOPILOT, 0), (Port.AUTOPILOT, 1)] and reads["ap"] == 1
        runner._drain(Port.AUTOPILOT)
        assert seen[2:] == [(Port.AUTOPILOT, 2)] and reads["ap"] == 2
        runner._drain(Port.RADIO)  # both datagrams, then the read that finds nothing
        assert seen[3:] == [(Port.RADIO, 0), (Port.RADIO, 1), (Port.RADIO, 2)] and reads["radio"] == 3
    finally:
        for link in (*links.values(), *peers.values()):
            link.close()


@pytest.mark.parametrize("drain_limit", [1000, 1])
def test_a_pass_that_finds_the_state_ready_reads_the_radio_first_with_no_second_readiness_check(
        drain_limit, monkeypatch):
    """companion.runner: when one readiness check finds both the radio and the state's
    datagram waiting, the radio is read to its end before the state is stepped and the step
    adds no readiness check of its own (a system call per state); a radio read cut short
    (DRAIN_LIMIT 1: one message per read) leaves the step its check, which reads the rest
    before the step."""
    from companion import runner as runner_mod
    from companion.model import Port

    monkeypatch.setattr(runner_mod, "DRAIN_LIMIT", drain_limit)
    att = (mavlink2.MAVLink_attitude_message, (5, 0.1, -0.2, 3.0, 0.0, 0.0, 0.0))
    pos = (mavlink2.MAVLink_local_position_ned_message, (5, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0))
    c, runner, links, peers = _runner_on_udp(peer_compid=191)
    seen = []
    c.receive = lambda p, msg: seen.append((p, msg.get_type())) or []  # type: ignore[method-assign]
    waits = []
    wait = runner._wait
    runner._wait = lambda timeout_s: waits.append(timeout_s) or wait(timeout_s)  # type: ignore[method-assign]
    try:
        peers["radio"].send_fields((pos,))  # two datagrams, one message each
        peers["radio"].send_fields((att,))
        peers["ap"].send_fields((pos,))
        for name in ("radio", "ap"):
            select_readable(links[name], 2.0)
        time.sleep(0.05)
        runner.run_once()
        assert seen == [(Port.RADIO, "LOCAL_POSITION_NED"), (Port.RADIO, "ATTITUDE"),
                        (Port.AUTOPILOT, "LOCAL_POSITION_NED")]
        assert len(waits) == (1 if drain_limit > 1 else 2)
    finally:
        for link in (*links.values(), *peers.values()):
            link.close()


def _same_lean(lean, msg, same_frame: bool = True) -> None:
    """A LeanMessage against the pymavlink message decode_frame gives for the same frame (or,
    ``same_frame`` False, for the same message sent by another link: another signature)."""
    assert isinstance(lean, fastpath.LeanMessage) and lean.get_type() == msg.get_type()
    assert lean.get_msgId() == msg.get_msgId()
    for name in msg.fieldnames:
        assert getattr(lean, name) == getattr(msg, name), name
    assert (lean.get_srcSystem(), lean.get_srcComponent(), lean.get_seq(), lean.get_signed()) == (
        msg.get_srcSystem(), msg.get_srcComponent(), msg.get_seq(), msg.get_signed())
    assert lean.get_link_id() == (msg.get_link_id() if msg.get_signed() else None)
    assert lean.to_dict() == msg.to_dict()
    if same_frame:
        assert lean.get_msgbuf() == msg.get_msgbuf()


@settings(max_examples=300, deadline=None)
@given(st.one_of(MSGS.map(lambda kf: (type(_msg(*kf)), tuple(kf[1]))), DECODED), st.booleans(),
       st.integers(0, 255))
def test_a_lean_message_holds_what_the_fast_decoder_decodes(cls_fields, signed, seq):
    """decode_lean against decode_frame, every hot and decoded type without char fields
    (arrays, extensions), signed and not: the same fields, header, frame, dict and counters;
    a type with char fields is refused."""
    cls, fields = cls_fields
    _, tx = _pair(9, 1, signed, seq, stamp=Signer(KEY).now())
    frame = bytes(cls(*fields).pack(tx))
    if "char" in cls.fieldtypes:
        with pytest.raises(ValueError):
            fastpath.lean_class(cls.id)
        mav = _decoder(signed, Signer(KEY) if signed else None)
        with pytest.raises(ValueError):
            fastpath.decode_lean(mav, frame)
        assert _counters(mav) == _counters(_decoder(signed))  # refused before anything is counted
        return
    ref_mav = _decoder(signed, Signer(KEY) if signed else None)
    lean_mav = _decoder(signed, Signer(KEY) if signed else None)
    msg = fastpath.decode_frame(ref_mav, frame)
    lean = fastpath.decode_lean(lean_mav, frame)
    assert msg is not None and lean is not None
    _same_lean(lean, msg)
    assert _counters(lean_mav) == _counters(ref_mav)
    assert type(lean) is fastpath.lean_class(cls.id)


@pytest.mark.parametrize("case", ["wrong_key", "replay", "unsigned_on_signed_link", "bad_crc", "short"])
def test_a_lean_decode_refuses_or_leaves_to_pymavlink_what_decode_frame_does(case):
    frame = bytearray(_signed_frame())
    if case == "wrong_key":
        frame = bytearray(_signed_frame(key=bytes(32)))
    elif case == "unsigned_on_signed_link":
        frame = bytearray(_msg("ATTITUDE", [10, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6]).pack(
            mavlink2.MAVLink(None, srcSystem=4, srcComponent=1)))
    elif case == "bad_crc":
        frame[12] ^= 0xFF
    elif case == "short":
        frame = frame[:-1]
    results = []
    for decode in (fastpath.decode_frame, fastpath.decode_lean):
        signer = Signer(KEY)
        mav = _decoder(True, signer)
        if case == "replay":
            assert fastpath.decode_frame(mav, bytes(frame)) is not None
        m = decode(mav, bytes(frame))
        results.append((None if m is None else (m.get_type(), getattr(m, "reason", None)), _counters(mav),
                        signer.counters.as_dict()))
    assert results[0] == results[1]
    assert (results[1][0] is None) == (case in ("unsigned_on_signed_link", "bad_crc", "short"))


def test_a_lean_link_gives_lean_messages_of_its_ids_in_order_with_the_same_counters():
    """Link.set_lean: the ids given decode as LeanMessage (others as pymavlink's), in the
    datagram's order, with the link's, parser's and signer's counters of a plain link, no
    post_message for them, a receive time; an id the fast path does not decode is refused."""
    port, port2 = _free_port(), _free_port()
    plain = open_link(f"udpin:127.0.0.1:{port}", 1, 1, whole_datagrams=True, signer=Signer(KEY))
    lean = open_link(f"udpin:127.0.0.1:{port2}", 1, 1, whole_datagrams=True, signer=Signer(KEY))
    with pytest.raises(KeyError):
        lean.set_lean([mavlink2.MAVLINK_MSG_ID_COMMAND_LONG])
    lean.set_lean([mavlink2.MAVLINK_MSG_ID_ATTITUDE, mavlink2.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS])
    tx = open_link(f"udpout:127.0.0.1:{port}", 2, 191, signer=Signer(KEY))
    tx2 = open_link(f"udpout:127.0.0.1:{port2}", 2, 191, signer=Signer(KEY))
    try:
        for link in (tx, tx2):
            with link.batch():
                link.send(link.mav.attitude_encode(5, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0))
                link.send(link.mav.heartbeat_encode(2, 0, 0, 0, 0))
                link.send(link.mav.hil_actuator_controls_encode(5000, [1.0, 0.5] + [0.0] * 14, 128, 0))
        t0 = time.time()
        a = [plain.recv(2.0)] + plain.drain()
        b = [lean.recv(2.0)] + lean.drain()
        assert [m.get_type() for m in b] == [m.get_type() for m in a] == ["ATTITUDE", "HEARTBEAT",
                                                                          "HIL_ACTUATOR_CONTROLS"]
        assert [isinstance(m, fastpath.LeanMessage) for m in b] == [True, False, True]
        _same_lean(b[0], a[0], same_frame=False)
        _same_lean(b[2], a[2], same_frame=False)
        assert fastpath.decode_frame(_decoder(True, Signer(KEY)), bytes(b[2].get_msgbuf())).to_dict() == b[2].to_dict()
        assert b[2].controls[:2] == pytest.approx([1.0, 0.5])
        assert vars(plain.counters) == vars(lean.counters)
        assert _counters(plain.mav) == _counters(lean.mav)
        assert plain.signer.counters.as_dict() == lean.signer.counters.as_dict()
        assert "ATTITUDE" in plain.conn.messages and "ATTITUDE" not in lean.conn.messages  # no post_message
        assert "HEARTBEAT" in lean.conn.messages
        assert all(abs(m._timestamp - t0) < 5.0 for m in b)
    finally:
        for link in (plain, lean, tx, tx2):
            link.close()


@settings(max_examples=100, deadline=None)
@given(MSGS, st.booleans(), st.integers(0, 255))
def test_pack_frame_packs_packs_frame_without_pymavlinks_attributes(kind_fields, signed, seq):
    kind, fields = kind_fields
    a, b = _pair(3, 191, signed, seq)
    ma, mb = _msg(kind, list(fields)), _msg(kind, list(fields))
    fa = fastpath.pack(a, ma)
    fb = fastpath.pack_frame(b, mb)
    assert fb == fa and mb._msgbuf == fa
    assert a.signing.timestamp == b.signing.timestamp and a.seq == b.seq
    assert fastpath.pack_frame(b, mavlink2.MAVLink_heartbeat_message(2, 0, 0, 0, 0, 2)) is None


def test_send_batch_sends_what_a_batch_sends_and_a_lone_message_alone():
    port, port2 = _free_port(), _free_port()
    rxs = [open_link(f"udpin:127.0.0.1:{p}", 1, 1, whole_datagrams=True) for p in (port, port2)]
    txs = [open_link(f"udpout:127.0.0.1:{p}", 2, 191) for p in (port, port2)]
    socks = [rx.conn.port for rx in rxs]
    try:
        def msgs(tx):
            return [tx.mav.attitude_encode(5, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0), tx.mav.heartbeat_encode(2, 0, 0, 0, 0)]
        with txs[0].batch():
            for m in msgs(txs[0]):
                txs[0].send(m)
        txs[1].send_batch(msgs(txs[1]))
        txs[0].send(msgs(txs[0])[1])
        txs[1].send_batch(msgs(txs[1])[1:])
        got = []
        for s in socks:
            s.settimeout(2.0)
            got.append([s.recvfrom(65536)[0] for _ in range(2)])
        assert got[0] == got[1] and len(got[0][0]) > len(got[0][1])  # two frames in one datagram, then one
        assert vars(txs[0].counters) == vars(txs[1].counters)
    finally:
        for link in rxs + txs:
            link.close()


def test_a_lean_codec_decodes_its_ids_as_a_lean_link_does():
    """FrameCodec(lean=...): the ids given decode as LeanMessage with the fields of the plain
    decode, others as pymavlink's; ids the fast path cannot take lean are refused."""
    from mavio.codec import FrameCodec

    for bad, err in ((mavlink2.MAVLINK_MSG_ID_COMMAND_LONG, KeyError),
                     (mavlink2.MAVLINK_MSG_ID_NAMED_VALUE_INT, ValueError)):
        with pytest.raises(err):
            FrameCodec(0, 0, lean=[bad])
    tx = FrameCodec(2, 191, signer=Signer(KEY))
    plain = FrameCodec(0, 0, signer=Signer(KEY))
    lean = FrameCodec(0, 0, signer=Signer(KEY), lean=[mavlink2.MAVLINK_MSG_ID_ATTITUDE])
    frames = [tx.encode(mavlink2.MAVLink_attitude_message(5, 0.1, 0.2, 0.3, 0.0, 0.0, 0.5)),
              tx.encode(mavlink2.MAVLink_heartbeat_message(2, 0, 0, 0, 0, 3))]
    a = [m for f in frames for m in plain.decode(f)]
    b = [m for f in frames for m in lean.decode(f)]
    assert [m.get_type() for m in b] == [m.get_type() for m in a] == ["ATTITUDE", "HEARTBEAT"]
    assert [isinstance(m, fastpath.LeanMessage) for m in b] == [True, False]
    assert b[0].to_dict() == a[0].to_dict() and b[0].get_srcSystem() == 2 and b[0].get_signed()
