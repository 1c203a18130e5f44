"""Per-frame cost of the lockstep tick's messages: pymavlink against mavio.fastpath.

Run: ``.venv/bin/python benchmarks/bench_codec.py [--frames N] [--repeats R]``. Packs and
decodes signed ATTITUDE, LOCAL_POSITION_NED and HIL_ACTUATOR_CONTROLS frames (the signing
of mavio.signing.Signer attached, as on every link of a SITL run) and prints a Markdown
table of microseconds per frame: the median of R repeats of N frames, with the range.
Not a test (docs/performance.md quotes it).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from mavio import fastpath, guard  # noqa: E402
from mavio.signing import Signer  # noqa: E402

KEY = bytes(range(32))


def _mav(sysid: int = 1):
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
    mav.robust_parsing = True
    guard.harden(mav)
    Signer(KEY).attach(mav)
    return mav


def _messages(mav) -> dict:
    return {
        "ATTITUDE": mav.attitude_encode(1000, 0.01, -0.02, 0.3, 0.001, 0.002, 0.003),
        "LOCAL_POSITION_NED": mav.local_position_ned_encode(1000, 1.5, -2.0, -1.0, 0.1, 0.2, -0.05),
        "HIL_ACTUATOR_CONTROLS": mav.hil_actuator_controls_encode(
            1_000_000, [1.02, 0.01, -0.02, 0.003] + [0.0] * 12, mavlink2.MAV_MODE_FLAG_SAFETY_ARMED, 0),
    }


def _per_frame_us(fn, items, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for x in items:
            fn(x)
        out.append((time.perf_counter() - t0) / len(items) * 1e6)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="bench_codec.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=5000, help="frames per repeat (default 5000)")
    ap.add_argument("--repeats", type=int, default=7, help="repeats (default 7)")
    a = ap.parse_args(argv)
    if a.frames < 1 or a.repeats < 1:
        ap.error(f"--frames {a.frames} and --repeats {a.repeats} must be at least 1")
    print(f"load average at the start: {os.getloadavg()[0]:.2f}\n")
    print("| message (signed) | pack: pymavlink | pack: fastpath | decode: pymavlink | decode: fastpath |")
    print("|---|---:|---:|---:|---:|")
    for kind in _messages(_mav()):
        tx = _mav()
        msg = _messages(tx)[kind]
        row = []
        for pack in (lambda _: msg.pack(tx), lambda _: fastpath.pack(tx, msg)):
            row.append(_per_frame_us(pack, range(a.frames), a.repeats))
        # frames with rising signing stamps, so that no decoder refuses one as a replay
        frames = []
        for _ in range(a.frames * a.repeats * 2):
            tx.signing.timestamp += 1
            frames.append(msg.pack(tx))
        half = len(frames) // 2
        ref_rx, fast_rx = _mav(2), _mav(2)
        it_ref, it_fast = iter(frames[:half]), iter(frames[half:])
        row.append(_per_frame_us(lambda _: ref_rx.parse_buffer(next(it_ref)), range(a.frames), a.repeats))
        row.append(_per_frame_us(lambda _: fastpath.decode_frame(fast_rx, next(it_fast)), range(a.frames), a.repeats))
        if fast_rx.signing.goodsig_count != a.frames * a.repeats:  # every frame decoded, none refused
            raise RuntimeError(f"{kind}: the fast path refused frames ({fast_rx.signing.goodsig_count} accepted)")
        print(f"| {kind} | " + " | ".join(f"{statistics.median(r):.1f} us ({min(r):.1f} - {max(r):.1f})"
                                            for r in row) + " |")
    print(f"\nCompanion.receive of one state (ATTITUDE + LOCAL_POSITION_NED, the law step included), "
          f"vehicle 1 of paper-cyclic hearing no neighbour, in-process: {_step_us(a.frames, a.repeats)}")
    print(f"\nload average at the end: {os.getloadavg()[0]:.2f}")
    return 0


def _step_us(n: int, repeats: int) -> str:
    from companion.model import Port
    from companion.vehicle import Companion

    c = Companion.from_scenario(1, "paper-cyclic", overrides=["vehicles.count=3"])
    c.warm_up()
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    states = [(mav.attitude_encode(10 * k, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
               mav.local_position_ned_encode(10 * k, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0)) for k in range(n * (repeats + 1))]
    it = iter(states)

    def one(_):
        att, lpn = next(it)
        c.receive(Port.AUTOPILOT, att)
        c.receive(Port.AUTOPILOT, lpn)

    _per_frame_us(one, range(n), 1)  # the first states arm and take off: not timed
    r = _per_frame_us(one, range(n), repeats)
    return f"{statistics.median(r):.1f} us ({min(r):.1f} - {max(r):.1f})"


if __name__ == "__main__":
    sys.exit(main())
