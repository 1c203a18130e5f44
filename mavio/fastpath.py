"""A fast path for the few messages every lockstep tick carries; pymavlink for the rest.

Each tick of a lockstep run moves, per vehicle, ATTITUDE + LOCAL_POSITION_NED (bridge ->
companion, and each companion's broadcast on the radio) and HIL_ACTUATOR_CONTROLS
(companion -> bridge). pymavlink packs and parses them in general Python code (a
``MAVLink_header`` and CRC object per frame, a byte-at-a-time parser buffer, a loop over
the fields); this module does the same work for those message types with precomputed
``struct.Struct`` objects, the messages' own CRC extras and one SHA-256 state per key. It
also decodes (not packs) what else a run carries every second (:data:`DECODED_MESSAGES`:
each vehicle's HEARTBEAT, SYS_STATUS, GLOBAL_POSITION_INT, POSITION_TARGET_LOCAL_NED and
NAMED_VALUE_INT broadcasts, the bridge's BATTERY_STATUS, the radio's RADIO_STATUS,
TIMESYNC): at 20 vehicles a companion hears about two of these per state.

The output is pymavlink's, byte for byte and object for object:

* :func:`pack` returns the frame ``msg.pack(mav)`` would (MAVLink 2, trailing zeros of the
  payload cut, the SIGNED flag and a signature block when ``mav.signing.sign_outgoing``),
  and moves ``mav.signing.timestamp`` on by one as pymavlink's ``sign_packet`` does;
* :func:`decode_frame` returns the message pymavlink's parser would return for one whole
  frame (the same class, fields, ``_header``, ``_msgbuf``, ``_payload``, ``_crc``,
  ``_signed``, ``_link_id``), with the same signing check and counters
  (``mav.check_signature``: :class:`mavio.signing.Signer` when attached), or ``None`` for
  any frame it does not cover, which the caller then hands to pymavlink unchanged.

``tests/test_fastpath.py`` checks both against pymavlink for random field values, signed
and unsigned, and hostile frames; :mod:`mavio.link` uses them (``Link.send``,
``Link._parse_datagram``).
"""

from __future__ import annotations

import hashlib
import operator
import struct
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

HOT_MESSAGES = (mavlink2.MAVLink_attitude_message, mavlink2.MAVLink_local_position_ned_message,
                mavlink2.MAVLink_hil_actuator_controls_message)
DECODED_MESSAGES = (mavlink2.MAVLink_heartbeat_message, mavlink2.MAVLink_sys_status_message,
                    mavlink2.MAVLink_battery_status_message, mavlink2.MAVLink_global_position_int_message,
                    mavlink2.MAVLink_position_target_local_ned_message, mavlink2.MAVLink_named_value_int_message,
                    mavlink2.MAVLink_radio_status_message, mavlink2.MAVLink_timesync_message)
_VALUE, _LIST, _TEXT = 0, 1, 2  # how decode makes a field from the unpacked tuple
PROTOCOL_MARKER_V2 = 0xFD
HEADER_LEN = 10
SIGNATURE_LEN = mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN  # 13
IFLAG_SIGNED = mavlink2.MAVLINK_IFLAG_SIGNED
_HEADER = struct.Struct("<BBBBBBBHB")  # MAVLink_header.pack, MAVLink 2
_HEADER_IN = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
_SIGN_HEAD = struct.Struct("<BQ")  # link id + 48-bit timestamp (the first 7 bytes)

_mcrf4xx = getattr(mavlink2, "mcrf4xx", None)


def _crc16(data: bytes) -> int:
    """CRC-16/MCRF4XX as pymavlink's ``x25crc`` computes it (fastcrc when installed)."""
    if _mcrf4xx is not None:
        return _mcrf4xx(data, 0xFFFF)
    return mavlink2.x25crc(data).crc  # pragma: no cover - pymavlink's pure-Python fallback


class _Spec:
    """What packing and decoding one message type needs, computed once."""

    __slots__ = ("cls", "msgid", "crc_extra", "crc_extra_byte", "st", "ordered", "declared", "size", "getter",
                 "has_arrays", "wire_order", "plain", "pick")

    def __init__(self, cls, pack: bool = True):
        if pack and any(t == "char" for t in cls.fieldtypes):
            raise ValueError(f"{cls.msgname}: char fields are not on the packing fast path")
        self.cls = cls
        self.msgid = cls.id
        self.crc_extra = cls.crc_extra
        self.crc_extra_byte = bytes([cls.crc_extra])
        self.st = cls.unpacker  # the wire layout (fields sorted by size), as pymavlink packs it
        self.size = cls.unpacker.size
        # pack: the ordered fields and their array lengths (0: a scalar)
        self.ordered = tuple(zip(cls.ordered_fieldnames, cls.array_lengths))
        self.getter = operator.attrgetter(*cls.ordered_fieldnames)
        self.has_arrays = any(cls.array_lengths)
        # decode: per declared field, where it sits in the unpacked tuple (start, length) and
        # what pymavlink's decode makes of it: a list (length > 1), a string's bytes without
        # their trailing NULs (char[N] unpacks to one bytes item), or the value itself
        starts = [sum(cls.lengths[:o]) for o in range(len(cls.lengths))]
        self.declared = tuple((starts[o], cls.lengths[o], _LIST if cls.lengths[o] > 1 else
                               _TEXT if cls.fieldtypes[i] == "char" else _VALUE)
                              for i, o in enumerate(cls.orders))
        self.plain = all(kind == _VALUE for _, _, kind in self.declared)
        # a plain message's declared values from the unpacked tuple: as they are (None: the
        # wire order is the declared order), or picked in one call
        at = tuple(s for s, _, _ in self.declared)
        self.pick = (None if at == tuple(range(len(at))) else operator.itemgetter(*at) if len(at) > 1
                     else (lambda t, k=at[0]: (t[k],)))
        # pack_fields: the declared position of each wire field (None: already in wire order)
        names = list(cls.fieldnames)
        order = tuple(names.index(f) for f in cls.ordered_fieldnames)
        self.wire_order = None if order == tuple(range(len(order))) else order

    def wire_values(self, msg):
        values = self.getter(msg)
        if not self.has_arrays:
            return values
        out: list = []
        for v, (_, n) in zip(values, self.ordered):
            if n:
                out.extend(v[:n])
            else:
                out.append(v)
        return out

    def fields(self, t: tuple):
        """The declared fields' values (a tuple or list) from the unpacked wire tuple ``t``."""
        if self.plain:
            pick = self.pick
            return t if pick is None else pick(t)
        return [list(t[s:s + n]) if kind == _LIST else t[s].rstrip(b"\x00") if kind == _TEXT else t[s]
                for s, n, kind in self.declared]


_SPECS = {cls: _Spec(cls) for cls in HOT_MESSAGES}
# decoded without pymavlink's parser: the hot messages and what else a lockstep run carries
# every second (each vehicle's broadcasts, the bridge's battery reports, the radio's status)
_SPECS_BY_ID = {s.msgid: s for s in [*_SPECS.values(), *(_Spec(cls, pack=False) for cls in DECODED_MESSAGES)]}
_KEY_STATES: dict[bytes, Any] = {}  # secret key -> SHA-256 state after the key


def _keyed(key: bytes):
    h = _KEY_STATES.get(key)
    if h is None:
        if len(_KEY_STATES) > 64:
            _KEY_STATES.clear()
        h = _KEY_STATES[key] = hashlib.sha256(key)
    return h.copy()


def covers(msg) -> bool:
    """True if :func:`pack` packs this message (its exact type is a hot message)."""
    return type(msg) in _SPECS


def covers_fields(cls) -> bool:
    """True if :func:`pack_fields` packs messages of class ``cls``."""
    spec = _SPECS.get(cls)
    return spec is not None and not spec.has_arrays


def pack(mav, msg) -> bytes | None:
    """``msg.pack(mav)`` for a hot message (None for any other type): the same bytes, the
    same fields set on ``msg`` and the same step of ``mav.signing.timestamp``. Like
    pymavlink's own ``pack``, it neither counts the frame nor moves ``mav.seq``."""
    spec = _SPECS.get(type(msg))
    if spec is None:
        return None
    frame, payload, flags, crc = _frame(mav, spec, spec.st.pack(*spec.wire_values(msg)))
    msg._payload = payload
    msg._header = mavlink2.MAVLink_header(spec.msgid, incompat_flags=flags, compat_flags=0, mlen=len(payload),
                                          seq=mav.seq, srcSystem=mav.srcSystem, srcComponent=mav.srcComponent)
    msg._msgbuf = bytearray(frame)
    msg._crc = crc
    return frame


def pack_frame(mav, msg) -> bytes | None:
    """:func:`pack`'s frame and step of ``mav.signing.timestamp``, without setting pymavlink's
    attributes on ``msg`` (``_header``, ``_payload``, ``_crc``; ``_msgbuf`` is the frame, as
    bytes): for a sender that never reads them back (None for a type :func:`pack` does not take)."""
    spec = _SPECS.get(type(msg))
    if spec is None:
        return None
    frame = _frame(mav, spec, spec.st.pack(*spec.wire_values(msg)))[0]
    msg._msgbuf = frame
    return frame


def pack_fields(mav, cls, fields) -> bytes:
    """``cls(*fields).pack(mav)`` for a hot message class (``fields`` in the order of
    ``cls.fieldnames``, as its ``*_encode`` takes them) without building the message: the
    same bytes and the same step of ``mav.signing.timestamp``. Scalar fields only (ATTITUDE,
    LOCAL_POSITION_NED); KeyError for any other class, ValueError for one with arrays."""
    spec = _SPECS[cls]
    if spec.has_arrays:
        raise ValueError(f"{cls.msgname}: pack_fields takes messages without array fields")
    if spec.wire_order is not None:
        fields = [fields[j] for j in spec.wire_order]
    return _frame(mav, spec, spec.st.pack(*fields))[0]


def _frame(mav, spec: _Spec, payload: bytes) -> tuple[bytes, bytes, int, int]:
    """The MAVLink 2 frame of ``payload`` (trailing zeros cut, signed when ``mav`` signs) and
    the cut payload, incompat flags and CRC."""
    plen = len(payload)
    while plen > 1 and payload[plen - 1] == 0:  # MAVLink 2 cuts trailing zeros
        plen -= 1
    if plen != len(payload):
        payload = payload[:plen]
    signing = mav.signing
    signed = bool(signing.sign_outgoing)
    flags = IFLAG_SIGNED if signed else 0
    msgid = spec.msgid
    header = _HEADER.pack(PROTOCOL_MARKER_V2, plen, flags, 0, mav.seq, mav.srcSystem, mav.srcComponent,
                          msgid & 0xFFFF, msgid >> 16)
    body = header + payload
    crc = _crc16(body[1:] + spec.crc_extra_byte)
    frame = body + _CRC.pack(crc)
    if signed:
        frame += _SIGN_HEAD.pack(signing.link_id, signing.timestamp)[:7]
        h = _keyed(signing.secret_key)
        h.update(frame)
        frame += h.digest()[:6]
        signing.timestamp += 1
    return frame, payload, flags, crc


def frame_length(data, i: int) -> int:
    """The length of the MAVLink 2 frame starting at ``data[i]`` as pymavlink's parser
    reads it from the header (0 if ``data[i]`` is not a MAVLink 2 start byte or fewer than
    3 bytes are left); it may run past the end of ``data``."""
    if len(data) - i < 3 or data[i] != PROTOCOL_MARKER_V2:
        return 0
    return HEADER_LEN + 2 + data[i + 1] + (SIGNATURE_LEN if data[i + 2] & IFLAG_SIGNED else 0)


def _accept(mav, frame, msgbuf):
    """The checks and counters of :func:`decode_frame` (``msgbuf``: what the signature check
    is given): ``(spec, header fields, end of the payload, crc, signature ok)``, None for a
    frame left to pymavlink (nothing counted), or False for a signed frame its signing
    refuses (counted as pymavlink counts it)."""
    n = len(frame)
    if n < HEADER_LEN + 2 or frame[0] != PROTOCOL_MARKER_V2:
        return None
    head = _HEADER_IN.unpack_from(frame)
    _, mlen, iflags, _, _, src, comp, lo, hi = head
    spec = _SPECS_BY_ID.get(lo | hi << 16)
    if spec is None or iflags & ~IFLAG_SIGNED:
        return None
    signed = bool(iflags & IFLAG_SIGNED)
    if n != HEADER_LEN + mlen + 2 + (SIGNATURE_LEN if signed else 0):
        return None
    signing = mav.signing
    if signed != (signing.secret_key is not None):
        return None  # unsigned frames on a signing link, signed ones on a plain link: pymavlink's
    end = HEADER_LEN + mlen
    crc = frame[end] | frame[end + 1] << 8
    if crc != _crc16(frame[1:end] + spec.crc_extra_byte):
        return None
    mav.total_bytes_received += n
    mav.total_packets_received += 1
    sig_ok = False
    if signed:
        signing.sig_count += 1
        sig_ok = mav.check_signature(msgbuf, src, comp)
        if sig_ok:
            signing.goodsig_count += 1
        else:
            signing.badsig_count += 1
            accept = False
            if signing.allow_unsigned_callback is not None:
                accept = signing.allow_unsigned_callback(mav, spec.msgid)
                if accept:
                    signing.unsigned_count += 1
                else:
                    signing.reject_count += 1
            if not accept:
                mav.total_receive_errors += 1
                return False
    return spec, head, end, crc, sig_ok


def _values(spec: _Spec, frame, mlen: int, end: int) -> list:
    payload = frame[HEADER_LEN:end]
    if mlen < spec.size:
        payload += bytes(spec.size - mlen)
    elif mlen > spec.size:
        payload = payload[:spec.size]
    return spec.fields(spec.st.unpack(payload))


def decode_frame(mav, frame: bytes):
    """The message pymavlink's parser ``mav`` returns for the whole MAVLink 2 ``frame``
    (``BAD_DATA`` "Invalid signature" for a signed frame its signing refuses), with
    pymavlink's counters moved as it would move them; None if the frame is not of a hot or
    decoded message type or anything about it (flags, CRC, signing set-up) is for pymavlink
    to judge: nothing has been counted or checked then."""
    msgbuf = bytearray(frame)
    got = _accept(mav, frame, msgbuf)
    if not got:
        return None if got is None else mavlink2.MAVLink_bad_data(msgbuf, "Invalid signature")
    spec, (_, mlen, iflags, cflags, seq, src, comp, _, _), end, crc, sig_ok = got
    m = spec.cls(*_values(spec, frame, mlen, end))
    m._signed = sig_ok
    if sig_ok:
        m._link_id = frame[-13]
    m._msgbuf = msgbuf
    m._payload = msgbuf[6:end]  # pymavlink's slice (from byte 6, as for MAVLink 1)
    m._crc = crc
    m._header = mavlink2.MAVLink_header(spec.msgid, iflags, cflags, mlen, seq, src, comp)
    return m


class LeanMessage(tuple):
    """A decoded message without pymavlink's object: a tuple of its declared fields (as
    pymavlink's message holds them: lists for arrays; no char fields), then its source
    system, component, sequence number, whether its signature was good, its link id (None
    when not signed) and the frame; ``_timestamp`` is set by the link that received it
    (UNIX seconds, as pymavlink's ``post_message`` sets it). It answers what our code asks
    of a pymavlink message: the fields by name, ``get_type``, ``get_srcSystem``,
    ``get_srcComponent``, ``get_seq``, ``get_signed``, ``get_link_id``, ``get_msgbuf``,
    ``get_msgId``; :meth:`to_message` builds pymavlink's. :func:`decode_lean` makes one
    class per message type (``lean_class``)."""

    _timestamp: float  # (an instance attribute: the tuple subclass has a __dict__)
    _n = 0
    _type = "UNKNOWN"
    _msgid = -1
    _cls: Any = None

    def get_type(self) -> str:
        return self._type

    def get_msgId(self) -> int:
        return self._msgid

    def get_srcSystem(self) -> int:
        return self[self._n]

    def get_srcComponent(self) -> int:
        return self[self._n + 1]

    def get_seq(self) -> int:
        return self[self._n + 2]

    def get_signed(self) -> bool:
        return self[self._n + 3]

    def get_link_id(self):
        return self[self._n + 4]

    def get_msgbuf(self) -> bytearray:
        return bytearray(self[self._n + 5])

    def to_message(self):
        """pymavlink's message with these fields (no header: ``decode_frame`` gives that)."""
        return self._cls(*self[:self._n])

    def to_dict(self) -> dict:
        return self.to_message().to_dict()

    def __repr__(self) -> str:
        return f"{self._type} {{{', '.join(f'{k} : {v}' for k, v in zip(self._cls.fieldnames, self))}}}"


_LEAN: dict[int, type] = {}


def lean_ids(msgids) -> frozenset:
    """``msgids`` as the set a reader decodes lean (:class:`mavio.link.Link`'s ``set_lean``,
    :class:`mavio.codec.FrameCodec`'s ``lean``): KeyError for an id the fast path does not
    decode, ValueError for one with char fields (:func:`lean_class`)."""
    ids = frozenset(int(i) for i in msgids)
    for i in ids:
        lean_class(i)
    return ids


def lean_class(msgid: int) -> type:
    """The :class:`LeanMessage` class of a hot or decoded message id (KeyError for others;
    ValueError for one with char fields, which pymavlink's classes turn into text in a way
    that has changed between its versions)."""
    c = _LEAN.get(msgid)
    if c is None:
        cls = _SPECS_BY_ID[msgid].cls
        if any(t == "char" for t in cls.fieldtypes):
            raise ValueError(f"{cls.msgname}: messages with char fields are not decoded lean")
        ns: dict[str, Any] = {"_n": len(cls.fieldnames), "_type": cls.msgname, "_msgid": cls.id, "_cls": cls,
                              "msgname": cls.msgname, "fieldnames": cls.fieldnames}
        # (the fields last: a field may be called like a class attribute, BATTERY_STATUS.id)
        ns.update({name: property(operator.itemgetter(k)) for k, name in enumerate(cls.fieldnames)})
        c = _LEAN[msgid] = type(f"Lean_{cls.msgname}", (LeanMessage,), ns)
    return c


def decode_lean(mav, frame: bytes):
    """:func:`decode_frame` as a :class:`LeanMessage`: the same checks, counters and field
    values, the same None for a frame left to pymavlink and ``BAD_DATA`` for a refused
    signature, without building pymavlink's message and header objects."""
    if len(frame) >= HEADER_LEN:  # (a type with char fields raises before anything is counted)
        msgid = frame[7] | frame[8] << 8 | frame[9] << 16
        if msgid not in _LEAN and msgid in _SPECS_BY_ID:
            lean_class(msgid)
    got = decode_fields(mav, frame)
    if not got:
        return None if got is None else mavlink2.MAVLink_bad_data(bytearray(frame), "Invalid signature")
    return lean_message(frame, *got)


def decode_fields(mav, frame: bytes):
    """:func:`decode_lean`'s checks and counters, without the message: ``(msgid, declared
    field values, header fields (as :data:`_HEADER_IN` unpacks them), signature good)``;
    None for a frame left to pymavlink, False for a signed frame its signing refuses
    (counted). :func:`lean_message` makes the :class:`LeanMessage` of it."""
    got = _accept(mav, frame, frame)
    if not got:
        return got
    spec, head, end, _, sig_ok = got
    return spec.msgid, _values(spec, frame, head[1], end), head, sig_ok


def message_name(msgid: int) -> str:
    """The MAVLink name of a hot or decoded message id (KeyError for others)."""
    return _SPECS_BY_ID[msgid].cls.msgname


def lean_message(frame: bytes, msgid: int, values, head, sig_ok: bool):
    """The :class:`LeanMessage` of :func:`decode_fields`' answer for ``frame``."""
    return _LEAN[msgid](tuple(values) + (head[5], head[6], head[4], sig_ok, frame[-13] if sig_ok else None, frame))
