"""Slot phase of each vehicle's broadcasts, measured on a run's ``radio.tlog``.

Each LOCAL_POSITION_NED a companion (compid 191) put on the air is stamped in radio.tlog
with the time the radio took it (the bridge's clock, shared by every node: the truth no
vehicle sees). A vehicle's slot phase error is that time less vehicle 1's last such frame
before it, less its slot (``flightcore.companion_settings.slot_offset_ms``), wrapped to
half a broadcast period: 0 when it sends in its slot of vehicle 1's grid
(docs/radio.md, Slot synchronisation).

From the shell: ``python -m sim_bridge.slotphase RUN/radio.tlog [--after S] [--period-ms MS]``
prints each follower's median and 90th-percentile |error| (:func:`main`).
"""

from __future__ import annotations

import argparse
import bisect
import statistics
import sys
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


def main(argv: list[str] | None = None) -> int:
    """``python -m sim_bridge.slotphase TLOG``: one line per vehicle 2..N; exit 2 on a bad file or flag."""
    ap = argparse.ArgumentParser(prog="python -m sim_bridge.slotphase",
                                 description="slot phase error of each vehicle's broadcasts on a run's radio.tlog")
    ap.add_argument("tlog", help="a run's radio.tlog (sim-bridge up / serve --out DIR)")
    ap.add_argument("--after", type=float, default=0.0, metavar="S",
                    help="only broadcasts from S s after the tlog's first record (e.g. past the last boot)")
    ap.add_argument("--period-ms", type=int, default=100, metavar="MS",
                    help="broadcast period: 1000 / companion.broadcast_rate_hz (default 100)")
    ap.add_argument("--vehicles", type=int, metavar="N",
                    help="fleet size, at least 2 (default: the highest sysid heard)")
    args = ap.parse_args(argv)
    if args.period_ms < 1:
        ap.error(f"--period-ms {args.period_ms} must be at least 1")
    if args.vehicles is not None and args.vehicles < 2:  # (0 read as "not given", -1 as "nothing to measure")
        ap.error(f"--vehicles {args.vehicles} must be at least 2 (vehicle 1 and a follower)")
    path = Path(args.tlog)
    if path.is_dir():
        ap.error(f"{path} is a directory: give the run's radio.tlog in it")
    if not path.is_file():
        ap.error(f"{path}: no such file")
    try:
        times = broadcast_times(path, args.after)
    except (OSError, ValueError) as exc:
        ap.error(f"{path}: not a readable tlog ({exc})")
    n = args.vehicles or max(times, default=0)
    if 1 not in times or n < 2:
        after = f" after {args.after:g} s" if args.after else ""
        print(f"{path}: no broadcasts of vehicle 1 and a follower{after} (LOCAL_POSITION_NED from compid 191): "
              "nothing to measure", file=sys.stderr)
        return 1
    stats = summarise(phase_errors(times, n, args.period_ms))
    print(f"slot phase error on {path} (from {args.after:g} s, period {args.period_ms} ms, "
          f"{n} vehicles; |error|, ms):")
    for sysid in range(2, n + 1):
        if sysid in stats:
            med, p90 = stats[sysid]
            print(f"  vehicle {sysid}: median {med:.1f}, p90 {p90:.1f} ({len(times.get(sysid, []))} broadcasts)")
        else:
            print(f"  vehicle {sysid}: no broadcasts")
    return 0


if __name__ == "__main__":
    sys.exit(main())
