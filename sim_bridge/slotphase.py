"""Slot phase of each vehicle's broadcasts, measured on a run's ``radio.tlog``.

Each LOCAL_POSITION_NED a companion (compid 191) put on the air is stamped in radio.tlog
with the time the radio took it (the bridge's clock, shared by every node: the truth no
vehicle sees). A vehicle's slot phase error is that time less vehicle 1's last such frame
before it, less its slot (``flightcore.companion_settings.slot_offset_ms``), wrapped to
half a broadcast period: 0 when it sends in its slot of vehicle 1's grid
(docs/radio.md, Slot synchronisation).
"""

from __future__ import annotations

import bisect
import statistics
from pathlib import Path

from flightcore.companion_settings import slot_offset_ms
from mavio.tlog import read_tlog

COMPANION_COMPID = 191


def broadcast_times(tlog: str | Path, after_s: float = 0.0) -> dict[int, list[float]]:
    """sysid -> times (s from the first record) of its LOCAL_POSITION_NED on the air."""
    out: dict[int, list[float]] = {}
    t0 = None
    for ts, m in read_tlog(tlog):
        if t0 is None:
            t0 = ts
        if m.get_type() != "LOCAL_POSITION_NED" or m.get_srcComponent() != COMPANION_COMPID:
            continue
        if ts - t0 >= after_s:
            out.setdefault(m.get_srcSystem(), []).append(ts - t0)
    return out


def phase_errors(times: dict[int, list[float]], n: int, period_ms: int, slots: bool = True) -> dict[int, list[float]]:
    """sysid (2..n) -> the slot phase error of each of its broadcasts, ms (see the module docstring)."""
    ref = times.get(1, [])
    half = period_ms / 2.0
    out: dict[int, list[float]] = {}
    for sysid in range(2, n + 1):
        slot = slot_offset_ms("bcast", sysid, n, period_ms) if slots else 0
        errs = []
        for t in times.get(sysid, []):
            k = bisect.bisect_right(ref, t) - 1
            if k < 0:
                continue
            d = (t - ref[k]) * 1000.0 - slot
            errs.append((d + half) % period_ms - half)
        out[sysid] = errs
    return out


def summarise(errors: dict[int, list[float]]) -> dict[int, tuple[float, float]]:
    """sysid -> (median |error|, 90th percentile |error|), ms."""
    res = {}
    for sysid, errs in errors.items():
        a = sorted(abs(e) for e in errs)
        if a:
            res[sysid] = (statistics.median(a), a[min(len(a) - 1, int(0.9 * len(a)))])
    return res
