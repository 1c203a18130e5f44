"""MAVLink 2 framing without a link: pack messages as a given (sysid, compid), parse bytes.

Tests and in-process harnesses use a :class:`FrameCodec` where a real process would use a
:class:`mavio.link.Link`: a message handed from one in-process endpoint to another goes
through :func:`FrameCodec.encode` / :func:`FrameCodec.decode`, so the receiver sees the
sender's ids, float32 rounding and every quirk of the wire format. The hot messages of a
tick take :mod:`mavio.fastpath` as on a real link (the same bytes and messages as
pymavlink's, ``tests/test_fastpath.py``).
"""

from __future__ import annotations

from . import fastpath, guard
from .link import Link, mavlink2


class FrameCodec:
    """Packs as ``(sysid, compid)`` with its own sequence counter; parses robustly.

    With a ``signer`` (:class:`mavio.signing.Signer`) it signs what it encodes and decodes
    only frames signed with the same key; ``drops`` counts rejected frames by reason.
    ``lean``: message ids decoded as :class:`mavio.fastpath.LeanMessage`, as a
    :class:`mavio.link.Link` given them by ``set_lean`` does (but for the rest of a datagram
    after a frame cut short, which pymavlink's parser reads into its own messages)."""

    def __init__(self, sysid: int, compid: int, signer=None, lean=()):
        self._tx = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._rx = mavlink2.MAVLink(None)
        self._lean = fastpath.lean_ids(lean)  # KeyError, ValueError: an id it cannot decode lean
        guard.harden(self._rx)
        self.bad_frames = 0
        self.drops: dict = {}
        self.signer = signer
        if signer is not None:
            signer.attach(self._tx)
            signer.attach(self._rx)

    @property
    def sysid(self) -> int:
        return self._tx.srcSystem

    def encode(self, msg) -> bytes:
        """One MAVLink 2 frame of ``msg`` stamped with this codec's ids and next sequence."""
        if self.signer is not None:
            self.signer.stamp(self._tx)
        frame = fastpath.pack(self._tx, msg) if fastpath.covers(msg) else None
        if frame is None:
            frame = msg.pack(self._tx)
        self._tx.seq = (self._tx.seq + 1) % 256
        return frame

    def decode(self, data: bytes) -> list:
        """Every message in ``data``; malformed frames are counted in ``bad_frames`` and skipped."""
        out = []
        # whole frames frame by frame (the hot ones through mavio.fastpath); bytes left over
        # from a cut frame before: pymavlink's parser, which holds them, as it did
        parse = (self._rx.parse_buffer if self._rx.buf_len() > 0
                 else lambda d: Link._parse_frames(self._rx, d, self._lean))
        for m in parse(data) or []:
            if m.get_type() == "BAD_DATA":
                reason = guard.classify(m)
                guard.count(self.drops, reason)
                if reason != guard.SIGNATURE:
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
