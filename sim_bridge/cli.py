"""``sim-bridge``: batch simulation, figures, and (see sub-commands) the SITL bridge.

Exit status: 0 on success, 2 for a bad flag, scenario or value (the message names it),
1 for a run that failed at run time (one line each: flightcore/errors.py); an internal
error exits 1 with its traceback. ``preview`` also exits 1 for a change whose prediction
is unsafe (sim_bridge/preview.py).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import NoReturn

from flightcore.errors import RunError, UsageError
from mavio import argtypes
from mavio.cli import Parser, leave, run_command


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


class _ChunkClock:
    """``simulate``'s progress callback: the wall time at the end of every chunk, so the
    rate can leave out the first chunk, which also loads the compiled kernels (or compiles
    them: seconds on a fresh clone) and would otherwise dominate a short run's rate."""

    def __init__(self, show=None):
        self.show = show
        self.t0 = time.perf_counter()
        self.marks: list[tuple[float, float]] = []  # (simulated s, wall s since start)

    def __call__(self, t, total):
        self.marks.append((t, time.perf_counter() - self.t0))
        if self.show is not None:
            self.show(t, total)

    def rate_text(self, vehicle_steps: int) -> str:
        """The rate over the chunks after the first, and the first chunk's extra wall time."""
        if len(self.marks) < 2:
            return "one chunk, which includes loading or compiling the kernels: no rate measured"
        (t1, w1), (tn, wn) = self.marks[0], self.marks[-1]
        if not (tn > t1 and wn > w1):
            return "no rate measured"
        rate = vehicle_steps * (tn - t1) / tn / (wn - w1)
        extra = max(0.0, w1 - vehicle_steps * t1 / tn / rate)
        return (f"{rate / 1e6:.1f} M vehicle-steps/s after the first chunk; "
                f"{extra:.2f} s loading or compiling the kernels")


def cmd_batch(args) -> int:
    from flightcore import scenario as scen

    from . import batch, output, verdict
    from .sweep_io import SWEEP_FILE

    if (Path(args.out) / SWEEP_FILE).is_file():  # sim-bridge plot would draw the sweep, never this run
        raise UsageError(f"--out {args.out} holds a sweep ({SWEEP_FILE}): `sim-bridge plot {args.out}` would draw "
                         "the sweep, not this run; give the run a directory of its own")
    overrides = list(args.set or [])
    keys = [item.split("=", 1)[0].strip() for item in overrides if "=" in item]  # (the others: load names them)
    for k, key in enumerate(keys):  # (a later --set of it or of its table replaces it: not flown, unsaid)
        later = next((o for o in keys[k + 1:] if key == o or key.startswith(o + ".")), None)
        if later is not None:
            raise UsageError(f"--set {key} is replaced by a later --set {later}; give each key once")
    set_keys = scen.own_keys("", overrides).set_keys
    for flag, value, key in (("--duration", args.duration, "duration"), ("--seed", args.seed, "sim.seed")):
        if value is not None and key in set_keys:  # (the flag would win: the --set not flown, unsaid)
            raise UsageError(f"{flag} {value} and --set {key} both set {key}; give one of them")
    if args.duration is not None:
        overrides.append(f"duration={args.duration!r}")
    if args.seed is not None:
        overrides.append(f"sim.seed={args.seed}")
    output.refuse_non_files(Path(args.out), output.RUN_FILES)  # (a directory named summary.json: before any work)
    sc = scen.load_checked(args.scenario, overrides)  # refuses the keys given that it cannot honour
    sc.check_one_run("sim-bridge batch")
    mission = sc.resolve()
    batch.check_run(mission)  # refuses what the engine cannot run (tables, record, radio), before any work
    check = verdict.simulated_check(mission)  # warns, never refuses (sim_bridge/verdict.py)
    if check.warning:
        print(f"sim-bridge batch: warning: {check.warning}", file=sys.stderr)
    chunks = _ChunkClock(_progress_printer(sys.stderr))
    result = batch.simulate(mission, progress=chunks)
    extra = {"link": result.radio_summary(),
             "faults": [{"vehicle": f.vehicle, "t": f.t, "kind": f.kind, "until": f.until} for f in sc.faults],
             "simulated_check": check.as_dict()}
    summ = output.write_run(Path(args.out), result, extra)
    if not summ["finite"]:
        raise RunError("the simulation diverged (non-finite states)")
    print(f"{sc.name}: {mission.n} vehicles, {summ['duration']:.1f} s simulated in "
          f"{result.wall_s:.2f} s ({chunks.rate_text(result.vehicle_steps)})")
    print(f"  topology: {mission.stability.reason}")
    print(f"  {check.text} [{check.wall_s:.2f} s" + (f"; {check.load_s:.2f} s loading the kernels first]"
                                                   if check.load_s else "]"))
    lk = summ["link"]
    if lk["link"] == "radio":
        print(f"  radio: {lk['channel_access']:.1%} of frames got on the air, {lk['delivered_fraction']:.1%} of "
              f"those reached their receivers in range")
    else:
        print("  link: ideal (every vehicle knows the others' states at every control period)")
    for c in sorted(summ["checkpoints"], key=lambda c: c["t"]):
        print(f"  t={c['t']:7.2f} s  CM=({c['cm'][0]:.3f}, {c['cm'][1]:.3f}) m  CM error {c['cm_error_m']:.4f} m  "
              f"distance error {c['distance_error_m']:.4f} m")
    print(f"  wrote {args.out}/trajectory.csv, inputs.csv, summary.json")
    return 0


def cmd_plot(args) -> int:
    from . import plotting

    if (Path(args.dir) / "sweep.json").is_file():  # a sweep directory: metrics against swept keys
        from .sweep_plot import plot_sweep

        paths = plot_sweep(Path(args.dir), Path(args.out) if args.out else None, by=getattr(args, "by", None))
    elif getattr(args, "by", None) is not None:  # (--by "" too: a run has no swept key)
        raise UsageError(f"--by needs a sweep directory (sweep.json); {args.dir} is a run")
    else:
        paths = plotting.plot_run(Path(args.dir), Path(args.out) if args.out else None)
    for p in paths:
        print(p)
    return 0


# Sub-commands that need neither the SITL bridge nor pymavlink: main() leaves serve and
# launcher out of the parser for them (their imports cost ~0.3 s of a batch run's start).
LIGHT_COMMANDS = ("batch", "plot", "preview", "scenarios", "sweep")


def build_parser(light: bool = False) -> argparse.ArgumentParser:
    ap = Parser(prog="sim-bridge", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True, parser_class=Parser)

    b = sub.add_parser("batch", help="run a scenario in-process and write trajectory.csv, inputs.csv, summary.json")
    b.add_argument("--scenario", required=True, type=argtypes.scenario_ref,
                   help="built-in name (paper-cyclic, paper-chain, ...) or a .toml file")
    b.add_argument("--out", required=True, type=argtypes.output_dir, help="output directory")
    b.add_argument("--duration", type=float, help="simulated seconds (overrides the scenario)")
    b.add_argument("--seed", type=argtypes.seed_number, help="random seed for noise and gusts")
    b.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scenario key, e.g. formation.radius=2 (repeatable)")
    b.set_defaults(func=cmd_batch)

    p = sub.add_parser("plot", help="write the paper's Figs. 4-12 as PNGs from a run directory "
                                    "(or each metric against each swept key from a sweep directory)")
    p.add_argument("dir", help="run directory written by batch or up, or a sweep directory (sweep.json)")
    p.add_argument("--out", type=argtypes.output_dir, help="directory for the PNGs (default: the run directory)")
    p.add_argument("--by", metavar="KEY", help="sweep directory: one curve per value of this swept key, "
                                               "and a table (table_by_KEY.md)")
    p.set_defaults(func=cmd_plot)

    from . import sweep_cli

    w = sub.add_parser("sweep", help="run a grid of scenario keys x seeds (Dask) and write runs.csv, sweep.json")
    sweep_cli.add_sweep_arguments(w)
    w.set_defaults(func=sweep_cli.cmd_sweep)

    from . import preview

    v = sub.add_parser("preview", help="the console's preview of a change from a tlog's last fleet states: "
                                       "min separation, peak tilt, settling, fence (exit 1: unsafe)")
    preview.add_preview_arguments(v)
    v.set_defaults(func=preview.cmd_preview)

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
        print(f"{name:16s} {scen.builtin(name).description}")  # (not a file of that name here)
    return 0


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(light=bool(argv) and argv[0] in LIGHT_COMMANDS).parse_args(argv)
    return run_command(f"sim-bridge {args.command}", args.func, args)


# Sub-commands whose process ends without the interpreter's teardown (mavio.cli.leave):
# they close their files and links themselves; up stops its children and deletes its
# namespaces before it returns (its exit handlers are for a return that never comes).
LEAVE_COMMANDS = ("batch", "serve", "up")


def entry() -> NoReturn:
    """The ``sim-bridge`` program (and ``python -m sim_bridge.cli``): :func:`main`; ``batch``,
    ``serve`` and ``up`` then leave at once (:func:`mavio.cli.leave`), the others the normal
    way (an exception leaves the normal way too: ``up``'s exit handlers stop what it started)."""
    argv = sys.argv[1:]
    status = main(argv)
    if argv and argv[0] in LEAVE_COMMANDS:
        leave(status)
    sys.exit(status)


if __name__ == "__main__":  # pragma: no cover
    entry()
