"""SITL benchmarks over loopback UDP: lockstep speed, the real-time control deadline, and
formation error / settling time against radio loss and broadcast rate.

Run: ``.venv/bin/python benchmarks/bench_sitl.py [speed|deadline|loss|rate|channel ...]``
(all five without an argument). Prints Markdown tables that docs/performance.md and
docs/radio.md quote. Not a test. ``deadline`` runs ``benchmarks/bench_wait.py probe`` (the
bare 100 Hz loop) beside each real-time flight, so the stack's missed deadlines are judged
against what the host allowed a loop doing nothing during that same flight.

Every run sends its ground-station traffic to a UDP port nobody listens on (not 14550,
where another stack's console on this host may be listening and answering: a ground
station's replies are timed by the wall clock and would make the lockstep tables vary),
and its FC and radio links use a port block of its own, away from the defaults.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from flightcore import metrics, scenario  # noqa: E402
from mavio.argtypes import cpu_latency_us  # noqa: E402
from hostspeed import index_text, python_index  # noqa: E402

SQRT3 = 3 ** 0.5


def quiet_gcs_url() -> str:
    """udpout to a port the OS just handed out and nobody listens on."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"udpout:127.0.0.1:{s.getsockname()[1]}"


def own_ports() -> list[str]:
    """FC and radio port blocks away from the defaults (14600, 14700), which other stacks on
    this host use: a datagram from another run is counted by the companion that gets it and
    reported on the air (NAMED_VALUE_INT), which changes the lockstep tables."""
    base = 30000 + (os.getpid() % 400) * 60
    return ["--base-port", str(base), "--radio-base-port", str(base + 30)]


def up(args: list[str], out: Path, timeout_s: float = 900) -> dict:
    exe = Path(sys.executable).with_name("sim-bridge")
    cmd = [str(exe), "up", "--out", str(out), "--gcs-url", quiet_gcs_url(), *own_ports(), *args]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {r.returncode}:\n{r.stderr[-2000:]}")
    summ = json.loads((out / "summary.json").read_text())
    summ["_wall_s"] = wall
    return summ


def formation_figures(out: Path, summ: dict) -> dict:
    d = np.loadtxt(out / "trajectory.csv", delimiter=",", skiprows=1)
    n = summ["n_vehicles"]
    t = d[::n, 0]
    pos = d[:, 2:4].reshape(-1, n, 2)
    slots = np.array(summ["slots"])[:, :2]
    derr = metrics.distance_error(pos, slots)
    cps = summ["checkpoints"]
    return {
        "d60": cps[0]["distance_error_m"], "d120": cps[-1]["distance_error_m"],
        "cm120": cps[-1]["cm_error_m"],
        "settle2": metrics.settling_time(t, derr, 0.05, 60.0, 120.0) - 60.0,
        "max2": float(derr[t > 60].max()),
    }


def run_cpu(out: Path, summ: dict) -> tuple[float, float]:
    """CPU seconds per simulated second of a run: the bridge's (summary.json
    ``sitl.bridge_cpu_s``) and the companions' together (each one's last log line), the
    figure that survives a shared host (the wall time also measures the other tenants)."""
    t = summ["sitl"]["ticks"] / summ["control_rate_hz"]  # simulated seconds flown
    comp = 0.0
    for i in range(1, summ["n_vehicles"] + 1):
        lines = [ln for ln in (out / f"companion-{i}.log").read_text().splitlines() if "stopping after" in ln]
        comp += float(lines[-1].split("CPU ", 1)[1].split(" s", 1)[0])
    return summ["sitl"]["bridge_cpu_s"] / t, comp / t


SPEED_VARIANTS = (("sleep, SCHED_BATCH (the defaults)", []),
                  ("sleep, `--sched normal`", ["--sched", "normal"]),
                  ("poll, then sleep (`--spin-wait 0.002`), SCHED_BATCH", ["--spin-wait", "0.002"]),
                  ("sleep, SCHED_BATCH, `--cpu-latency 0`", ["--cpu-latency", "0"]))


def bench_speed(tmp: Path, repeats: int = 5) -> None:
    print("\n### Lockstep speed (paper-cyclic, 3 vehicles, 120 s, signed links)\n")
    print(f"load average at the start: {os.getloadavg()[0]:.2f}; {index_text()}; the variants alternate run by run\n")
    print("| waiting, scheduling | sim speed, median | runs | `up` wall time, median (incl. process start) "
          "| CPU s per simulated s: bridge | companions (3) | total, median (range) |")
    print("|---|---:|---|---:|---:|---:|---:|")
    walls: list[list] = [[] for _ in SPEED_VARIANTS]
    levels: list[list] = [[] for _ in SPEED_VARIANTS]  # (Python index before, after, speed) per run
    for k in range(repeats):
        for v, (_, extra) in enumerate(SPEED_VARIANTS):
            out = tmp / f"speed{v}-{k}"
            before = python_index(3)[0]
            s = up(["--vehicles", "3", "--scenario", "paper-cyclic", "--lockstep", "--duration", "120", *extra], out)
            walls[v].append((s["sitl"]["sim_speed"], s["_wall_s"], *run_cpu(out, s)))
            levels[v].append((before, python_index(3)[0], s["sitl"]["sim_speed"]))
    for (label, _), runs in zip(SPEED_VARIANTS, walls):
        speeds = sorted(w[0] for w in runs)
        med = len(runs) // 2
        bridge, comp, total = (sorted(w[2] for w in runs)[med], sorted(w[3] for w in runs)[med],
                               sorted(w[2] + w[3] for w in runs))
        print(f"| {label} | {speeds[med]:.1f}x | {', '.join(f'{x:.1f}' for x in speeds)} "
              f"| {sorted(w[1] for w in runs)[med]:.1f} s | {bridge:.3f} | {comp:.3f} "
              f"| {total[med]:.3f} ({total[0]:.3f} - {total[-1]:.3f}) |")
    print(f"\nload average at the end: {os.getloadavg()[0]:.2f}; {index_text()}")
    print_levels(levels)


FAST_INDEX = 2.2  # M steps/s: between this guest's two speed levels (~1.5 and ~3.0)


def print_levels(levels: list[list]) -> None:
    """The runs by the host's speed level around each (the Python index just before and just
    after it): a shared guest's speed moves within minutes (benchmarks/hostspeed.py), and a run
    whose two readings disagree straddled a change."""
    print(f"\nBy the host's level around each run (Python index before and after; fast: both >= {FAST_INDEX}, "
          f"slow: both below):\n")
    print("| waiting, scheduling | fast: runs, median | slow: runs, median | straddled |")
    print("|---|---|---|---:|")
    for (label, _), runs in zip(SPEED_VARIANTS, levels):
        fast = sorted(x for a, b, x in runs if a >= FAST_INDEX and b >= FAST_INDEX)
        slow = sorted(x for a, b, x in runs if a < FAST_INDEX and b < FAST_INDEX)

        def cell(xs: list) -> str:
            return f"{len(xs)}, {xs[len(xs) // 2]:.1f}x" if xs else "0"

        print(f"| {label} | {cell(fast)} | {cell(slow)} | {len(runs) - len(fast) - len(slow)} |")


def bench_loss(tmp: Path) -> None:
    print("\n### Formation against radio loss (paper-cyclic, lockstep, 10 Hz broadcasts)\n")
    print("| loss model | mean loss | dist. error @60 s | @120 s | max during 2nd leg "
          "| settling after t=60 s (0.05 m) |")
    print("|---|---:|---:|---:|---:|---:|")
    for model in ("independent", "bursty"):
        for loss in (0.0, 0.1, 0.2, 0.3, 0.4, 0.5):
            if model == "bursty" and loss == 0.0:
                continue
            if model == "independent":
                sets = [f"radio.loss={loss}"]
            else:  # Gilbert-Elliott: bad state drops all, mean burst 5 frames
                p_bg = 0.2
                p_gb = loss * p_bg / (1 - loss)
                sets = [f"radio.burst_p_good_to_bad={p_gb:.6f}", f"radio.burst_p_bad_to_good={p_bg}",
                        "radio.burst_loss_bad=1.0", "radio.burst_loss_good=0.0"]
            out = tmp / f"loss-{model}-{loss}"
            args = ["--vehicles", "3", "--scenario", "paper-cyclic", "--lockstep", "--duration", "120"]
            for s_ in sets:
                args += ["--set", s_]
            summ = up(args, out)
            f = formation_figures(out, summ)
            print(f"| {model} | {loss:.0%} | {f['d60']:.4f} m | {f['d120']:.4f} m | {f['max2']:.2f} m "
                  f"| {f['settle2']:.1f} s |")


def bench_rate(tmp: Path) -> None:
    print("\n### Formation against broadcast rate (paper-cyclic, lockstep, no loss)\n")
    print("| broadcast rate | dist. error @60 s | @120 s | max during 2nd leg | settling after t=60 s (0.05 m) |")
    print("|---:|---:|---:|---:|---:|")
    for rate in (1, 2, 5, 10, 20, 50):
        out = tmp / f"rate-{rate}"
        summ = up(["--vehicles", "3", "--scenario", "paper-cyclic", "--lockstep", "--duration", "120",
                   "--set", f"companion.broadcast_rate_hz={rate}"], out)
        f = formation_figures(out, summ)
        print(f"| {rate} Hz | {f['d60']:.4f} m | {f['d120']:.4f} m | {f['max2']:.2f} m | {f['settle2']:.1f} s |")


def _fleet_args(n: int) -> list[str]:
    """:func:`fleet_overrides` as ``--set`` flags of ``sim-bridge up``."""
    return [a for kv in fleet_overrides(n) for a in ("--set", kv)]


def fleet_overrides(n: int) -> list[str]:
    """The scenario overrides of the deadline scenario (without ``vehicles.count``, which
    ``up`` takes from ``--vehicles``): paper-cyclic for 3 vehicles (its own start and waypoints); for
    more, a polygon of radius n/4 on a complete, normalised graph, every vehicle starting on
    the ground under its slot about the origin and the CM reference 1 m away, at (1, 0), so
    the fleet has settled by t = 60 s in lockstep and the distance error then measures how
    well it holds its shape. (From paper-cyclic's grid start and its (3, 0) waypoint, 20
    vehicles are still 8 m off their shape at 60 s with an ideal link: the leader, eq (58)
    with N = 20, runs 18 m ahead of followers whose normalised pull towards it is 1/19.)"""
    if n == 3:
        return []
    sets = ["formation.shape=polygon", f"formation.radius={max(1.0, n / 4):.2f}",
            "topology.kind=complete", "law.normalise_consensus=true",
            "reference.waypoints=[{t = 0.0, x = 1.0, y = 0.0}]"]
    m = scenario.load("paper-cyclic", [*sets, f"vehicles.count={n}"]).resolve()
    starts = ", ".join(f"[{sx:.4f}, {sy:.4f}, 0.0]" for sx, sy in m.slots[:, :2])
    sets.append(f"vehicles.initial_positions=[{starts}]")
    return sets


def _flight_start(out: Path, proc: subprocess.Popen, timeout_s: float) -> float:
    """Monotonic time the real-time flight started: the first streamed rows of
    trajectory.csv (flushed every second) minus the simulated time of the last of them."""
    end = time.monotonic() + timeout_s
    path = out / "trajectory.csv"
    while time.monotonic() < end and proc.poll() is None:
        try:
            rows = path.read_text().splitlines()[1:]
        except OSError:
            rows = []
        now = time.monotonic()
        if rows and rows[-1].count(",") == 10:
            return now - float(rows[-1].split(",")[0])
        time.sleep(0.02)
    raise RuntimeError(f"{out}: no trajectory row within {timeout_s:g} s (exit {proc.poll()})")


def up_with_probe(args: list[str], out: Path, timeout_s: float = 900) -> tuple[dict, np.ndarray]:
    """``up`` as :func:`up`, with ``bench_wait.py probe`` (the bare 100 Hz loop) running in its
    own process meanwhile; returns the summary and the probe's (deadline, lateness) rows of
    the flight's wall-clock window (from the first trajectory row back to t = 0, for
    ``sitl.wall_s``)."""
    out.mkdir(parents=True, exist_ok=True)
    probe_file = out / "probe.npy"
    probe = subprocess.Popen([sys.executable, str(ROOT / "benchmarks" / "bench_wait.py"), "probe",
                              "--out", str(probe_file)], start_new_session=True)
    exe = Path(sys.executable).with_name("sim-bridge")
    cmd = [str(exe), "up", "--out", str(out), "--gcs-url", quiet_gcs_url(), *own_ports(), *args]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        t0 = time.perf_counter()
        start = _flight_start(out, proc, timeout_s)
        _, err = proc.communicate(timeout=max(1.0, timeout_s - (time.perf_counter() - t0)))
    finally:
        for p in (proc, probe):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(10)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode}:\n{err[-2000:]}")
    summ = json.loads((out / "summary.json").read_text())
    rows = np.load(probe_file)
    inside = (rows[:, 0] >= start) & (rows[:, 0] <= start + summ["sitl"]["wall_s"])
    return summ, rows[inside]


def deadline_variants(scheds=("default",), latencies=("off",)) -> tuple:
    """The ``sim-bridge up`` variants of the deadline table, (label, flags): every ``--sched``
    policy ("default": up's own) with every ``--cpu-latency`` ("off": none held)."""
    out = []
    for sched in dict.fromkeys(scheds):
        for lat in dict.fromkeys(latencies):
            flags = [*([] if sched == "default" else ["--sched", sched]),
                     *([] if lat == "off" else ["--cpu-latency", lat])]
            out.append((f"`{' '.join(flags)}`" if flags else "default", flags))
    return tuple(out)


def bench_deadline(tmp: Path, sizes=(3, 10, 20), repeats: int = 3, duration_s: float = 60.0,
                   variants=(("default", []),)) -> None:
    print(f"\n### Real-time control deadline beside the host's jitter (100 Hz controller, {duration_s:g} s flights)\n")
    print("A state's deadline is met when its answer reaches the bridge (kernel receive time)")
    print("within one control period of the state being sent. The probe, a bare 100 Hz loop")
    print("(`bench_wait.py probe`) in its own process during the same flight, counts its")
    print("wake-ups more than one period late. Ratio = stack's missed fraction / probe's late")
    print(f"fraction (0 for a run that missed nothing). {repeats} runs per size; the run of median ratio is")
    print("shown (of an even number, the upper middle one), with the ranges.")
    print(f"Distance error at the end of the flight ({duration_s:g} s) in real")
    print("time (median, range) and in lockstep (the same scenario, deterministic: one run).")
    if len(variants) > 1:
        print("The variants (flags of `sim-bridge up`) alternate run by run.")
    print(f"\nload average at the start: {os.getloadavg()[0]:.2f}; {index_text()}\n")
    print("CPU: cores the stack used (bridge + companions, CPU s per simulated s). Worst second: the")
    print("fraction of the fleet's states missed in its worst second of the run, and in how many")
    print("seconds any was missed (summary.json `deadline_missed_by_s`). Pooled: the misses and late")
    print("wake-ups of all the runs of a size added up, and their ratio: a probe of one 60 s flight has")
    print("6,000 wake-ups, so one late wake-up more or less moves a run's ratio a long way.\n")
    print("| vehicles | variant | stack: states missed | probe: wake-ups > 1 period late | ratio | ratio range "
          "| bridge ticks > 1 period late | CPU (cores) | worst second (seconds with misses) "
          "| dist. error, real time | range | lockstep | real time / lockstep "
          "| pooled: stack missed, probe late, ratio |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for n in sizes:
        rows: dict = {label: [] for label, _ in variants}
        base = ["--vehicles", str(n), "--scenario", "paper-cyclic", "--duration", f"{duration_s:g}", *_fleet_args(n)]
        for r in range(repeats):
            for v_i, (label, flags) in enumerate(variants):
                run_dir = tmp / f"rt-{n}-v{v_i}-{r}"
                summ, probe = up_with_probe([*base, "--realtime", *flags], run_dir, timeout_s=duration_s + 300)
                vs = summ["sitl"]["vehicles"].values()
                on = sum(v["deadline_on_time"] for v in vs)
                miss = sum(v["deadline_missed"] for v in vs)
                stack = miss / max(1, on + miss)
                n_late = int(np.sum(probe[:, 1] > 0.01))  # the probe's wake-ups > 1 period late
                late = n_late / len(probe) if len(probe) else float("nan")
                by_s: dict = {}  # the fleet's misses by second of the run
                for v in vs:
                    for k, m in v.get("deadline_missed_by_s", []):
                        by_s[k] = by_s.get(k, 0) + m
                # a stack that missed nothing meets any multiple of the probe (0 / 0 is 0, not inf)
                ratio = 0.0 if stack == 0 else stack / late if late > 0 else float("inf")
                rows[label].append({"ratio": ratio, "stack": stack, "missed": miss, "states": on + miss,
                                    "late": n_late,
                                    "probe": late, "wakeups": len(probe),
                                    "ticks": summ["sitl"]["schedule_late_ticks"],
                                    "d": summ["checkpoints"][0]["distance_error_m"],
                                    "cpu": sum(run_cpu(run_dir, summ)),
                                    "worst": max(by_s.values(), default=0) / (n * summ["control_rate_hz"]),
                                    "seconds": len(by_s)})
        lock = up([*base, "--lockstep"], tmp / f"ls-{n}", timeout_s=duration_s * 10 + 300)
        d_lock = lock["checkpoints"][0]["distance_error_m"]
        for label, _ in variants:
            rs = sorted(rows[label], key=lambda x: x["ratio"])
            m = rs[len(rs) // 2]
            ds = sorted(x["d"] for x in rs)
            d_med = ds[len(ds) // 2]
            runs = ", ".join(f"{x['stack']:.2%}" for x in rows[label])
            missed, states = sum(x["missed"] for x in rs), sum(x["states"] for x in rs)
            late, wakeups = sum(x["late"] for x in rs), sum(x["wakeups"] for x in rs)
            p_stack, p_probe = missed / max(1, states), late / max(1, wakeups)
            p_ratio = 0.0 if missed == 0 else p_stack / p_probe if late else float("inf")
            pooled = (f"{missed} of {states} ({p_stack:.3%}), {late} of {wakeups} ({p_probe:.3%}), "
                      f"{p_ratio:.2f}")
            print(f"| {n} | {label} | {m['stack']:.2%} (runs {runs}) | {m['probe']:.2%} "
                  f"({m['wakeups']} wake-ups) | {m['ratio']:.2f} "
                  f"| {rs[0]['ratio']:.2f} - {rs[-1]['ratio']:.2f} | {m['ticks']} | {m['cpu']:.2f} "
                  f"| {m['worst']:.0%} ({m['seconds']}) | {d_med:.4f} m "
                  f"| {ds[0]:.4f} - {ds[-1]:.4f} m | {d_lock:.4f} m | {d_med / d_lock:.2f} | {pooled} |", flush=True)
    print(f"\nload average at the end: {os.getloadavg()[0]:.2f}; {index_text()}")


def bench_channel(tmp: Path) -> None:
    print("\n### Measured channel saturation (lockstep, 20 s, no loss configured)\n")
    print("| vehicles | broadcast rate | frames offered | delivered / (sent x receivers) | dropped: CSMA failure "
          "| dropped: queue full |")
    print("|---:|---:|---:|---:|---:|---:|")
    for rate in (10, 20):
        for n in (3, 6, 9, 12, 15):
            out = tmp / f"ch-{n}-{rate}"
            args = ["--vehicles", str(n), "--scenario", "paper-cyclic", "--lockstep", "--duration", "20",
                    "--set", f"companion.broadcast_rate_hz={rate}"]
            if n != 3:
                args += ["--set", "formation.shape=polygon", "--set", f"formation.radius={max(1.0, n / 4):.2f}",
                         "--set", "topology.kind=complete", "--set", "law.normalise_consensus=true"]
            summ = up(args, out, timeout_s=600)
            nodes = {k: v for k, v in summ["sitl"]["radio"]["nodes"].items() if k != "255"}
            sent = sum(v["sent"] for v in nodes.values())
            delivered = sum(v["delivered"] for v in summ["sitl"]["radio"]["nodes"].values())
            csma = sum(v["dropped_channel_access"] for v in nodes.values())
            queue = sum(v["dropped_queue_full"] for v in nodes.values())
            print(f"| {n} | {rate} Hz | {sent} | {delivered / max(1, sent * n):.1%} | {csma} | {queue} |")


BENCHES = {"speed": bench_speed, "deadline": bench_deadline, "loss": bench_loss, "rate": bench_rate,
           "channel": bench_channel}


def _latency_variant(text: str) -> str:
    """``off``, or a value ``sim-bridge up --cpu-latency`` takes (mavio.argtypes.cpu_latency_us)."""
    return text if text == "off" else str(cpu_latency_us(text))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="bench_sitl.py", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("which", nargs="*", metavar="BENCH", help=f"which tables: {', '.join(BENCHES)} (default: all)")
    ap.add_argument("--keep", metavar="DIR", help="keep the run directories in DIR (default: a temporary one)")
    ap.add_argument("--sizes", type=int, nargs="+", metavar="N", default=[3, 10, 20],
                    help="deadline: fleet sizes (default 3 10 20)")
    ap.add_argument("--repeats", type=int, default=3, metavar="R", help="deadline: runs per size (default 3)")
    ap.add_argument("--sched", nargs="+", metavar="POLICY", choices=("default", "batch", "normal"),
                    default=["default"], help="deadline: `sim-bridge up --sched` variants, alternated run by run "
                                              "(default: up's own default)")
    ap.add_argument("--cpu-latency", nargs="+", metavar="US", type=_latency_variant, default=["off"],
                    help="deadline: `sim-bridge up --cpu-latency` variants (a number of microseconds, or off: "
                         "none held), alternated run by run with every --sched one (default: off)")
    ap.add_argument("--duration", type=float, default=60.0, metavar="S", help="deadline: flight length (default 60)")
    a = ap.parse_args(argv)
    for w in a.which:
        if w not in BENCHES:
            ap.error(f"unknown benchmark {w!r}; choose from {', '.join(BENCHES)}")
    if any(n < 1 for n in a.sizes) or a.repeats < 1 or not a.duration > 0:
        ap.error(f"--sizes {a.sizes}, --repeats {a.repeats} and --duration {a.duration} must be positive")
    which = a.which or list(BENCHES)
    benches = dict(BENCHES, deadline=lambda tmp: bench_deadline(tmp, sizes=tuple(a.sizes), repeats=a.repeats,
                                                                duration_s=a.duration,
                                                                variants=deadline_variants(a.sched, a.cpu_latency)))
    if a.keep:
        Path(a.keep).mkdir(parents=True, exist_ok=True)
        for w in which:
            benches[w](Path(a.keep))
        return
    with tempfile.TemporaryDirectory() as d:
        for w in which:
            benches[w](Path(d))


if __name__ == "__main__":
    main()
