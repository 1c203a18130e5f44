"""MAVLink 2 framing without a link: pack messages as a given (sysid, compid), parse bytes.

Tests and in-process harnesses use a :class:`FrameCodec` where a real process would use a
:class:`mavio.link.Link`: a message handed from one in-process endpoint to another goes
through :func:`FrameCodec.encode` / :func:`FrameCodec.decode`, so the receiver sees the
sender's ids, float32 rounding and every quirk of the wire format.
"""

from __future__ import annotations

from .link import mavlink2


class FrameCodec:
    """Packs as ``(sysid, compid)`` with its own sequence counter; parses robustly."""

    def __init__(self, sysid: int, compid: int):
        self._tx = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._rx = mavlink2.MAVLink(None)
        self._rx.robust_parsing = True
        self.bad_frames = 0

    @property
    def sysid(self) -> int:
        return self._tx.srcSystem

    def encode(self, msg) -> bytes:
        """One MAVLink 2 frame of ``msg`` stamped with this codec's ids and next sequence."""
        frame = msg.pack(self._tx)
        self._tx.seq = (self._tx.seq + 1) % 256
        return frame

    def decode(self, data: bytes) -> list:
        """Every message in ``data``; malformed frames are counted in ``bad_frames`` and skipped."""
        out = []
        for m in self._rx.parse_buffer(data) or []:
            if m.get_type() == "BAD_DATA":
                self.bad_frames += 1
            else:
                out.append(m)
        return out

    def relay(self, msg):
        """``msg`` as a receiver decodes it after this endpoint sent it (encode + decode)."""
        got = self.decode(self.encode(msg))
        if len(got) != 1:  # pragma: no cover - our own frames always decode
            raise ValueError(f"frame of {msg.get_type()} did not decode back to one message")
        return got[0]
