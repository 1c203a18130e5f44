"""Soak benchmark: a long lockstep SITL run under bursty loss and a flood of malformed input.

Run: ``.venv/bin/python benchmarks/soak.py [--duration 600] [--rate 10000] [--loss 0.2]
[--out runs/soak]``. It starts ``sim-bridge up`` (paper-cyclic, 3 vehicles, lockstep,
signing on) with Gilbert-Elliott radio loss of ``--loss`` in bursts, and sends ``--rate``
hostile datagrams per wall-clock minute into *each* listening port: the bridge's three FC
ports and three radio ports, the hub's ground-station socket, and each companion's two
sockets (found in /proc). Every ``--sample`` seconds it records each process's RSS and the
simulated time the vehicles' broadcasts have reached (a stall of the simulated clock for
more than 5 s of wall time counts as a hang). At the end it reads trajectory.csv and
summary.json and prints a report (formation error bounds after convergence, drops,
crashes, hangs, RSS over time); ``--json FILE`` writes it as JSON. Not a test: nothing
here asserts; docs/reliability.md quotes a run.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mavio.codec import FrameCodec  # noqa: E402
from mavio.fuzz import KINDS, Fuzzer  # noqa: E402
from mavio.signing import Signer, load_key  # noqa: E402
from sim_bridge.udp import pick_port_block  # noqa: E402

HOST = "127.0.0.1"
HANG_S = 5.0


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[-1].split()[0] != "Z"
    except OSError:
        return False


def udp_ports_of(pid: int) -> list[int]:
    """Local UDP ports of the sockets process ``pid`` holds (from /proc)."""
    inodes = set()
    try:
        for fd in Path(f"/proc/{pid}/fd").iterdir():
            try:
                link = os.readlink(fd)
            except OSError:
                continue
            if link.startswith("socket:["):
                inodes.add(link[8:-1])
    except OSError:
        return []
    ports = []
    for line in Path("/proc/net/udp").read_text().splitlines()[1:]:
        f = line.split()
        if f[9] in inodes:
            ports.append(int(f[1].split(":")[1], 16))
    return sorted(ports)


def formation_bounds(out: Path, slots: np.ndarray, after_s: float) -> dict:
    """Max distance / slot / CM errors over the trajectory after ``after_s`` (reference at (10, 0))."""
    d = np.loadtxt(out / "trajectory.csv", delimiter=",", skiprows=1)
    d = d[d[:, 0] >= after_s]
    ts = np.unique(d[:, 0])
    n = slots.shape[0]
    pos = d[:, 2:4].reshape(len(ts), n, 2)
    side = np.linalg.norm(slots[0, :2] - slots[1, :2])
    dist = np.array([[np.linalg.norm(p[i] - p[j]) for i in range(n) for j in range(i + 1, n)] for p in pos])
    cm = pos.mean(axis=1)
    cm_err = np.hypot(cm[:, 0] - 10.0, cm[:, 1])
    alt = d[:, 4].reshape(len(ts), n)
    return {"from_s": after_s, "to_s": float(ts[-1]), "samples": int(len(ts)),
            "distance_error_max_m": float(np.abs(dist - side).max()),
            "distance_error_p99_m": float(np.percentile(np.abs(dist - side), 99)),
            "cm_error_max_m": float(cm_err.max()), "cm_error_p99_m": float(np.percentile(cm_err, 99)),
            "altitude_error_max_m": float(np.abs(alt - 1.0).max())}


class Injector(threading.Thread):
    """``rate_per_min`` hostile datagrams per wall minute into each of ``targets()``."""

    def __init__(self, targets, rate_per_min: float, seed: int):
        super().__init__(daemon=True)
        self.targets = targets
        self.period = 60.0 / rate_per_min if rate_per_min > 0 else math.inf
        self.fz = Fuzzer(seed=seed, weights={k: (0.02 if k == "oversized" else 1.0) for k in KINDS},
                         oversize_bytes=20_000)
        self.sent = 0
        self.stop = threading.Event()
        self.socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(4)]

    def run(self):
        nxt = time.monotonic()
        k = 0
        while not self.stop.is_set():
            for addr in self.targets():
                try:
                    self.socks[k % len(self.socks)].sendto(self.fz.next(), addr)
                    self.sent += 1
                except OSError:
                    pass
                k += 1
            nxt += self.period
            delay = nxt - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -1.0:
                nxt = time.monotonic()  # cannot keep up: do not burst to catch up
        for s in self.socks:
            s.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=600.0, help="simulated seconds (600)")
    ap.add_argument("--rate", type=float, default=10_000.0,
                    help="hostile datagrams per wall minute per port (0: none, a control run)")
    ap.add_argument("--loss", type=float, default=0.2, help="mean radio frame loss, in bursts (0.2)")
    ap.add_argument("--out", default="runs/soak")
    ap.add_argument("--sample", type=float, default=2.0, help="wall seconds between samples")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--json", help="write the report here as JSON")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="an extra scenario override for the run (sim-bridge up --set), repeatable")
    args = ap.parse_args(argv)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    base = pick_port_block(HOST, 38000, range(1, 4))
    radio = pick_port_block(HOST, base + 10, range(0, 4), avoid={base + 1, base + 2, base + 3})
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind((HOST, radio))
    gcs.settimeout(0.1)
    # Gilbert-Elliott: bad state 1/4 of the time, 80 % loss there, loss_good so the mean is --loss
    p_gb, p_bg, loss_bad = 0.1, 0.3, 0.8
    loss_good = max(0.0, (args.loss - 0.25 * loss_bad) / 0.75)
    cmd = [sys.executable, "-m", "sim_bridge.cli", "up", "--vehicles", "3", "--scenario", "paper-cyclic",
           "--lockstep", "--duration", repr(args.duration), "--out", str(out), "--base-port", str(base),
           "--radio-base-port", str(radio + 1), "--gcs-url", f"udpout:{HOST}:{radio}",
           "--set", f"radio.burst_p_good_to_bad={p_gb}", "--set", f"radio.burst_p_bad_to_good={p_bg}",
           "--set", f"radio.burst_loss_good={loss_good:.4f}", "--set", f"radio.burst_loss_bad={loss_bad}",
           "--seed", str(args.seed), *[a for kv in args.set for a in ("--set", kv)]]
    print("$", " ".join(cmd), flush=True)
    t0 = time.monotonic()
    up = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    ep = out / "endpoints.json"
    while not ep.exists() and up.poll() is None:
        time.sleep(0.05)
    recs = json.loads(ep.read_text())
    procs = {"launcher": up.pid, **{(r["role"] if r["sysid"] is None else f"companion-{r['sysid']}"): r["pid"]
                                   for r in recs}}
    hub_addr = [None]
    state = {"targets": []}

    def targets():
        return state["targets"]

    inj = Injector(targets, args.rate, args.seed)
    samples = []
    key_file = recs[0].get("signing_key")
    # only the fleet's signed broadcasts tell the simulated time (hostile frames are on the air too)
    parser = FrameCodec(0, 0, Signer(load_key(key_file)) if key_file else None)
    sim_ms, last_progress, longest_stall = 0, time.monotonic(), 0.0
    next_sample = time.monotonic()
    started = False
    inject_t0 = None
    finished = False  # the bridge has exited (end of run): no more crash / stall checks
    crashed = {}
    try:
        while up.poll() is None:
            try:
                data, addr = gcs.recvfrom(65535)
                hub_addr[0] = addr
                for m in parser.decode(data):
                    if (m.get_type() == "LOCAL_POSITION_NED" and 1 <= m.get_srcSystem() <= 3
                            and sim_ms < m.time_boot_ms <= args.duration * 1000 + 1000):
                        sim_ms = m.time_boot_ms
                        last_progress = time.monotonic()
            except (socket.timeout, BlockingIOError):
                pass
            now = time.monotonic()
            finished = finished or not alive(procs["bridge"])
            if sim_ms > 0 and not finished:
                longest_stall = max(longest_stall, now - last_progress)
            if not started and sim_ms > 1000:
                recs = json.loads(ep.read_text())
                tg = [(HOST, int(u.rsplit(":", 1)[1])) for r in recs for u in r["listens"]]
                tg.append(hub_addr[0])
                for r in recs:
                    if r["role"] == "companion":
                        tg += [(HOST, p) for p in udp_ports_of(r["pid"])]
                state["targets"] = tg
                if args.rate > 0:
                    inj.start()
                inject_t0 = now
                started = True
                print(f"injecting into {len(tg)} ports: {tg}", flush=True)
            if now >= next_sample:
                next_sample = now + args.sample
                row = {"wall_s": round(now - t0, 1), "sim_s": sim_ms / 1000.0, "injecting": started,
                       "rss_mb": {k: rss_mb(p) for k, p in procs.items()}, "sent": inj.sent}
                for k, p in procs.items():
                    if k not in ("launcher", "bridge") and not finished and not alive(p) and k not in crashed:
                        crashed[k] = row["wall_s"]
                samples.append(row)
                print(f"  wall {row['wall_s']:6.1f} s  sim {row['sim_s']:7.1f} s  sent {inj.sent:7d}  RSS MB "
                      + " ".join(f"{k}={v:.0f}" for k, v in row["rss_mb"].items() if v), flush=True)
    finally:
        inject_s = time.monotonic() - inject_t0 if inject_t0 is not None else 0.0
        inj.stop.set()
        stdout, stderr = up.communicate(timeout=120)
        gcs.close()
    wall = time.monotonic() - t0
    summ = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
    slots = np.array(summ.get("slots", [[0, 0, 0, 0]] * 3))
    report = {
        "command": " ".join(cmd), "exit_status": up.returncode, "wall_s": round(wall, 1),
        "simulated_s": summ.get("duration"), "datagrams_injected": inj.sent,
        "ports_attacked": len(state["targets"]),
        "injection_wall_s": round(inject_s, 1),
        "injected_per_port_per_wall_min": round(60 * inj.sent / max(1, len(state["targets"])) / max(inject_s, 1e-9)),
        "crashed": crashed, "run_completed": bool(summ) and summ.get("duration", 0) >= args.duration - 0.05,
        "longest_sim_clock_stall_wall_s": round(longest_stall, 2),
        "hangs": longest_stall > HANG_S,
        "rss_mb": {k: {"at_injection_start": next((s["rss_mb"][k] for s in samples
                                                    if s["injecting"] and s["rss_mb"].get(k)), None),
                       "max": max((s["rss_mb"][k] for s in samples if s["rss_mb"].get(k)), default=None),
                       "last": next((s["rss_mb"][k] for s in reversed(samples) if s["rss_mb"].get(k)), None)}
                   for k in procs},
        "samples": samples,
    }
    if summ:
        sitl = summ["sitl"]
        nodes = sitl["radio"]["nodes"]
        lost = sum(n["lost_burst"] + n["lost_independent"] for n in nodes.values())
        delivered = sum(n["delivered"] for n in nodes.values())
        report.update({
            "sim_speed": sitl["sim_speed"],
            "radio_loss_measured": lost / max(1, lost + delivered),
            "checkpoints": summ["checkpoints"],
            "formation_after_convergence": formation_bounds(out, slots, 120.0) if summ["duration"] > 130 else None,
            "hub_frames_dropped": sitl["radio"]["frames_dropped"], "hub_peers_refused": sitl["radio"]["peers_refused"],
            "bridge_fc_drops": {i: v["drops"] for i, v in sitl["vehicles"].items()},
            "bridge_fc_signing": {i: v["signing"] for i, v in sitl["vehicles"].items()},
            "failsafe_ticks": {i: v["failsafe_ticks"] for i, v in sitl["vehicles"].items()},
            "events": {i: v["events"] for i, v in sitl["vehicles"].items()},
        })
    logs = {i: (out / f"companion-{i}.log").read_text(errors="replace") for i in (1, 2, 3)
            if (out / f"companion-{i}.log").exists()}
    report["companion_tracebacks"] = {i: t.count("Traceback") for i, t in logs.items()}
    report["companion_last_health"] = {i: next((ln.split("links ", 1)[-1] for ln in reversed(t.splitlines())
                                                if "stopping after" in ln), None) for i, t in logs.items()}
    print(json.dumps({k: v for k, v in report.items() if k != "samples"}, indent=2, default=str))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2, default=str))
    if up.returncode != 0:
        print(stderr[-3000:], file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
