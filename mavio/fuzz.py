"""Seeded hostile MAVLink input for the robustness tests and the soak benchmark.

:class:`Fuzzer` makes datagrams of every kind a listening port must survive: random bytes,
truncated frames, bad CRCs, unknown message ids, bad incompat flags, bad lengths, frames
hidden in garbage, well-formed but unsigned (or wrongly signed) frames carrying commands,
neighbour states and parameter changes with NaN / infinite / absurd values, and oversized
datagrams. The same seed gives the same datagrams.
"""

from __future__ import annotations

import math
import random
import struct

from pymavlink.dialects.v20 import common as mavlink2

KINDS = ("random", "truncated", "bad_crc", "unknown_id", "bad_flags", "bad_length", "garbage_mix",
         "unsigned", "wrong_key", "hostile_values", "oversized")


class Fuzzer:
    """``next()`` -> one datagram (bytes); ``kind`` of the last one in :attr:`last_kind`.

    ``sysids``: the ids the forged frames claim (vehicles, the GCS); ``wrong_key``: a key
    to sign the ``wrong_key`` frames with (32 bytes; default a fixed one); ``weights``: kind
    -> relative frequency (default: every kind of ``kinds`` equally often)."""

    def __init__(self, seed: int = 0, sysids=(1, 2, 3, 255), wrong_key: bytes | None = None,
                 kinds=KINDS, oversize_bytes: int = 60_000, weights: dict | None = None):
        self.rng = random.Random(seed)
        self.sysids = tuple(sysids)
        self.kinds = tuple(kinds)
        self.weights = [float((weights or {}).get(k, 1.0 if weights is None else 0.0)) for k in self.kinds]
        self.oversize_bytes = int(oversize_bytes)
        self.last_kind = None
        self._mavs: dict = {}
        self._wrong = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        self._wrong.signing.secret_key = wrong_key or bytes(range(100, 132))
        self._wrong.signing.sign_outgoing = True
        self._wrong.signing.timestamp = 1 << 40

    def _mav(self, sysid: int, compid: int):
        m = self._mavs.get((sysid, compid))
        if m is None:
            m = self._mavs[(sysid, compid)] = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        return m

    def _value(self) -> float:
        r = self.rng.random()
        if r < 0.25:
            return math.nan
        if r < 0.4:
            return self.rng.choice((math.inf, -math.inf))
        if r < 0.6:
            return self.rng.choice((1e30, -1e30, 3.0e38, 1e6))
        return self.rng.uniform(-20.0, 20.0)

    def message(self):
        """A plausible message a vehicle or a ground station might act on, hostile values."""
        v = self._value
        k = self.rng.randrange(7)
        if k == 0:
            return mavlink2.MAVLink_local_position_ned_message(self.rng.randrange(2**32), v(), v(), v(), v(), v(), v())
        if k == 1:
            return mavlink2.MAVLink_attitude_message(self.rng.randrange(2**32), v(), v(), v(), v(), v(), v())
        if k == 2:
            return mavlink2.MAVLink_command_long_message(
                0, 0, self.rng.choice((400, 22, 21, 176, 31000)), 0, v(), v(), v(), v(), v(), v(), v())
        if k == 3:
            name = self.rng.choice((b"FORM_RADIUS", b"CONS_GAIN", b"LEADER_SYSID", b"NBR_TIMEOUT", b"XX"))
            return mavlink2.MAVLink_param_set_message(0, 0, name, v(), 9)
        if k == 4:
            return mavlink2.MAVLink_set_position_target_local_ned_message(
                0, 0, 0, 1, 0, v(), v(), v(), v(), v(), v(), v(), v(), v(), v(), v())
        if k == 5:
            return mavlink2.MAVLink_hil_actuator_controls_message(
                self.rng.randrange(2**40), [v() for _ in range(16)], 128, 1)
        return mavlink2.MAVLink_heartbeat_message(self.rng.randrange(20), 0, self.rng.randrange(256),
                                                  self.rng.randrange(4), self.rng.randrange(9), 3)

    def frame(self, signed_wrong: bool = False) -> bytes:
        sysid = self.rng.choice(self.sysids)
        compid = 190 if sysid == 255 else self.rng.choice((191, 1))
        mav = self._wrong if signed_wrong else self._mav(sysid, compid)
        if signed_wrong:
            mav.srcSystem, mav.srcComponent = sysid, compid
        f = bytes(self.message().pack(mav))
        mav.seq = (mav.seq + 1) % 256
        return f

    def next(self) -> bytes:
        kind = self.rng.choices(self.kinds, self.weights)[0]
        self.last_kind = kind
        rng = self.rng
        if kind == "random":
            return rng.randbytes(rng.randrange(1, 300))
        if kind == "truncated":
            f = self.frame()
            return f[:rng.randrange(1, len(f))]
        if kind == "bad_crc":
            buf = bytearray(self.frame())
            i = rng.randrange(10, len(buf))
            buf[i] ^= 1 << rng.randrange(8)
            return bytes(buf)
        if kind == "unknown_id":
            payload = rng.randbytes(rng.randrange(1, 60))
            msgid = rng.choice((13000, 60000, 2**24 - 1, rng.randrange(2**24)))
            hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, rng.randrange(256), rng.choice(self.sysids),
                              191, msgid & 0xFFFF, msgid >> 16)
            return hdr + payload + bytes((rng.randrange(256), rng.randrange(256)))
        if kind == "bad_flags":
            buf = bytearray(self.frame())
            buf[2] |= 1 << rng.randrange(1, 8)
            return bytes(buf)
        if kind == "bad_length":
            buf = bytearray(self.frame())
            buf[1] = (buf[1] + rng.randrange(1, 200)) % 256
            return bytes(buf)
        if kind == "garbage_mix":
            parts = []
            for _ in range(rng.randrange(2, 8)):
                parts.append(rng.randbytes(rng.randrange(0, 20)))
                parts.append(self.frame())
            return b"".join(parts)
        if kind == "unsigned":
            return self.frame()
        if kind == "wrong_key":
            return self.frame(signed_wrong=True)
        if kind == "hostile_values":
            return b"".join(self.frame() for _ in range(rng.randrange(1, 4)))
        # oversized: a datagram of frames and garbage up to the UDP limit
        out = bytearray()
        while len(out) < self.oversize_bytes:
            out += self.frame() if rng.random() < 0.5 else rng.randbytes(64)
        return bytes(out[:self.oversize_bytes])
