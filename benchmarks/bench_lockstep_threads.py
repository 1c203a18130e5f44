"""A lockstep SITL in one process: what each part's Python costs without process switches.

Run: ``.venv/bin/python benchmarks/bench_lockstep_threads.py [--vehicles 3] [--duration 20]
[--repeats 3]``. Runs ``sim-bridge serve --lockstep`` in the main thread and every
``companion`` in a thread of the same process, over the same loopback UDP links and radio
as ``sim-bridge up`` (signed), and prints the CPU time per tick of the bridge (its
``Bridge.run``) and per state of each companion (its thread's CPU clock over the flight),
and the part of a companion's spent inside ``Companion.receive``. The threads share one
interpreter lock, so the flight is slower than ``up`` (the parts run one at a time) and each
part pays the lock's hand-overs; compare its CPU per part with ``up``'s (summary.json, the
companions' logs): if the parts cost no less here, the switches between processes are not
where a tick's CPU goes. With more than 3 vehicles the flights use the deadline benchmark's
polygon. Not a test.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_sitl  # noqa: E402


def one_flight(n: int, duration_s: float) -> dict:
    import companion.cli as ccli
    import sim_bridge.cli as scli
    from companion import runner, vehicle
    from sim_bridge import bridge

    runners: list = []
    runner_run = runner.Runner.run

    def registered_run(self):
        runners.append(self)
        return runner_run(self)

    bridge_cpu: list[tuple[float, int]] = []
    receive_cpu: dict[int, float] = {}
    run, receive = bridge.Bridge.run, vehicle.Companion.receive

    def timed_run(self):
        t0 = time.thread_time()
        try:
            return run(self)
        finally:
            bridge_cpu.append((time.thread_time() - t0, self.fleet.tick))

    def timed_receive(self, port, msg):
        t0 = time.thread_time()
        try:
            return receive(self, port, msg)
        finally:
            receive_cpu[self.sysid] = receive_cpu.get(self.sysid, 0.0) + time.thread_time() - t0

    bridge.Bridge.run, vehicle.Companion.receive, runner.Runner.run = timed_run, timed_receive, registered_run
    try:
        with tempfile.TemporaryDirectory() as tmp:
            key = Path(tmp) / "signing.key"
            key.write_bytes(os.urandom(32))
            base, rbase = (int(p) for p in bench_sitl.own_ports()[1::2])
            sets = bench_sitl._fleet_args(n)
            threads = []
            for i in range(1, n + 1):
                argv = ["--sysid", str(i), "--autopilot", f"udpout:127.0.0.1:{base + i}",
                        "--radio", f"udpout:127.0.0.1:{rbase + i}", "--scenario", "paper-cyclic",
                        "--set", f"vehicles.count={n}", *sets, "--key", str(key), "--log-level", "warning"]
                th = threading.Thread(target=ccli.main, args=(argv,), daemon=True)
                th.start()
                threads.append(th)
            time.sleep(2.0 + 0.1 * n)  # the companions load the law before the bridge starts
            cpu0 = [time.clock_gettime(time.pthread_getcpuclockid(th.ident)) for th in threads]
            rc = scli.main(["serve", "--vehicles", str(n), "--scenario", "paper-cyclic", "--lockstep",
                            "--out", f"{tmp}/run", "--base-port", str(base), "--radio-base-port", str(rbase),
                            "--gcs-url", bench_sitl.quiet_gcs_url(), "--key", str(key),
                            "--duration", f"{duration_s:g}", *sets])
            if rc != 0:
                raise RuntimeError(f"sim-bridge serve exited {rc}")
            comp = [time.clock_gettime(time.pthread_getcpuclockid(th.ident)) - c0 for th, c0 in zip(threads, cpu0)]
            speed = json.loads(Path(f"{tmp}/run/summary.json").read_text())["sitl"]["sim_speed"]
            for r in runners:  # the companions end (as at the end of `up`) before the next flight
                r.stop()
            for th in threads:
                th.join(5.0)
    finally:
        bridge.Bridge.run, vehicle.Companion.receive, runner.Runner.run = run, receive, runner_run
    cpu, ticks = bridge_cpu[-1]
    return {"bridge_us": 1e6 * cpu / ticks, "companion_us": 1e6 * statistics.mean(comp) / ticks,
            "receive_us": 1e6 * statistics.mean(receive_cpu.values()) / ticks, "speed": speed}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="bench_lockstep_threads.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicles", type=int, default=3)
    ap.add_argument("--duration", type=float, default=20.0, help="simulated seconds per flight")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    main_signal = signal.signal

    def signal_in_main_only(sig, handler):  # a companion thread's handlers are the main thread's job
        if threading.current_thread() is threading.main_thread():
            return main_signal(sig, handler)
        return None

    signal.signal = signal_in_main_only  # type: ignore[assignment]
    runs = [one_flight(args.vehicles, args.duration) for _ in range(args.repeats)]
    print(f"\n{args.vehicles} vehicles, {args.duration:g} s lockstep in one process, {args.repeats} flights\n")
    print("| bridge CPU per tick | companion CPU per state | of which `Companion.receive` | sim speed |")
    print("|---:|---:|---:|---:|")

    def col(k, unit=" us", fmt=".0f"):
        v = [r[k] for r in runs]
        return f"{statistics.median(v):{fmt}}{unit} ({min(v):{fmt}} - {max(v):{fmt}})"

    print(f"| {col('bridge_us')} | {col('companion_us')} | {col('receive_us')} | {col('speed', 'x', '.2f')} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
