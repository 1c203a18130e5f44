"""Another source sending as this vehicle: the duplicate-sysid watch.

A frame heard on the radio (or the GCS link) with this vehicle's own sysid is either an
echo of one of its own frames (a radio or router that reflects what it sends: the very
same message) or another node claiming the vehicle's sysid: two companions started with
the same ``--sysid``, or some other node configured with it. The simulated radio never
echoes a node's own frames (``sim_bridge/radio.py``), but a real link may, so an echo is
told apart by content: it carries the same message (id and payload bytes) as one this
companion sent in its last ``SENT_KEPT`` ground-link messages. Anything else is a
duplicate: counted (``counters.duplicates``), never handled as a neighbour or a command,
and reported as a STATUSTEXT (MAV_SEVERITY_ERROR) at most every ``REPORT_EVERY_S`` of
companion clock, naming what the other source sent (its message, compid, sequence number
and ``time_boot_ms`` against this vehicle's own clock).

Cost: nothing until a frame of the own sysid arrives; then each message sent since the
last check is packed once (a private encoder, on a copy) to get its payload.
"""

from __future__ import annotations

import copy
from collections import deque

from mavio.link import mavlink2 as mav

from .model import Outgoing, Port

SENT_KEPT = 512  # ground-link messages remembered for the echo test (~10 s of broadcasts)
REPORT_EVERY_S = 5.0  # companion clock between two STATUSTEXTs about duplicates


def _frame_key(frame: bytes) -> tuple[int, bytes]:
    """(message id, payload) of a MAVLink 2 frame: what an echo repeats, whoever packed it."""
    if len(frame) < 10 or frame[0] != 0xFD:
        return -1, frame
    return frame[7] | frame[8] << 8 | frame[9] << 16, frame[10:10 + frame[1]]


class DuplicateWatch:
    """What this vehicle sent lately, and the foreign frames of its sysid heard."""

    def __init__(self, sysid: int):
        self.sysid = sysid
        self._sent: deque = deque(maxlen=SENT_KEPT)  # [message, key or None]
        self._mav = mav.MAVLink(None, srcSystem=sysid, srcComponent=191)
        self.foreign = 0  # frames from another source with this sysid
        self.echoes = 0  # own frames heard back
        self._reported_s: float | None = None
        self.last: str | None = None  # what the last foreign frame was (the report's text)

    def sent(self, out: list[Outgoing]) -> None:
        """Remember the messages going out on the ground links (radio, GCS)."""
        for o in out:
            if o.port != Port.AUTOPILOT:
                self._sent.append([o.msg, None])

    def _key_of(self, entry) -> tuple[int, bytes] | None:
        if entry[1] is None:
            try:
                frame = bytes(copy.copy(entry[0]).pack(self._mav))
            except Exception:  # noqa: BLE001 - a message that cannot be packed was never sent
                entry[1] = (-2, b"")
                return None
            entry[1] = _frame_key(frame)
        return entry[1]

    def is_echo(self, msg) -> bool:
        key = _frame_key(bytes(msg.get_msgbuf() or b""))
        return any(self._key_of(e) == key for e in reversed(self._sent))

    def check(self, msg, clock_s: float | None) -> str | None:
        """A frame of the own sysid: None for an echo, else the report to send now (or
        None while one was sent less than REPORT_EVERY_S ago)."""
        if self.is_echo(msg):
            self.echoes += 1
            return None
        self.foreign += 1
        kind = msg.get_type()
        tb = getattr(msg, "time_boot_ms", None)
        clocks = ""
        if tb is not None:
            ours = "none yet" if clock_s is None else f"{clock_s:.3f} s"
            clocks = f", its time_boot_ms {tb / 1000:.3f} s (ours {ours})"
        elif kind == "HEARTBEAT":
            clocks = f", its mode {msg.custom_mode} status {msg.system_status}"
        self.last = (f"duplicate sysid {self.sysid}: another source sends as vehicle {self.sysid} "
                     f"({kind} compid {msg.get_srcComponent()} seq {msg.get_seq()}{clocks}); "
                     f"{self.foreign} frame(s) so far: check --sysid")
        now = clock_s if clock_s is not None else 0.0
        if self._reported_s is not None and now - self._reported_s < REPORT_EVERY_S and now >= self._reported_s:
            return None
        self._reported_s = now
        return self.last
