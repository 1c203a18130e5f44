"""Check a tlog against the MAVLink message definitions (common.xml, as pymavlink has them).

    python -m mavio.conformance FILE.tlog [...]      # prints the problems, exit 1 if any

For every message of every source (system, component): each float field finite; each
enum field a value of its enum (for a bitmask enum, only its flags); headings in [-pi, pi]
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
from pathlib import Path

from .link import MAV_COMP_ID_TELEMETRY_RADIO, RADIO_SYSID, mavlink2 as mav

ANGLE_PI = {"yaw", "roll", "heading_rad"}  # radians in [-pi, pi]
ANGLE_HALF_PI = {"pitch"}  # radians in [-pi/2, pi/2]
MAX_PROBLEMS = 200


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


def check_message(m, problems: list[str], where: str) -> None:
    """Field-by-field checks of one decoded message."""
    cls = type(m)
    units = getattr(cls, "fieldunits_by_name", {})
    enums = getattr(cls, "fieldenums_by_name", {})
    for f in m.get_fieldnames():
        v = getattr(m, f)
        values = v if isinstance(v, (list, tuple)) else [v]
        for x in values:
            if isinstance(x, float) and not math.isfinite(x):
                problems.append(f"{where} {m.get_type()}.{f}={x} is not finite")
        if f in enums and isinstance(v, int) and not _enum_ok(enums[f], v):
            problems.append(f"{where} {m.get_type()}.{f}={v} is not a value of {enums[f]}")
        if units.get(f) == "rad" and isinstance(v, float) and math.isfinite(v):
            if f in ANGLE_PI and not -math.pi <= v <= math.pi:
                problems.append(f"{where} {m.get_type()}.{f}={v:.4f} rad is outside [-pi, pi]")
            if f in ANGLE_HALF_PI and not -math.pi / 2 <= v <= math.pi / 2:
                problems.append(f"{where} {m.get_type()}.{f}={v:.4f} rad is outside [-pi/2, pi/2]")


def check_tlog(path: str | Path) -> tuple[int, list[str]]:
    """(messages read, problems) of a tlog; stops listing after MAX_PROBLEMS."""
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(path), dialect="common")
    problems: list[str] = []
    last_time: dict[tuple, int] = {}
    last_seq: dict[tuple, int] = {}
    n = 0
    counts: dict[tuple, int] = defaultdict(int)
    while (m := log.recv_match()) is not None:
        if m.get_type() == "BAD_DATA":
            problems.append(f"message {n}: BAD_DATA")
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
        if len(problems) >= MAX_PROBLEMS:
            break
    return n, problems


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if not args or args[0] in ("-h", "--help"):
        print(__doc__.strip().splitlines()[0])
        print("usage: python -m mavio.conformance FILE.tlog [...]")
        return 0 if args else 2
    bad = 0
    for path in args:
        n, problems = check_tlog(path)
        for p in problems:
            print(f"{path}: {p}")
        print(f"{path}: {n} messages, {len(problems)} problem(s)")
        bad += len(problems)
    return 1 if bad else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
