"""Check a tlog against the MAVLink message definitions (common.xml, as pymavlink has them).

    python -m mavio.conformance FILE.tlog [...]      # prints the problems, exit 1 if any

Every record of the log is read, to the end; every problem is counted, the first
``MAX_PROBLEMS`` of each log are listed and the summary line says how many more there
were (e.g. ``46889 messages, 5120 problem(s): the first 200 listed, 4920 more not shown``).

For every message of every source (system, component): each float field finite; each
enum field a value of its enum (for a bitmask enum, only its flags), except a field that
echoes the request it answers (:data:`ECHOED`: COMMAND_ACK.command is the id of the command
acknowledged, whatever it was, an unknown one answered UNSUPPORTED included); headings in [-pi, pi]
and pitch in [-pi/2, pi/2] where common.xml gives radians of those ranges (ATTITUDE,
POSITION_TARGET_LOCAL_NED.yaw, ...); ``time_boot_ms`` never going back per source and
message; and each source's sequence numbers moving forward (mod 256, gaps allowed: a
radio loses frames). The radio (sysid 51, compid 68) is one modem per node, each counting
its own sequence to its own host, so a log that merges them (radio.tlog) cannot check its
sequence; its fields are checked like any other.
"""

from __future__ import annotations

import math
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

from .link import MAV_COMP_ID_TELEMETRY_RADIO, RADIO_SYSID, mavlink2 as mav

ANGLE_PI = {"yaw", "roll", "heading_rad"}  # radians in [-pi, pi]
ANGLE_HALF_PI = {"pitch"}  # radians in [-pi/2, pi/2]
MAX_PROBLEMS = 200  # problems listed per log (all of them are counted)
# enum fields that echo the request they answer, held to no enum: the spec has COMMAND_ACK
# carry the command id of the COMMAND_LONG/COMMAND_INT it acknowledges (an unknown command
# is answered MAV_RESULT_UNSUPPORTED with its own id), MISSION_ACK the mission type of the
# transaction, PARAM_EXT_ACK the type of the PARAM_EXT_SET
ECHOED = frozenset({("COMMAND_ACK", "command"), ("MISSION_ACK", "mission_type"), ("PARAM_EXT_ACK", "param_type")})


@dataclass
class Problems:
    """Problems of one log: ``total`` counted, the first ``limit`` of them in ``listed``."""

    limit: int = MAX_PROBLEMS
    total: int = 0
    listed: list[str] = field(default_factory=list)

    def append(self, text: str) -> None:
        self.total += 1
        if len(self.listed) < self.limit:
            self.listed.append(text)

    @property
    def unlisted(self) -> int:
        return self.total - len(self.listed)


@dataclass
class TlogCheck:
    """What :func:`check_tlog` found: ``messages`` decoded (every record to the end),
    ``bad_data`` records that did not decode, and the problems (each of those is one)."""

    messages: int
    bad_data: int
    problems: Problems

    def summary(self) -> str:
        p = self.problems
        text = f"{self.messages} messages, {p.total} problem(s)"
        if p.unlisted:
            text += f": the first {len(p.listed)} listed, {p.unlisted} more not shown"
        return text


def _enum_ok(name: str, value: int) -> bool:
    entries = mav.enums.get(name)
    if entries is None:
        return True
    values = [v for v, e in entries.items() if not e.name.endswith("_ENUM_END")]
    if value in values:
        return True
    bitmask = values and all(v > 0 and v & (v - 1) == 0 for v in values)
    if bitmask:
        allowed = 0
        for v in values:
            allowed |= v
        return value & ~allowed == 0
    return False


def check_message(m, problems: list[str] | Problems, where: str) -> None:
    """Field-by-field checks of one decoded message (appended to ``problems``)."""
    cls = type(m)
    units = getattr(cls, "fieldunits_by_name", {})
    enums = getattr(cls, "fieldenums_by_name", {})
    for f in m.get_fieldnames():
        v = getattr(m, f)
        values = v if isinstance(v, (list, tuple)) else [v]
        for x in values:
            if isinstance(x, float) and not math.isfinite(x):
                problems.append(f"{where} {m.get_type()}.{f}={x} is not finite")
        if f in enums and isinstance(v, int) and (m.get_type(), f) not in ECHOED and not _enum_ok(enums[f], v):
            problems.append(f"{where} {m.get_type()}.{f}={v} is not a value of {enums[f]}")
        if units.get(f) == "rad" and isinstance(v, float) and math.isfinite(v):
            if f in ANGLE_PI and not -math.pi <= v <= math.pi:
                problems.append(f"{where} {m.get_type()}.{f}={v:.4f} rad is outside [-pi, pi]")
            if f in ANGLE_HALF_PI and not -math.pi / 2 <= v <= math.pi / 2:
                problems.append(f"{where} {m.get_type()}.{f}={v:.4f} rad is outside [-pi/2, pi/2]")


def check_tlog(path: str | Path, limit: int = MAX_PROBLEMS) -> TlogCheck:
    """Check every record of a tlog, to the end; every problem is counted, the first
    ``limit`` are listed."""
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(path), dialect="common")
    problems = Problems(limit)
    last_time: dict[tuple, int] = {}
    last_seq: dict[tuple, int] = {}
    n = bad = 0
    counts: dict[tuple, int] = defaultdict(int)
    while (m := log.recv_match()) is not None:
        if m.get_type() == "BAD_DATA":
            bad += 1
            problems.append(f"after message {n}: BAD_DATA")
            continue
        n += 1
        src = (m.get_srcSystem(), m.get_srcComponent())
        where = f"message {n} from {src[0]}:{src[1]}"
        check_message(m, problems, where)
        t = getattr(m, "time_boot_ms", None)
        key = (src, m.get_type())
        if t is not None:
            if key in last_time and t < last_time[key]:
                problems.append(f"{where} {m.get_type()}.time_boot_ms={t} went back from {last_time[key]}")
            last_time[key] = t
        seq = m.get_seq()
        if src == (RADIO_SYSID, MAV_COMP_ID_TELEMETRY_RADIO):
            continue
        if src in last_seq:
            step = (seq - last_seq[src]) % 256
            if step == 0 or step > 128:
                problems.append(f"{where} sequence {seq} after {last_seq[src]}: not forward")
        last_seq[src] = seq
        counts[src] += 1
    return TlogCheck(n, bad, problems)


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if not args or args[0] in ("-h", "--help"):
        print(__doc__.strip().splitlines()[0])
        print("usage: python -m mavio.conformance FILE.tlog [...]")
        return 0 if args else 2
    bad = 0
    for path in args:
        check = check_tlog(path)
        for p in check.problems.listed:
            print(f"{path}: {p}")
        print(f"{path}: {check.summary()}")
        bad += check.problems.total
    return 1 if bad else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
