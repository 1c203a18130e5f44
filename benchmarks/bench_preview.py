"""The preview's cost (issue 11, point 3): what the console's Apply runs before sending.

Run: ``.venv/bin/python benchmarks/bench_preview.py [--repeats 5]``. For 3 vehicles
(paper-cyclic's triangle) and 20 (a polygon of radius 3 m), hovering at their slots after
60 s, the change to ``line-y``: the simulated check alone with 2 Hz samples (batch, up) and
20 Hz samples (the preview: closest approach, peak tilt), then the console's whole plan
(verdict, parameter order, preview: :func:`groundstation.formation.plan`), median wall
times, the compiled kernels already loaded. Not a test: nothing here asserts.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5, help="timed runs per figure (median)")
    args = ap.parse_args(argv)

    from flightcore import scenario as scen
    from groundstation import formation as F
    from sim_bridge import batch, verdict

    for n in (3, 20):
        ov = [f"vehicles.count={n}"] + ([] if n == 3 else ['formation.shape="polygon"', "formation.radius=3"])
        s0 = batch.simulate(scen.load("paper-cyclic", ov).resolve(), duration=60.0, runs=1).states[-1, 0].copy()
        ctx = F.FormationContext("paper-cyclic", tuple(ov[1:]), n)
        cur = ctx.base()
        tgt = dataclasses.replace(cur, shape="line-y")
        live = F.LiveState(s0, 60.0, None)
        F.simulate(ctx, tgt, live)  # the kernels loaded
        held = verdict.live_mission(scen.load("paper-cyclic", ov + ['formation.shape="line-y"']).resolve(), 60.0, None)
        for rate in (verdict.CHECK_OUTPUT_RATE_HZ, verdict.PREVIEW_OUTPUT_RATE_HZ):
            w = [verdict.simulated_check(held, s0, output_rate_hz=rate).wall_s for _ in range(args.repeats)]
            print(f"{n:2d} vehicles: check alone, {rate:g} Hz samples: {statistics.median(w):.3f} s")
        ws = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            p = F.plan(ctx, cur, tgt, live)
            ws.append(time.perf_counter() - t0)
        print(f"{n:2d} vehicles: console plan (verdict + order + preview): {statistics.median(ws):.3f} s; "
              f"{p.verdict.figures}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
