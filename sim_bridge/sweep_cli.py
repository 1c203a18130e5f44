"""``sim-bridge sweep`` and ``sim-bridge plot`` of a sweep directory (docs/sweeps.md).

Exit status: 0 on success, 2 for a bad spec or flag (the message names the key:
``SpecError``), 1 when the sweep could not run (scheduler unreachable, a run failed,
timeout: ``SweepRunError``); :func:`mavio.cli.run_command` maps them.
"""

from __future__ import annotations

import math
import os
import sys
import time
from pathlib import Path


def cmd_sweep(args) -> int:
    from . import sweep, sweep_exec, sweep_io

    t0 = time.perf_counter()
    if (Path(args.out) / "summary.json").is_file():  # a run's directory: plot would draw the sweep, not the run
        raise sweep.SpecError(f"--out {args.out} holds a run (summary.json): its figures would no longer be drawn "
                              f"by `sim-bridge plot {args.out}`, which would draw the sweep; give the sweep a "
                              "directory of its own")
    if args.workers is not None and args.workers < 0:
        raise sweep.SpecError(f"--workers {args.workers} must be 0 (in this process) or more")
    if args.workers is not None and args.scheduler is not None:
        raise sweep.SpecError("--workers and --scheduler exclude each other")
    if args.scheduler is not None:  # ("" too: no address, not no --scheduler)
        _check_scheduler(args.scheduler, sweep.SpecError)
    for flag, v in (("--timeout", args.timeout), ("--connect-timeout", args.connect_timeout)):
        if not (v > 0 and math.isfinite(v)):  # (Dask refuses an infinite timeout once the sweep is under way)
            raise sweep.SpecError(f"{flag} {v:g} must be a positive finite number of seconds")
    from .output import refuse_non_files

    refuse_non_files(Path(args.out), (sweep_io.RUNS_FILE, sweep_io.SWEEP_FILE))  # (before the work: nothing lost)
    spec = sweep.load_spec(args.spec)
    # tasks per worker: the local count, or a guess for a cluster of unknown size
    plan = sweep.plan(spec, workers=16 if args.scheduler else (args.workers or os.cpu_count() or 1))
    print(f"sweep: {len(plan.rows)} runs ({len(plan.points)} grid points x {len(spec.seeds)} seeds) "
          f"in {len(plan.groups)} group(s), {len(plan.tasks)} task(s); every point checked in "
          f"{plan.validate_s:.2f} s", file=sys.stderr, flush=True)
    import signal
    import threading

    def stop(signum, _frame):
        raise sweep_exec.SweepStopped(signum)

    main_thread = threading.current_thread() is threading.main_thread()  # (signals: the main thread's)
    old_term = signal.signal(signal.SIGTERM, stop) if main_thread else None  # (SIGINT: KeyboardInterrupt)
    try:
        metrics, info = sweep_exec.execute(plan, workers=args.workers, scheduler=args.scheduler,
                                           timeout_s=args.timeout, connect_timeout_s=args.connect_timeout)
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, old_term)
    info["timing"]["total_s"] = time.perf_counter() - t0
    stopped = info.get("stopped")
    if stopped is not None and not stopped["runs_done"]:
        print(f"sweep: stopped by {stopped['signal']} before any run finished; nothing written",
              file=sys.stderr, flush=True)
        return 128 + signal.Signals[stopped["signal"]].value
    sweep_io.write_sweep(Path(args.out), plan, metrics, info, str(args.spec))
    done = [m for m in metrics if m is not None]
    bad = sum(1 for m in done if not m.get("finite", True))
    t = info["timing"]
    if stopped is not None:
        print(f"sweep: stopped by {stopped['signal']} after {len(done)} of {len(metrics)} runs; wrote "
              f"{args.out}/runs.csv (the finished runs), sweep.json (complete: false)"
              + (f"; {bad} run(s) diverged" if bad else ""), file=sys.stderr, flush=True)
        return 128 + signal.Signals[stopped["signal"]].value
    print(f"{len(metrics)} runs in {t['run_s']:.1f} s ({info['executor']['kind']}); "
          f"wrote {args.out}/runs.csv, sweep.json" + (f"; {bad} run(s) diverged" if bad else ""))
    return 0


def _check_scheduler(address: str, error) -> None:
    """``error`` naming ``--scheduler`` unless ``address`` is a Dask address with a host and
    a port (``tcp://HOST:PORT``, or another of Dask's protocols)."""
    from distributed.comm.addressing import parse_address, parse_host_port

    try:
        protocol, loc = parse_address(address)
        if protocol in ("tcp", "tls"):
            _, port = parse_host_port(loc)
            if not 0 < int(port) < 65536:
                raise ValueError(f"port {port} is out of range")
    except (ValueError, TypeError) as exc:
        raise error(f"--scheduler {address!r} is not a Dask scheduler address such as "
                    f"tcp://127.0.0.1:8786 ({exc})") from None


def add_sweep_arguments(w) -> None:
    from mavio.argtypes import output_dir

    w.add_argument("spec", help="sweep spec (TOML: scenario, seeds, [set], [grid]; docs/sweeps.md)")
    w.add_argument("--out", required=True, type=output_dir, help="output directory for runs.csv and sweep.json")
    w.add_argument("--workers", type=int, help="local Dask worker processes (default: the CPU count); "
                                               "0 runs everything in this process without Dask")
    w.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="run on an existing Dask cluster")
    w.add_argument("--timeout", type=float, default=24 * 3600.0, help="seconds the whole sweep may take")
    w.add_argument("--connect-timeout", type=float, default=10.0,
                   help="seconds to reach the scheduler (or start the local cluster)")
