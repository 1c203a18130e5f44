"""``sim-bridge``: batch simulation, figures, and (see sub-commands) the SITL bridge.

Exit status: 0 on success, 2 for a bad flag, scenario or value (the message names it),
1 for a run that failed at run time.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse already exits 2; keep its format
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def _progress_printer(stream):
    if not stream.isatty():
        return None
    width = 30

    def show(t, total):
        frac = min(1.0, t / total) if total > 0 else 1.0
        bar = "#" * int(frac * width)
        stream.write(f"\r  [{bar:<{width}}] {t:7.1f}/{total:.1f} s simulated")
        if frac >= 1.0:
            stream.write("\n")
        stream.flush()

    return show


def cmd_batch(args) -> int:
    from flightcore import scenario as scen
    from flightcore.errors import FormationError

    from . import batch, output

    overrides = list(args.set or [])
    if args.duration is not None:
        overrides.append(f"duration={args.duration!r}")
    if args.seed is not None:
        overrides.append(f"sim.seed={args.seed}")
    try:
        sc = scen.load(args.scenario, overrides)
        mission = sc.resolve()
    except FormationError as exc:
        print(f"sim-bridge batch: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    result = batch.simulate(mission, progress=_progress_printer(sys.stderr))
    summ = output.write_run(Path(args.out), result)
    if not summ["finite"]:
        print("sim-bridge batch: the simulation diverged (non-finite states)", file=sys.stderr)
        return 1
    print(f"{sc.name}: {mission.n} vehicles, {summ['duration']:.1f} s simulated in "
          f"{result.wall_s:.2f} s ({summ['vehicle_steps_per_s'] / 1e6:.1f} M vehicle-steps/s)")
    print(f"  topology: {mission.stability.reason}")
    for c in summ["checkpoints"]:
        print(f"  t={c['t']:7.2f} s  CM=({c['cm'][0]:.3f}, {c['cm'][1]:.3f}) m  CM error {c['cm_error_m']:.4f} m  "
              f"distance error {c['distance_error_m']:.4f} m")
    print(f"  wrote {args.out}/trajectory.csv, inputs.csv, summary.json")
    return 0


def cmd_plot(args) -> int:
    from . import plotting

    if (Path(args.dir) / "sweep.json").is_file():
        return cmd_plot_sweep(args)
    try:
        paths = plotting.plot_run(Path(args.dir), Path(args.out) if args.out else None)
    except plotting.RunDirError as exc:
        print(f"sim-bridge plot: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    for p in paths:
        print(p)
    return 0


# Sub-commands that need neither the SITL bridge nor pymavlink: main() leaves serve and
# launcher out of the parser for them (their imports cost ~0.3 s of a batch run's start).
LIGHT_COMMANDS = ("batch", "plot", "scenarios", "sweep")


# ------------------------------------------------------------------ sweeps (docs/sweeps.md)

def cmd_sweep(args) -> int:
    import os
    import time

    from . import sweep, sweep_exec, sweep_io

    t0 = time.perf_counter()
    try:
        if args.workers is not None and args.workers < 0:
            raise sweep.SpecError(f"--workers {args.workers} must be 0 (in this process) or more")
        if args.workers is not None and args.scheduler:
            raise sweep.SpecError("--workers and --scheduler exclude each other")
        for flag, v in (("--timeout", args.timeout), ("--connect-timeout", args.connect_timeout)):
            if not v > 0:
                raise sweep.SpecError(f"{flag} {v:g} must be a positive number of seconds")
        spec = sweep.load_spec(args.spec)
        # tasks per worker: the local count, or a guess for a cluster of unknown size
        plan = sweep.plan(spec, workers=16 if args.scheduler else (args.workers or os.cpu_count() or 1))
    except sweep.SpecError as exc:
        print(f"sim-bridge sweep: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print(f"sweep: {len(plan.rows)} runs ({len(plan.points)} grid points x {len(spec.seeds)} seeds) "
          f"in {len(plan.groups)} group(s), {len(plan.tasks)} task(s); every point checked in "
          f"{plan.validate_s:.2f} s", file=sys.stderr, flush=True)
    try:
        metrics, info = sweep_exec.execute(plan, workers=args.workers, scheduler=args.scheduler,
                                           timeout_s=args.timeout, connect_timeout_s=args.connect_timeout)
    except sweep_exec.SweepRunError as exc:
        print(f"sim-bridge sweep: error: {exc}", file=sys.stderr)
        return 1
    info["timing"]["total_s"] = time.perf_counter() - t0
    sweep_io.write_sweep(Path(args.out), plan, metrics, info, str(args.spec))
    bad = sum(1 for m in metrics if not m.get("finite", True))
    t = info["timing"]
    print(f"{len(metrics)} runs in {t['run_s']:.1f} s ({info['executor']['kind']}); "
          f"wrote {args.out}/runs.csv, sweep.json" + (f"; {bad} run(s) diverged" if bad else ""))
    return 0


def cmd_plot_sweep(args) -> int:
    from . import plotting, sweep_plot

    try:
        paths = sweep_plot.plot_sweep(Path(args.dir), Path(args.out) if args.out else None)
    except plotting.RunDirError as exc:
        print(f"sim-bridge plot: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    for p in paths:
        print(p)
    return 0


def add_sweep_arguments(w) -> None:
    w.add_argument("spec", help="sweep spec (TOML: scenario, seeds, [set], [grid]; docs/sweeps.md)")
    w.add_argument("--out", required=True, help="output directory for runs.csv and sweep.json")
    w.add_argument("--workers", type=int, help="local Dask worker processes (default: the CPU count); "
                                               "0 runs everything in this process without Dask")
    w.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="run on an existing Dask cluster")
    w.add_argument("--timeout", type=float, default=24 * 3600.0, help="seconds the whole sweep may take")
    w.add_argument("--connect-timeout", type=float, default=10.0,
                   help="seconds to reach the scheduler (or start the local cluster)")


def build_parser(light: bool = False) -> argparse.ArgumentParser:
    ap = _Parser(prog="sim-bridge", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)

    b = sub.add_parser("batch", help="run a scenario in-process and write trajectory.csv, inputs.csv, summary.json")
    b.add_argument("--scenario", required=True, help="built-in name (paper-cyclic, paper-chain, ...) or a .toml file")
    b.add_argument("--out", required=True, help="output directory")
    b.add_argument("--duration", type=float, help="simulated seconds (overrides the scenario)")
    b.add_argument("--seed", type=int, help="random seed for noise and gusts")
    b.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scenario key, e.g. formation.radius=2 (repeatable)")
    b.set_defaults(func=cmd_batch)

    p = sub.add_parser("plot", help="write the paper's Figs. 4-12 as PNGs from a run directory "
                                    "(or each metric against each swept key from a sweep directory)")
    p.add_argument("dir", help="run directory written by batch or up, or a sweep directory (sweep.json)")
    p.add_argument("--out", help="directory for the PNGs (default: the run directory)")
    p.set_defaults(func=cmd_plot)

    w = sub.add_parser("sweep", help="run a grid of scenario keys x seeds (Dask) and write runs.csv, sweep.json")
    add_sweep_arguments(w)
    w.set_defaults(func=cmd_sweep)

    sc = sub.add_parser("scenarios", help="list the built-in scenarios")
    sc.set_defaults(func=cmd_scenarios)

    if light:
        return ap
    from . import launcher, serve

    s = sub.add_parser("serve", help="play every vehicle's flight controller for companion processes "
                                     "(lockstep or real time), hosting the radio")
    serve.add_serve_arguments(s)
    s.set_defaults(func=serve.cmd_serve)

    r = sub.add_parser("radio", help="stand-alone radio hub on the wall clock (bench / separate hosts)")
    serve.add_radio_arguments(r)
    r.set_defaults(func=serve.cmd_radio)

    u = sub.add_parser("up", help="start the bridge and N companion processes; stop them all together")
    launcher.add_up_arguments(u)
    u.set_defaults(func=launcher.cmd_up)
    return ap


def cmd_scenarios(args) -> int:
    from flightcore import scenario as scen

    for name in scen.builtin_names():
        print(f"{name:16s} {scen.load(name).description}")
    return 0


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(light=bool(argv) and argv[0] in LIGHT_COMMANDS).parse_args(argv)
    return args.func(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
