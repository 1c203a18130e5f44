"""Ground-station benchmarks (not tests): console update rate and replay throughput.

    .venv/bin/python benchmarks/bench_groundstation.py [--quick]

1. 20 synthetic vehicles broadcasting live at 10 Hz into the real app (headless, 120x40):
   FleetModel ingest rate alone, full redraws per second (every panel, rendered), and the
   delay from a message's arrival to the model.
2. Replay of a synthetic 10-minute, 3-vehicle tlog at 10x: does it finish in 60 s, and how
   far does the console lag behind the replay clock; then the same log as fast as possible.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from groundstation.app import make_app  # noqa: E402
from groundstation.fleet import FleetModel  # noqa: E402
from groundstation.source import MemorySource, ReplaySource  # noqa: E402
from groundstation.synthetic import SyntheticFleet, write_tlog  # noqa: E402

SIZE = (120, 40)


def bench_ingest(n: int = 20, seconds: float = 60.0) -> float:
    fleet = SyntheticFleet(n)
    msgs = [m for k in range(int(seconds * 10)) for m in fleet.messages_at(k / 10)]
    model = FleetModel()
    t0 = time.perf_counter()
    for k, m in enumerate(msgs):
        model.ingest(m, k * 1e-3)
    return len(msgs) / (time.perf_counter() - t0)


async def bench_console(n: int = 20, seconds: float = 5.0) -> dict:
    src = MemorySource(clock=time.time)
    fleet = SyntheticFleet(n)
    stop = threading.Event()
    pushed = []

    def feed():  # the fleet live at 10 Hz
        k = 0
        start = time.time()
        while not stop.is_set():
            t = k / 10
            msgs = fleet.messages_at(t)
            now = time.time()
            src.push_many([(now, m) for m in msgs])
            pushed.append((now, len(msgs)))
            k += 1
            time.sleep(max(0.0, start + (k / 10) - time.time()))

    app = make_app(src, refresh_hz=5.0)
    async with app.run_test(size=SIZE) as pilot:
        th = threading.Thread(target=feed, daemon=True)
        th.start()
        await pilot.pause(1.0)
        # full redraws back to back: update every widget from the model and let it render
        k0, t0 = app.updates, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            app.refresh_views()
            await pilot.pause()
        redraws = (app.updates - k0) / (time.perf_counter() - t0)
        # arrival -> model delay with the normal 5 Hz redraw timer
        lags = []
        end = time.perf_counter() + seconds
        while time.perf_counter() < end:
            await pilot.pause(0.1)
            if app.model.last_rx_s is not None:
                lags.append(time.time() - app.model.last_rx_s)
        stop.set()
        th.join()
        total = sum(c for _, c in pushed)
        return {"vehicles": n, "redraws_per_s": redraws, "messages_per_s_in": total / (pushed[-1][0] - pushed[0][0]),
                "ingested": app.model.messages, "pushed": total,
                "arrival_to_model_ms_median": 1000 * sorted(lags)[len(lags) // 2],
                "arrival_to_model_ms_max": 1000 * max(lags)}


async def bench_replay(path: Path, speed: float, timeout_s: float) -> dict:
    src = ReplaySource(path, speed=speed)
    n = len(src.records)
    app = make_app(src, exit_at_end=True)
    lags = []
    # look often enough to get samples of a fast replay too (x1000: a 10-minute log in 0.6 s)
    every_s = min(0.25, max(0.005, src.duration_s / speed / 50))
    t0 = time.perf_counter()
    async with app.run_test(size=SIZE) as pilot:
        while time.perf_counter() - t0 < timeout_s:
            if app.model.last_rx_s is not None and not src.finished:
                lags.append(src.position() - app.model.last_rx_s)
            if src.finished and app.model.messages >= n:
                break
            await pilot.pause(every_s)
        wall = time.perf_counter() - t0
    return {"records": n, "log_s": src.duration_s, "speed": speed, "wall_s": wall,
            "ideal_wall_s": src.duration_s / speed, "ingested": app.model.messages,
            "lag_s_median": sorted(lags)[len(lags) // 2] if lags else float("nan"),
            "lag_s_max": max(lags) if lags else float("nan"), "lag_samples": len(lags), "redraws": app.updates}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="1-minute log instead of 10 minutes")
    a = ap.parse_args()
    print(f"FleetModel ingest, 20 vehicles: {bench_ingest():,.0f} messages/s")
    c = asyncio.run(bench_console())
    print(f"console, {c['vehicles']} vehicles live at 10 Hz ({c['messages_per_s_in']:.0f} msg/s in): "
          f"{c['redraws_per_s']:.1f} full redraws/s; arrival->model median {c['arrival_to_model_ms_median']:.0f} ms, "
          f"max {c['arrival_to_model_ms_max']:.0f} ms; ingested {c['ingested']}/{c['pushed']}")
    minutes = 1 if a.quick else 10
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "synthetic.tlog"
        t0 = time.perf_counter()
        records = write_tlog(path, SyntheticFleet(3), minutes * 60.0)
        print(f"synthetic {minutes}-minute 3-vehicle tlog: {records} records, {path.stat().st_size / 1e6:.1f} MB, "
              f"written in {time.perf_counter() - t0:.1f} s")
        for speed in (10.0, 1000.0):
            r = asyncio.run(bench_replay(path, speed, timeout_s=minutes * 60.0 / speed * 3 + 60))
            keeps = r["wall_s"] <= r["ideal_wall_s"] * 1.05 + 2.0 and r["ingested"] == r["records"]
            behind = (f"console behind the replay clock median {r['lag_s_median']:.2f} s, max {r['lag_s_max']:.2f} s "
                      f"(log time, {r['lag_samples']} samples)" if r["lag_samples"] else
                      "console lag not measured (the replay ended before the first sample)")
            print(f"replay x{speed:g}: {r['wall_s']:.1f} s wall for {r['log_s']:.0f} s of log (ideal "
                  f"{r['ideal_wall_s']:.1f} s; {r['records'] / r['wall_s']:,.0f} records/s); {behind}; "
                  f"{'keeps up' if keeps else 'does NOT keep up'}; {r['redraws']} redraws")
    return 0


if __name__ == "__main__":
    sys.exit(main())
