"""The stability verdict against the flight, over random digraphs (issue 17).

Run: ``.venv/bin/python benchmarks/bench_verdict.py [--cases 300] [--seed 17] [--jobs 2]``
(about 10 min for 300 cases on 2 cores). Prints the Markdown tables that
docs/reproduction.md ("The stability verdict") quotes; ``--json FILE`` keeps every case.
``--timing`` measures only the wall time of the simulated check for 3 and 20 vehicles.
Not a test: nothing here asserts.

Each case is a ring (vehicle i hears i + 1, the last hears vehicle 1) plus 0-3 random
directed chords on 4-10 vehicles, a consensus gain of 0.5, 1, 1.5 or 2, normalised or not
(every draw uniform), flown as the issue's n = 7 case was: base ``paper-cyclic`` (its three
initial positions, the others on its grid), ``formation.shape = "polygon"``, radius 1.5 m,
CM reference (0, 0), 600 s, ``topology.force = true`` so that refused topologies fly too,
and ``safety.min_separation = 0``: the law without the collision avoidance, as the n = 7
case and the tables of docs/reproduction.md were measured (the avoidance came later and is
on by default; :func:`last_saturated_s` mirrors the law without its term). For each case:

* the **linear verdict** (``mission.stability``): accepted or refused, and its linear-zone
  estimate 4 / |Re|; it *promises* settling within the run when accepted with an estimate
  of at most the duration;
* the **simulated check** (:func:`sim_bridge.verdict.simulated_check`, what batch, ``up``
  and the console run before a flight): settled within the run or not;
* the **flight**: :func:`sim_bridge.batch.simulate` of the scenario as ``sim-bridge batch``
  flies it (ideal link, RK4 at 1 kHz, 20 Hz samples) and, with ``--radio`` (default on), as
  ``sim-bridge up`` flies it (``sim.link = "radio"``: the companions' 10 Hz broadcasts over
  the emulated 802.15.4 channel, dead reckoning between them); settled by the same rule
  (:func:`sim_bridge.verdict.settling`: distance and CM errors below 0.05 m to the end).

Diagnostic for the disagreements: the last time any of the law's saturations is active in
the flight (a mirror of :func:`flightcore.law.separated_saturations`' four arguments and the
level of eq (58), computed from the recorded states; ideal link, paper model only).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from flightcore import law, scenario  # noqa: E402
from sim_bridge import batch, verdict  # noqa: E402

GAINS = (0.5, 1.0, 1.5, 2.0)
DURATION_S = 600.0
LONG_S = 3000.0  # window of the follow-up check on accepted cases that do not settle in the run


def draw_cases(count: int, seed: int) -> list[dict]:
    """``count`` distinct cases (a repeated draw is drawn again; a ring without chords is the
    same graph normalised or not, since every in-degree is 1, and is kept once)."""
    rng = np.random.default_rng(seed)
    cases, seen = [], set()
    while len(cases) < count:
        n = int(rng.integers(4, 11))
        ring = [(i, i % n + 1) for i in range(1, n + 1)]
        others = [(i, j) for i in range(1, n + 1) for j in range(1, n + 1) if i != j and (i, j) not in ring]
        chords = int(rng.integers(0, 4))
        pick = rng.choice(len(others), chords, replace=False) if chords else []
        gain, norm = float(rng.choice(GAINS)), bool(rng.random() < 0.5)
        chosen = tuple(others[c] for c in sorted(pick))
        key = (n, gain, norm and bool(chosen), chosen)
        if key in seen:
            continue
        seen.add(key)
        edges = ring + list(chosen)
        cases.append({"case": len(cases), "n": n, "gain": gain, "normalise": norm,
                      "chords": [list(c) for c in chosen], "edges": [list(e) for e in edges]})
    return cases


def overrides(case: dict, duration: float) -> list[str]:
    return [f"vehicles.count={case['n']}", "formation.shape=polygon", "formation.radius=1.5",
            "topology.kind=custom", f"topology.edges={json.dumps(case['edges'])}",
            f"law.consensus_gain={case['gain']!r}",
            f"law.normalise_consensus={'true' if case['normalise'] else 'false'}",
            "reference.waypoints=[{t=0.0,x=0.0,y=0.0}]", f"duration={duration!r}", "topology.force=true",
            "safety.min_separation=0"]


def last_saturated_s(m, t: np.ndarray, states: np.ndarray) -> float:
    """Last sample time at which any saturation of the law is active (nan: never).

    Mirrors flightcore.law.vehicle_law on the ideal link, paper model (g = 1): the four
    arguments of each axis' separated saturations against their levels, and eq (58)'s."""
    p = m.law.packed()
    lap = m.graph.laplacian(m.law.consensus_gain, m.law.normalise_consensus)
    e = states[..., 0:2] - m.slots[None, :, :2]
    err = np.einsum("ij,sjd->sid", lap, e)  # sum_j w_ij ((p_i - p_i*) - (p_j - p_j*))
    k = np.searchsorted(m.ref_t, t, side="right") - 1
    cm_err = np.stack([m.ref_x[k], m.ref_y[k]], axis=-1) - states[..., 0:2].mean(axis=1)
    u1 = m.lead_scale * p[law.K_CM] * np.clip(cm_err, -p[law.CM_SAT], p[law.CM_SAT])
    sat = np.abs(cm_err).max(axis=1) > p[law.CM_SAT]
    for axis in ("lon", "lat"):
        if axis == "lon":
            rate, ang, vel = states[..., 10], states[..., 4], -states[..., 6]
            pos = -(err[..., 0] - np.where(np.arange(m.n) == m.leader, u1[:, None, 0], 0.0))
            lv = p[law.LON0:law.LON0 + 4]
        else:
            rate, ang, vel = states[..., 9], states[..., 3], states[..., 7]
            pos = err[..., 1] - np.where(np.arange(m.n) == m.leader, u1[:, None, 1], 0.0)
            lv = p[law.LAT0:law.LAT0 + 4]
        for arg, level in ((rate, lv[3]), (rate + ang, lv[2]), (rate + 2 * ang + vel, lv[1]),
                           (rate + 3 * ang + 3 * vel + pos, lv[0])):
            sat |= (np.abs(arg) > level).any(axis=1)
    idx = np.nonzero(sat)[0]
    return float(t[idx[-1]]) if idx.size else math.nan


def _f(x):
    return float(x) if x is not None and math.isfinite(x) else None


def run_case(case: dict, duration: float = DURATION_S, radio: bool = True) -> dict:
    with np.errstate(all="ignore"):
        m = scenario.load("paper-cyclic", overrides(case, duration)).resolve()
        rep = m.stability
        c = verdict.simulated_check(m)
        fl = batch.simulate(m)
        st = verdict.settling(m, fl.t, fl.states[:, 0])
        out = dict(case)
        out.update({
            "slowest_real_part": rep.max_real_part, "accepted": rep.stable, "marginal": rep.marginal,
            "linear_s": _f(rep.settling_time_s) if rep.stable else None,
            "check_settled": c.settled, "check_s": _f(c.settling_s), "check_wall_s": c.wall_s,
            "check_d_end": _f(c.distance_error_end_m), "check_cm_end": _f(c.cm_error_end_m),
            "flight_settled": st.settled, "flight_s": _f(st.settling_s),
            "flight_d_end": _f(st.distance_error_m[-1]), "flight_cm_end": _f(st.cm_error_m[-1]),
            "flight_finite": bool(np.all(np.isfinite(fl.states))),
            "flight_last_saturated_s": _f(last_saturated_s(m, fl.t, fl.states[:, 0])),
        })
        if rep.stable and not c.settled:  # a slow transient, or an oscillation that never ends?
            ml = scenario.load("paper-cyclic", overrides(case, LONG_S)).resolve()
            lc = verdict.check_mission(ml, LONG_S)
            lr = batch.simulate(lc)
            ls = verdict.settling(lc, lr.t, lr.states[:, 0])
            tail = ls.distance_error_m[lr.t >= LONG_S - 1000.0]
            out.update({"long_settled_at_s": _f(ls.settled_at_s), "long_tail_d_min": _f(float(tail.min())),
                        "long_tail_d_max": _f(float(tail.max())),
                        "long_last_saturated_s": _f(last_saturated_s(ml, lr.t, lr.states[:, 0]))})
        if radio:
            mr = scenario.load("paper-cyclic", overrides(case, duration) + ["sim.link=radio"]).resolve()
            fr = batch.simulate(mr)
            sr = verdict.settling(mr, fr.t, fr.states[:, 0])
            out.update({"radio_settled": sr.settled, "radio_s": _f(sr.settling_s),
                        "radio_d_end": _f(sr.distance_error_m[-1])})
    return out


# ------------------------------------------------------------------ report

def _pct(a: int, b: int) -> str:
    return f"{a}/{b} ({100.0 * a / b:.0f}%)" if b else "0/0"


def promise(r: dict, duration: float) -> bool:
    """The linear verdict promises settling within the run: accepted, estimate <= duration."""
    return bool(r["accepted"] and r["linear_s"] is not None and r["linear_s"] <= duration)


def report(rows: list[dict], duration: float, radio: bool) -> str:
    n = len(rows)
    acc = [r for r in rows if r["accepted"]]
    lines = [f"{n} random digraphs (ring + 0-3 chords, 4-10 vehicles, gains {', '.join(map(str, GAINS))}, "
             f"normalised or not), polygon r = 1.5 m, CM reference (0, 0), {duration:g} s:", ""]
    lines += ["| | cases | flight settles within the run |" + (" radio flight settles |" if radio else ""),
              "|---|---:|---:|" + ("---:|" if radio else "")]

    def row(label, sel):
        s = f"| {label} | {len(sel)} | {_pct(sum(r['flight_settled'] for r in sel), len(sel))} |"
        if radio:
            s += f" {_pct(sum(r['radio_settled'] for r in sel), len(sel))} |"
        return s

    lines.append(row("linear verdict accepts, estimate <= run", [r for r in rows if promise(r, duration)]))
    lines.append(row("linear verdict accepts, estimate > run", [r for r in acc if not promise(r, duration)]))
    lines.append(row("linear verdict refuses as unstable (flown forced)",
                     [r for r in rows if not r["accepted"] and not r["marginal"]]))
    lines.append(row("linear verdict refuses as marginal, \\|Re\\| <= 0.001 (flown forced)",
                     [r for r in rows if r["marginal"]]))
    lines.append(row("simulated check settles", [r for r in rows if r["check_settled"]]))
    lines.append(row("simulated check does not settle", [r for r in rows if not r["check_settled"]]))
    lines += ["", "Agreement with the flight (settles within the run or not):", "",
              "| predictor | agrees with the flight |" + (" with the radio flight |" if radio else ""),
              "|---|---:|" + ("---:|" if radio else "")]
    preds = [("linear verdict: accepted", lambda r: r["accepted"]),
             ("linear verdict: accepted, estimate <= run", lambda r: promise(r, duration)),
             ("simulated check", lambda r: r["check_settled"])]
    for name, f in preds:
        s = f"| {name} | {_pct(sum(f(r) == r['flight_settled'] for r in rows), n)} |"
        if radio:
            s += f" {_pct(sum(f(r) == r['radio_settled'] for r in rows), n)} |"
        lines.append(s)
    if radio:
        same = sum(r["flight_settled"] == r["radio_settled"] for r in rows)
        lines.append(f"| (flight, ideal link) | - | {_pct(same, n)} |")
    both = [r for r in rows if r["accepted"] and r["check_s"] is not None]
    ratio = [r["check_s"] / r["linear_s"] for r in both]
    fl = [r for r in rows if r["accepted"] and r["flight_s"] is not None]
    fratio = [r["flight_s"] / r["linear_s"] for r in fl]
    cf = [abs(r["check_s"] - r["flight_s"]) for r in rows if r["check_s"] is not None and r["flight_s"] is not None]
    lines += [""]
    for label, v in (("simulated / linear settling", ratio), ("flight / linear settling", fratio)):
        if v:
            q = np.percentile(v, [10, 50, 90])
            lines.append(f"- {label} ({len(v)} accepted cases that settle): median {q[1]:.2f}, 10-90% "
                         f"{q[0]:.2f}-{q[2]:.2f}, range {min(v):.2f}-{max(v):.2f}")
    if cf:
        lines.append(f"- |simulated - flight| settling ({len(cf)} cases where both settle): median "
                     f"{statistics.median(cf):.2f} s, max {max(cf):.2f} s")
    walls = [r["check_wall_s"] for r in rows]
    lines.append(f"- check wall time per case: median {statistics.median(walls):.3f} s, max {max(walls):.3f} s")
    lines += ["", "Cases where the verdict and the flight disagree (the accepted linear promise, or the simulated "
                  "check, against the ideal-link flight" + (" or the radio flight" if radio else "") + "):", "",
              "| case | n | gain | norm | chords | Re 1/s | linear s | check s | flight s | radio s | "
              f"flight d_end m | last saturated s | in {LONG_S:g} s: settles at / d swings over the last 1000 s |",
              "|---:|---:|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---|"]

    def s(x, fmt="{:.1f}"):
        return "-" if x is None else fmt.format(x)

    for r in rows:
        bad_lin = promise(r, duration) != r["flight_settled"] or (radio and promise(r, duration) != r["radio_settled"])
        bad_chk = r["check_settled"] != r["flight_settled"] or (radio and r["check_settled"] != r["radio_settled"])
        if not (bad_lin and r["accepted"]) and not bad_chk:
            continue
        lines.append(f"| {r['case']} | {r['n']} | {r['gain']:g} | {'y' if r['normalise'] else 'n'} | "
                     f"{' '.join(f'{a}>{b}' for a, b in r['chords']) or '-'} | {r['slowest_real_part']:.3g} | "
                     f"{s(r['linear_s'], '{:.0f}')} | {s(r['check_s'])} | {s(r['flight_s'])} | "
                     f"{s(r.get('radio_s'))} | {s(r['flight_d_end'], '{:.3f}')} | "
                     f"{s(r['flight_last_saturated_s'])} | {_long(r)} |")
    return "\n".join(lines)


def _long(r: dict) -> str:
    if "long_settled_at_s" not in r:
        return "-"
    if r["long_settled_at_s"] is not None:
        return f"settles at {r['long_settled_at_s']:.0f} s (saturated to {r['long_last_saturated_s']:.0f} s)"
    return f"never: {r['long_tail_d_min']:.2f}-{r['long_tail_d_max']:.2f} m, saturated to the end"


def timing(repeats: int = 7) -> str:
    """Median wall time of the simulated check (kernels loaded) for 3 and 20 vehicles."""
    sets = {3: [], 20: ["vehicles.count=20", "formation.shape=polygon", "formation.radius=3",
                        "topology.kind=complete", "law.normalise_consensus=true"]}
    out = ["| vehicles | scenario | window | check wall s, median (min-max) | kernel load s (first check) |",
           "|---:|---|---:|---:|---:|"]
    for n, ov in sets.items():
        for dur in (120.0, 600.0):
            m = scenario.load("paper-cyclic", ov + [f"duration={dur}"]).resolve()
            load = verdict.simulated_check(m).load_s
            w = [verdict.simulated_check(m).wall_s for _ in range(repeats)]
            name = "paper-cyclic" + ("" if n == 3 else ", polygon r = 3 m, complete, normalised")
            out.append(f"| {n} | {name} | {dur:g} s | {statistics.median(w):.3f} ({min(w):.3f}-{max(w):.3f}) | "
                       f"{load:.2f} |")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=300)
    ap.add_argument("--seed", type=int, default=17)
    ap.add_argument("--duration", type=float, default=DURATION_S)
    ap.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    ap.add_argument("--no-radio", dest="radio", action="store_false", help="skip the radio-link flight")
    ap.add_argument("--json", help="write every case to this file")
    ap.add_argument("--timing", action="store_true", help="only time the check for 3 and 20 vehicles")
    args = ap.parse_args(argv)
    if args.timing:
        print(timing())
        return 0
    cases = draw_cases(args.cases, args.seed)
    t0 = time.perf_counter()
    if args.jobs > 1:
        with ProcessPoolExecutor(args.jobs) as ex:
            rows = list(ex.map(run_case, cases, [args.duration] * len(cases), [args.radio] * len(cases),
                               chunksize=4))
    else:
        rows = [run_case(c, args.duration, args.radio) for c in cases]
    wall = time.perf_counter() - t0
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    print(report(rows, args.duration, args.radio))
    print(f"\n({len(rows)} cases, seed {args.seed}, {wall:.0f} s wall with {args.jobs} job(s))")
    return 0


if __name__ == "__main__":
    sys.exit(main())
