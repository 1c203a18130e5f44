"""Fleet-wide changes under bursty loss: every vehicle or none, in lockstep, many seeds.

    .venv/bin/python benchmarks/bench_fleet_config.py [--runs N] [--mode console|mavproxy] [--pgb P]

Each run is the in-process fleet of tests/fleet_harness.py (3 companions of paper-cyclic,
the paper dynamics, lockstep at 100 Hz, Gilbert-Elliott loss per directed link with mean
bursts of 5 frames: ``--pgb`` 0.0857 is 30 % mean loss, docs/performance.md) with a ground
station on the radio. At t = 6 s (mid-flight) it changes FORM_RADIUS to 2:

* ``console``: the console's mechanism (groundstation Controls + FleetModel: PARAM_SET to
  target_system 0, sent again every 2 s until every vehicle echoed it);
* ``mavproxy``: MAVProxy's ``param set`` (PARAM_SET to vehicle 1, 3 attempts 1 s apart).

It prints, over the runs: how many ended with radius 2 on every vehicle, with radius 1 on
every vehicle, with a mix; ticks of a mix (10 ms each) after the change; the time from the
change to done; the aborts; the channel's loss. docs/performance.md (Fleet configuration)
has the figures.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from companion.config import Setup  # noqa: E402
from fleet_harness import RadioFleet, param_set  # noqa: E402


def one(seed: int, mode: str, pgb: float, setup: Setup) -> dict:
    f = RadioFleet(setup, seed=seed, p_gb=pgb, p_bg=0.2, loss_good=0.0, loss_bad=1.0)
    if mode == "console":
        con = f.attach_console()
        f.run(6.0)
        f.record_from = f.t
        con.apply_formation(dataclasses.replace(con.current_settings(), radius_m=2.0))
        start = f.t
        f.run(40.0, until=lambda fl: con.fleet_set is None and not con.fleet_queue)
        attempts = sum(fs.attempts for fs, _ in con.fleet_done)
    else:
        echoes = []
        f.on_gcs = lambda t, m: echoes.append(m.param_value) if (
            m.get_type() == "PARAM_VALUE" and m.get_srcSystem() == 1 and m.param_id == "FORM_RADIUS") else None
        f.run(6.0)
        f.record_from = f.t
        start = f.t
        attempts = 0
        for _ in range(3):
            if 2.0 in echoes:
                break
            f.gcs_send(param_set(1, "FORM_RADIUS", 2.0))
            attempts += 1
            f.run(1.0)
    done = f.t - start
    f.run(6.0)  # a late COMMIT, an adoption would show by now
    radii = set(f.radii())
    return {"end": radii.pop() if len(radii) == 1 else "mix", "ids": len(set(f.ids())), "mixed": f.mixed_ticks(),
            "done": done, "aborts": sum(c.agreement.aborts for c in f.comps), "attempts": attempts,
            "loss": f.lost / f.frames}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=100, help="seeds (default 100)")
    ap.add_argument("--mode", choices=("console", "mavproxy"), default="console")
    ap.add_argument("--pgb", type=float, default=0.0857,
                    help="radio.burst_p_good_to_bad (default 0.0857: 30 %% mean loss with p_bad_to_good 0.2)")
    ap.add_argument("--seed0", type=int, default=0, help="first seed (default 0)")
    a = ap.parse_args(argv)
    setup = Setup.load("paper-cyclic")
    t0 = time.perf_counter()
    rs = [one(a.seed0 + k, a.mode, a.pgb, setup) for k in range(a.runs)]
    wall = time.perf_counter() - t0
    ends = [r["end"] for r in rs]
    done = sorted(r["done"] for r in rs)
    print(f"{a.runs} runs, {a.mode}, mean loss {statistics.mean(r['loss'] for r in rs):.3f}, {wall:.0f} s wall")
    print("| radius 2 everywhere | radius 1 everywhere | mix | runs with a tick of a mix | one id | aborts | "
          "attempts (mean, max) | done after: median, 90 %, max |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    print(f"| {ends.count(2.0)} | {ends.count(1.0)} | {ends.count('mix')} | {sum(r['mixed'] > 0 for r in rs)} | "
          f"{sum(r['ids'] == 1 for r in rs)} | {sum(r['aborts'] for r in rs)} | "
          f"{statistics.mean(r['attempts'] for r in rs):.2f}, {max(r['attempts'] for r in rs)} | "
          f"{statistics.median(done):.2f} s, {done[int(0.9 * (len(done) - 1))]:.2f} s, {done[-1]:.2f} s |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
