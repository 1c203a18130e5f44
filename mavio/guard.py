"""Hostile and malformed input: what a link drops, and why, in a fixed set of reasons.

Every listening port of the system (companion links, the bridge's flight-controller links,
the radio hub's sockets) may receive random bytes, truncated frames, bad CRCs, unknown
message ids, oversized datagrams and floods. Three rules keep a process up and bounded:

* pymavlink parses robustly and anything it cannot decode becomes a counted drop with one
  of :data:`REASONS` (never an exception, never a new dictionary key per bad frame);
* an unknown message id is a drop (``unknown_id``): pymavlink would otherwise keep the last
  message of every distinct id it has seen (``mavfile.messages``), 2**24 possible keys;
* no parser buffer outlives a datagram (``mavio.link.Link`` with ``whole_datagrams``).

:func:`frame_problem` checks one whole frame's bytes (length, flags, known id, CRC) for
byte-level users such as the radio hub, which forwards frames without decoding them.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink2

# drop reasons (keys of LinkCounters.drops)
BAD_PREFIX = "bad_prefix"  # bytes outside any frame
BAD_CRC = "bad_crc"
BAD_LENGTH = "bad_length"
BAD_FLAGS = "bad_flags"  # an incompat flag other than SIGNED
UNKNOWN_ID = "unknown_id"
BAD_PAYLOAD = "bad_payload"
TRUNCATED = "truncated"  # a frame cut at a datagram's end
SIGNATURE = "signature"  # unsigned / bad signature / replay / future (mavio.signing has the detail)
OTHER = "other"
REASONS = (BAD_PREFIX, BAD_CRC, BAD_LENGTH, BAD_FLAGS, UNKNOWN_ID, BAD_PAYLOAD, TRUNCATED, SIGNATURE, OTHER)
MALFORMED = tuple(r for r in REASONS if r != SIGNATURE)

_BY_TEXT = (("Bad prefix", BAD_PREFIX), ("invalid MAVLink prefix", BAD_PREFIX), ("CRC", BAD_CRC),
            ("length", BAD_LENGTH), ("incompat_flags", BAD_FLAGS), ("unknown message id", UNKNOWN_ID),
            ("Invalid signature", SIGNATURE), ("Unable to unpack", BAD_PAYLOAD),
            ("Unable to instantiate", BAD_PAYLOAD), ("Bad message", BAD_PAYLOAD))


def classify(bad_data) -> str:
    """The reason of a pymavlink ``BAD_DATA`` message (one of :data:`REASONS`)."""
    text = str(getattr(bad_data, "reason", ""))
    for needle, reason in _BY_TEXT:
        if needle in text:
            return reason
    return OTHER


def harden(mav) -> None:
    """Make pymavlink parser ``mav`` robust and refuse unknown message ids (as BAD_DATA)."""
    if getattr(mav, "_mavio_hardened", False):
        return
    mav.robust_parsing = True
    decode = mav.decode

    def decode_known(msgbuf):
        m = decode(msgbuf)
        if m.get_msgId() == mavlink2.MAVLINK_MSG_ID_UNKNOWN:
            raise mavlink2.MAVError(f"unknown message id {getattr(m, '_type', '?')[8:]}")
        return m

    mav.decode = decode_known
    mav._mavio_hardened = True


def count(drops: dict, reason: str, n: int = 1) -> None:
    drops[reason] = drops.get(reason, 0) + n


def frame_problem(frame: bytes) -> str | None:
    """None if ``frame`` (one whole MAVLink 1 or 2 frame, signature included) has a consistent
    length, only known flags, a common.xml message id and a good CRC; else the reason."""
    n = len(frame)
    if n < 8:
        return TRUNCATED
    if frame[0] == 0xFD:
        if n < 12:
            return TRUNCATED
        plen, iflags = frame[1], frame[2]
        if iflags & ~0x01:
            return BAD_FLAGS
        end = 10 + plen
        if n != end + 2 + (13 if iflags & 0x01 else 0):
            return BAD_LENGTH
        msgid = frame[7] | frame[8] << 8 | frame[9] << 16
    elif frame[0] == 0xFE:
        plen = frame[1]
        end = 6 + plen
        if n != end + 2:
            return BAD_LENGTH
        msgid = frame[5]
    else:
        return BAD_PREFIX
    cls = mavlink2.mavlink_map.get(msgid)
    if cls is None:
        return UNKNOWN_ID
    crc = mavlink2.x25crc(bytes(frame[1:end]))
    crc.accumulate(bytes([cls.crc_extra]))
    if crc.crc != (frame[end] | frame[end + 1] << 8):
        return BAD_CRC
    return None
