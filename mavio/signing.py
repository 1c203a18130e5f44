"""MAVLink 2 message signing: keys, key files, and a verifier that cannot be locked out.

A signed MAVLink 2 frame ends with a 13-byte block: ``link_id`` (1 byte), a 48-bit
``timestamp`` (little endian, units of 10 us since 2015-01-01 00:00 UTC) and the first 48
bits of ``SHA-256(secret_key + frame[:-6])`` (MAVLink 2 signing specification).

**Why not pymavlink's own check.** ``MAVLink.check_signature`` of pymavlink 2.4.x
(generated into ``dialects/v20/common.py``) stores the frame's timestamp in
``signing.stream_timestamps[(link_id, srcSystem, srcComponent)]`` *before* it compares the
signature, and sets no upper bound on a timestamp. One forged frame (any bytes, wrong
signature) naming a genuine stream with a timestamp far in the future therefore makes
every later genuine frame of that stream "old" and rejected: a lock-out by anyone who can
inject a datagram, without the key. :class:`Signer` verifies the HMAC first, refuses a
timestamp more than ``future_limit_s`` ahead of its own clock, and only then records the
stream's timestamp. It replaces ``check_signature`` on the pymavlink parser it is attached
to (:meth:`Signer.attach`), so the rest of pymavlink's parsing is unchanged.

Outgoing frames are stamped ``max(previous + 1, now)`` (pymavlink only counts up by one
per frame from the time signing was set up, so its stamps fall behind the wall clock).

Key files hold 32 raw bytes or 64 hexadecimal characters (whitespace around them is
ignored). :func:`keygen` writes a fresh one (64 hex characters and a newline, mode 0600).
A key may also be derived from a passphrase as SHA-256 of its UTF-8 bytes, the MAVProxy
``signing setup PASSPHRASE`` / ArduPilot convention (:func:`key_from_passphrase`).

Command line: ``python -m mavio.signing keygen FILE [--force]``.
"""

from __future__ import annotations

import argparse
import hashlib
import hmac
import os
import struct
import sys
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from flightcore.errors import UsageError

KEY_BYTES = 32
SIGNATURE_BLOCK_BYTES = 13
EPOCH_2015_S = 1420070400  # MAVLink signing timestamps count from 2015-01-01 00:00 UTC
TICKS_PER_S = 100_000  # timestamp unit: 10 us
NEW_STREAM_MAX_AGE_S = 60.0  # a stream first heard with a stamp older than this is a replay (spec)
NEW_STREAM_MAX_AGE_TICKS = int(NEW_STREAM_MAX_AGE_S * TICKS_PER_S)
FUTURE_LIMIT_S = 60.0  # a stamp further ahead of our clock than this is refused
MAX_STREAMS = 1024  # streams remembered (only frames with a valid signature create one)
MSG_ID_RADIO_STATUS = 109
DEFAULT_UNSIGNED_OK = frozenset({MSG_ID_RADIO_STATUS})  # a radio modem cannot sign (SiK, XBee): its own only

# drop reasons
UNSIGNED = "unsigned"
BAD_SIGNATURE = "bad_signature"
REPLAY = "replay"
FUTURE = "future"
REASONS = (UNSIGNED, BAD_SIGNATURE, REPLAY, FUTURE)


class SigningKeyError(UsageError):
    """A key file or passphrase cannot be used; the message names it and what is accepted."""


# ------------------------------------------------------------------ keys

def key_from_passphrase(passphrase: str) -> bytes:
    """SHA-256 of the passphrase's UTF-8 bytes (MAVProxy ``signing setup``, ArduPilot)."""
    if not isinstance(passphrase, str) or not passphrase:
        raise SigningKeyError("a signing passphrase must be a non-empty string")
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def parse_key(data: bytes, where: str = "key") -> bytes:
    """32 raw bytes, or 64 hex characters with optional surrounding whitespace -> 32-byte key."""
    if len(data) == KEY_BYTES:
        return bytes(data)
    text = data.strip()
    if len(text) == 2 * KEY_BYTES:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise SigningKeyError(f"{where}: a signing key must be {KEY_BYTES} raw bytes or {2 * KEY_BYTES} hex "
                          f"characters (got {len(data)} bytes); make one with "
                          "`python -m mavio.signing keygen FILE`")


def load_key(path: str | Path) -> bytes:
    """The 32-byte key in ``path`` (see :func:`parse_key`)."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise SigningKeyError(f"signing key file {str(p)!r}: {exc.strerror or exc}") from exc
    return parse_key(data, f"signing key file {str(p)!r}")


def key_file_warning(path: str | Path | None) -> str | None:
    """A warning if other users may read the key file (mode not 0600 or stricter), else None
    (None too for no file: a ``--key`` not given)."""
    if not path:
        return None
    try:
        mode = Path(path).stat().st_mode & 0o777
    except OSError:
        return None
    if mode & 0o077:
        return f"signing key file {str(path)!r} is readable by others (mode {mode:o}); chmod 600 it"
    return None


def keygen(path: str | Path, force: bool = False) -> Path:
    """Write a fresh random key to ``path`` as 64 hex characters, mode 0600.

    Refuses (FileExistsError) to replace an existing file unless ``force``."""
    return write_key(path, os.urandom(KEY_BYTES), force)


def write_key(path: str | Path, key: bytes, force: bool = False) -> Path:
    """Write ``key`` (32 bytes) to ``path`` as 64 hex characters, mode 0600, atomically.

    Refuses (FileExistsError) to replace an existing file unless ``force``."""
    p = Path(path)
    text = (parse_key(key).hex() + "\n").encode("ascii")
    if p.exists() and not force:
        raise FileExistsError(f"{p} exists; not overwriting a signing key (use --force)")
    tmp = p.with_name(p.name + ".part")
    tmp.unlink(missing_ok=True)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.write(fd, text)
        os.fsync(fd)
    finally:
        os.close(fd)
    os.chmod(tmp, 0o600)
    if force:
        os.replace(tmp, p)
    else:
        try:
            os.link(tmp, p)  # fails if p appeared meanwhile: never overwrite
        finally:
            tmp.unlink(missing_ok=True)
    return p


def fingerprint(key: bytes) -> str:
    """A short public name for a key (8 hex digits of its SHA-256), safe to print and log."""
    return hashlib.sha256(b"mavio-key-id" + key).hexdigest()[:8]


def resolve_key(key_file: str | None, passphrase: str | None) -> bytes | None:
    """The key from ``--key FILE`` or ``--passphrase TEXT`` (at most one), or None (no signing)."""
    if key_file and passphrase:
        raise SigningKeyError("give either --key FILE or --passphrase TEXT, not both")
    if key_file:
        return load_key(key_file)
    if passphrase is not None:
        return key_from_passphrase(passphrase)
    return None


def now_ticks(clock: Callable[[], float] = time.time) -> int:
    """A signing timestamp for now: 10 us units since 2015-01-01."""
    return max(0, int((clock() - EPOCH_2015_S) * TICKS_PER_S))


# ------------------------------------------------------------------ verification

@dataclass
class SigningCounters:
    """Frames seen by one link's signer, by outcome."""

    accepted: int = 0
    unsigned_allowed: int = 0  # unsigned frames of an allowed id (RADIO_STATUS)
    unsigned: int = 0
    unsigned_not_modem: int = 0  # of those: an allowed id, but not from the link's own modem (from_modem)
    bad_signature: int = 0
    replay: int = 0  # timestamp not newer than the stream's last, or a new stream older than 60 s
    future: int = 0  # timestamp more than future_limit_s ahead of our clock

    @property
    def dropped(self) -> int:
        return self.unsigned + self.bad_signature + self.replay + self.future

    def as_dict(self) -> dict:
        return {"accepted": self.accepted, "unsigned_allowed": self.unsigned_allowed,
                **{r: getattr(self, r) for r in REASONS}, "unsigned_not_modem": self.unsigned_not_modem}


class Signer:
    """Signs what one link sends and verifies what it receives, with ``key`` (32 bytes).

    ``link_id``: the link id stamped in outgoing signatures; ``clock``: UNIX seconds
    (wall clock); ``future_limit_s``: how far ahead of ``clock`` a timestamp may be;
    ``unsigned_ok``: message ids accepted without a signature (RADIO_STATUS: a radio
    modem cannot sign), and only while :attr:`from_modem` is true: the link that owns the
    signer sets it per datagram (:meth:`mavio.link.Link.restrict_unsigned_to_modem`: only
    the modem the host is wired to reports RADIO_STATUS, never a frame from elsewhere);
    one refused for that is counted as ``unsigned`` and in ``unsigned_not_modem``. Every
    rejected frame is counted in :attr:`counters` by reason.
    """

    def __init__(self, key: bytes, link_id: int = 0, clock: Callable[[], float] = time.time,
                 future_limit_s: float = FUTURE_LIMIT_S, unsigned_ok=DEFAULT_UNSIGNED_OK,
                 max_streams: int = MAX_STREAMS):
        if not isinstance(key, (bytes, bytearray)) or len(key) != KEY_BYTES:
            raise SigningKeyError(f"a signing key must be {KEY_BYTES} bytes")
        if not 0 <= link_id <= 255:
            raise ValueError(f"link_id={link_id} must be in 0..255")
        self.key = bytes(key)
        self._keyed = hashlib.sha256(self.key)  # SHA-256 state after the key, copied per frame
        self.link_id = int(link_id)
        self.clock = clock
        self.future_ticks = int(future_limit_s * TICKS_PER_S)
        self.unsigned_ok = frozenset(unsigned_ok)
        self.max_streams = int(max_streams)
        self.streams: OrderedDict = OrderedDict()  # (link_id, sysid, compid) -> last timestamp
        self.counters = SigningCounters()
        self.last_reason: str | None = None
        self._failed_signed = False
        self.from_modem = True  # the frame being checked came from this link's own modem

    def now(self) -> int:
        return now_ticks(self.clock)

    # -- bytes level
    def signature(self, frame_without_signature: bytes) -> bytes:
        """The 6-byte signature of a frame up to and including its link id and timestamp."""
        h = self._keyed.copy()
        h.update(frame_without_signature)
        return h.digest()[:6]

    def check(self, frame: bytes, src_system: int, src_component: int) -> str | None:
        """None if the signed ``frame`` is genuine and new (its stream is then advanced),
        else the reason (:data:`BAD_SIGNATURE`, :data:`REPLAY`, :data:`FUTURE`), counted."""
        reason = self._check(frame, src_system, src_component)
        self.last_reason = reason
        if reason is None:
            self.counters.accepted += 1
        else:
            setattr(self.counters, reason, getattr(self.counters, reason) + 1)
        return reason

    def _check(self, frame, src_system: int, src_component: int) -> str | None:
        # (every received frame comes here: signature() and now() written out)
        if len(frame) < 12 + SIGNATURE_BLOCK_BYTES:
            return BAD_SIGNATURE
        h = self._keyed.copy()
        h.update(frame[:-6])
        if not hmac.compare_digest(h.digest()[:6], frame[-6:]):
            return BAD_SIGNATURE  # nothing is recorded for a frame that is not genuine
        link_id = frame[-13]
        stamp = int.from_bytes(frame[-12:-6], "little")
        now = max(0, int((self.clock() - EPOCH_2015_S) * TICKS_PER_S))
        if stamp > now + self.future_ticks:
            return FUTURE
        stream = (link_id, src_system, src_component)
        streams = self.streams
        last = streams.get(stream)
        if last is not None:
            if stamp <= last:
                return REPLAY
            streams[stream] = stamp
            if len(streams) > 1:
                streams.move_to_end(stream)
            return None
        if stamp + NEW_STREAM_MAX_AGE_TICKS < now:
            return REPLAY
        streams[stream] = stamp
        while len(streams) > self.max_streams:
            streams.popitem(last=False)
        return None

    def check_frame(self, frame: bytes) -> str | None:
        """:meth:`check` of a whole MAVLink 2 frame, unsigned frames included (for byte-level
        users such as the radio hub): :data:`UNSIGNED` if it carries no signature."""
        if len(frame) < 12 or frame[0] != 0xFD:
            self.counters.unsigned += 1
            self.last_reason = UNSIGNED
            return UNSIGNED
        if not frame[2] & 0x01:
            msgid = frame[7] | frame[8] << 8 | frame[9] << 16
            if msgid in self.unsigned_ok:
                if self.from_modem:
                    self.counters.unsigned_allowed += 1
                    self.last_reason = None
                    return None
                self.counters.unsigned_not_modem += 1
            self.counters.unsigned += 1
            self.last_reason = UNSIGNED
            return UNSIGNED
        return self.check(frame, frame[5], frame[6])

    def sign(self, unsigned_frame: bytes) -> bytes:
        """Append a signature block to a frame packed with the SIGNED incompat flag set."""
        stamp = self.next_stamp()
        body = bytes(unsigned_frame) + struct.pack("<BQ", self.link_id, stamp)[:7]
        return body + self.signature(body)

    def next_stamp(self) -> int:
        self._tx_stamp = max(getattr(self, "_tx_stamp", 0) + 1, self.now())
        return self._tx_stamp

    # -- pymavlink parser
    def attach(self, mav) -> None:
        """Make pymavlink parser/packer ``mav`` (a ``MAVLink`` object) sign with this key and
        verify with :meth:`check` instead of its own ``check_signature``."""
        s = mav.signing
        s.secret_key = self.key
        s.sign_outgoing = True
        s.link_id = self.link_id
        s.timestamp = self.now()
        s.allow_unsigned_callback = self._allow_unsigned
        mav.check_signature = self._pymavlink_check
        if not getattr(mav, "_mavio_stamping", False):
            send = mav.send

            def stamped_send(msg, force_mavlink1=False):
                self.stamp(mav)
                return send(msg, force_mavlink1=force_mavlink1)

            mav.send = stamped_send
            mav._mavio_stamping = True
        mav._mavio_signer = self

    def stamp(self, mav) -> None:
        """Bring ``mav``'s next outgoing timestamp up to the clock (never backwards)."""
        now = int((self.clock() - EPOCH_2015_S) * TICKS_PER_S)  # now() written out: once per frame sent
        signing = mav.signing
        if now > signing.timestamp:
            signing.timestamp = now

    def _pymavlink_check(self, msgbuf, src_system: int, src_component: int) -> bool:
        ok = self.check(msgbuf, src_system, src_component) is None
        self._failed_signed = not ok
        return ok

    def _allow_unsigned(self, mav, msg_id: int) -> bool:
        # pymavlink also asks this about frames whose signature failed: never accept those
        if self._failed_signed:
            self._failed_signed = False
            return False
        if msg_id in self.unsigned_ok:
            if self.from_modem:
                self.counters.unsigned_allowed += 1
                return True
            self.counters.unsigned_not_modem += 1
        self.counters.unsigned += 1
        self.last_reason = UNSIGNED
        return False


# ------------------------------------------------------------------ command line

def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mavio.signing", description="MAVLink 2 signing keys")
    sub = ap.add_subparsers(dest="cmd", required=True)
    k = sub.add_parser("keygen", help="write a fresh random 32-byte key (64 hex characters, mode 0600)")
    k.add_argument("file")
    k.add_argument("--force", action="store_true", help="replace an existing file")
    f = sub.add_parser("id", help="print the public fingerprint of a key file")
    f.add_argument("file")
    args = ap.parse_args(argv)
    try:
        if args.cmd == "keygen":
            Path(args.file).parent.mkdir(parents=True, exist_ok=True)  # as `groundstation keygen` does
            p = keygen(args.file, force=args.force)
            print(f"wrote signing key {fingerprint(load_key(p))} to {p} (mode 0600)")
        else:
            print(fingerprint(load_key(args.file)))
    except (FileExistsError, SigningKeyError, OSError) as exc:
        print(f"mavio.signing {args.cmd}: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
