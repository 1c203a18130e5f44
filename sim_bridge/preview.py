"""``sim-bridge preview``: the console's preview before Apply, for scripts.

Reads the fleet's last states from a tlog (the console's gcs tlog, ``sim-bridge up``'s
radio.tlog): per vehicle (sysid 1..N) its last LOCAL_POSITION_NED (NED -> paper frame,
flightcore/frames.py) and ATTITUDE (angles and body rates: shared with NED, attitude 0
until one is heard), the fleet's clock (the newest ``time_boot_ms``) and the CM reference
(the mean of the vehicles' POSITION_TARGET_LOCAL_NED, the scenario's at that time without
one), as the console's :meth:`groundstation.fleet.FleetModel.states` does. It applies the
``--set`` overrides (and ``vehicles.count`` = N) to the scenario and flies the simulated
check from those states (:func:`sim_bridge.verdict.simulated_check`, the reference held:
:func:`sim_bridge.verdict.live_mission`), sampled at :data:`~sim_bridge.verdict.PREVIEW_OUTPUT_RATE_HZ`.

Prints one line per figure (min separation, peak tilt, settling, fence) and the outcome;
``--json FILE`` writes them as JSON (``--json -``: to stdout, the lines then go to stderr).

Exit status: 0 the prediction is safe; 1 it breaks the separation (``safety.min_separation``,
or :data:`~sim_bridge.verdict.PREVIEW_SEPARATION_OFF_M` with the avoidance off) or, once
there is a geofence, the fence: what the console asks a second confirmation for;
2 a bad flag, value, scenario key or tlog (one line naming it), or a formation the verdict
refuses (as ``sim-bridge batch``).
"""

from __future__ import annotations

import json
import math
import struct
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flightcore import frames
from flightcore.errors import RunError, UsageError
from mavio import argtypes

_KINDS = ("LOCAL_POSITION_NED", "ATTITUDE", "POSITION_TARGET_LOCAL_NED")
MAX_SYSID = 250  # 251..255: ground stations, radios


@dataclass(frozen=True)
class FleetSnapshot:
    """What the preview starts from: ``states`` (N, 12) paper frame of vehicles 1..N, the
    fleet's clock ``now_s`` (s), the CM reference (None: none heard), and where in the tlog
    (``at_s``: s after its first record)."""

    states: np.ndarray
    now_s: float
    cm_reference: tuple[float, float] | None
    at_s: float
    records: int


AT_SLACK_S = 1.0  # an --at up to this far past the tlog's last record reads its end


def read_fleet(path: str | Path, at_s: float | None = None) -> FleetSnapshot:
    """The fleet's last states in the tlog ``path`` up to ``at_s`` s after its first record
    (None: the end). UsageError naming the file for a missing, empty or incomplete log."""
    from mavio.tlog import read_tlog

    path = Path(path)
    if not path.is_file():
        raise UsageError(f"--from-tlog {path}: no such file")
    if at_s is not None and not (math.isfinite(at_s) and at_s >= 0):
        raise UsageError(f"--at {at_s!r}: must be a time >= 0 s after the tlog's first record")
    pos: dict[int, tuple] = {}
    att: dict[int, tuple] = {}
    tgt: dict[int, tuple[float, float]] = {}
    t_first = None
    last = 0.0
    records = 0
    reached = False  # a record after --at: the log goes on past it
    try:
        for ts, m in read_tlog(path):
            if m.get_type() == "BAD_DATA":
                continue
            if t_first is None:
                t_first = ts
            if at_s is not None and ts - t_first > at_s:
                reached = True
                break
            records += 1
            last = ts - t_first
            kind, sysid = m.get_type(), m.get_srcSystem()
            if kind not in _KINDS or not 1 <= sysid <= MAX_SYSID:
                continue
            if kind == "LOCAL_POSITION_NED":
                pos[sysid] = (m.time_boot_ms, frames.position_ned_to_paper(m.x, m.y, m.z),
                              frames.velocity_ned_to_paper(m.vx, m.vy, m.vz))
            elif kind == "ATTITUDE":
                att[sysid] = (m.roll, m.pitch, m.yaw, m.rollspeed, m.pitchspeed, m.yawspeed)
            else:
                tgt[sysid] = (float(m.x), float(m.y))
    except (OSError, ValueError, struct.error) as exc:
        raise UsageError(f"--from-tlog {path}: cannot be read as a tlog ({exc})") from None
    if at_s is not None and t_first is not None and not reached and at_s > last + AT_SLACK_S:
        raise UsageError(f"--at {at_s:g}: the tlog {path} ends {last:.1f} s after its first record")
    if not pos:
        where = "" if at_s is None else f" in its first {at_s:g} s"
        raise UsageError(f"--from-tlog {path}: no LOCAL_POSITION_NED from any vehicle{where} "
                         f"({records} MAVLink records): not a fleet's tlog?")
    n = max(pos)
    missing = [i for i in range(1, n + 1) if i not in pos]
    if missing:
        raise UsageError(f"--from-tlog {path}: vehicle(s) {', '.join(map(str, missing))} of 1..{n} sent no "
                         "LOCAL_POSITION_NED: the preview needs every vehicle's state")
    states = np.zeros((n, 12))
    for i in range(1, n + 1):
        _, p, v = pos[i]
        states[i - 1, 0:3], states[i - 1, 6:9] = p, v
        if i in att:
            states[i - 1, 3:6], states[i - 1, 9:12] = att[i][0:3], att[i][3:6]
    if not np.all(np.isfinite(states)):
        raise UsageError(f"--from-tlog {path}: non-finite states in the log")
    now_s = max(p[0] for p in pos.values()) / 1000.0
    cm = (float(np.mean([t[0] for t in tgt.values()])), float(np.mean([t[1] for t in tgt.values()]))) if tgt \
        else None
    return FleetSnapshot(states, now_s, cm, last, records)


def add_preview_arguments(p) -> None:
    p.add_argument("--from-tlog", required=True, metavar="FILE",
                   help="tlog holding the fleet's states (the console's gcs tlog, up's radio.tlog)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help='the change to preview, a scenario key, e.g. formation.shape="line-y" (repeatable)')
    p.add_argument("--scenario", default="paper-cyclic", type=argtypes.scenario_ref,
                   help="built-in name or .toml file the fleet flies (default paper-cyclic)")
    p.add_argument("--at", type=float, metavar="T",
                   help="the states T s after the tlog's first record (default: its end)")
    p.add_argument("--json", metavar="FILE", type=argtypes.output_file_or_stdout,
                   help="write the figures as JSON to FILE ('-': stdout)")


def cmd_preview(args) -> int:
    from flightcore import scenario as scen

    from . import verdict

    snap = read_fleet(args.from_tlog, args.at)
    n = len(snap.states)
    overrides = [f"vehicles.count={n}"] + list(args.set or [])
    sc = scen.load(args.scenario, overrides)
    if sc.vehicles.count != n:
        raise UsageError(f"vehicles.count={sc.vehicles.count}: the tlog holds {n} vehicles")
    mission = sc.resolve()
    held = verdict.live_mission(mission, snap.now_s, snap.cm_reference)
    chk = verdict.simulated_check(held, snap.states, start="from the tlog's states",
                                  output_rate_hz=verdict.PREVIEW_OUTPUT_RATE_HZ)
    status = 0 if chk.safe else 1
    to_stdout = args.json == "-"
    out = sys.stderr if to_stdout else sys.stdout
    change = ", ".join(args.set or []) or "no change"
    ref = snap.cm_reference
    cm = "the scenario's" if ref is None else f"({ref[0]:.2f}, {ref[1]:.2f}) m"
    print(f"preview of {change} on {sc.name}: {n} vehicles from {args.from_tlog} at t = {snap.now_s:.1f} s "
          f"(tlog +{snap.at_s:.1f} s), CM reference {cm}, {chk.window_s:g} s", file=out)
    for label, value in chk.figures():
        print(f"  {label}: {value}", file=out)
    print(f"  {'safe' if status == 0 else 'UNSAFE: ' + chk.unsafe_reason} "
          f"[{chk.wall_s:.2f} s" + (f"; {chk.load_s:.2f} s loading the kernels first]" if chk.load_s else "]"),
          file=out)
    doc = {"tlog": str(args.from_tlog), "scenario": sc.name, "overrides": list(args.set or []), "vehicles": n,
           "at_s": snap.at_s, "now_s": snap.now_s, "cm_reference": snap.cm_reference, "safe": chk.safe,
           "exit_status": status, "preview": chk.as_dict()}
    if args.json:
        text = json.dumps(doc, indent=2, allow_nan=False)
        if to_stdout:
            print(text)
        else:  # the path was checked when parsed (argtypes.output_file)
            _write_json(Path(args.json), text + "\n")
    return status


def _write_json(path: Path, text: str) -> None:
    """A regular file (or a new one) written whole or not at all (a temporary file, then a
    rename); anything else (a device such as /dev/stdout, a pipe, a symlink's target) written
    directly, the link left as it is. RunError naming the path when it cannot be written."""
    try:
        if path.is_symlink() or (path.exists() and not path.is_file()):
            with open(path, "w") as fh:
                fh.write(text)
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".part")
        try:
            tmp.write_text(text)
            tmp.replace(path)
        finally:
            tmp.unlink(missing_ok=True)
    except OSError as exc:
        raise RunError(f"--json {path}: cannot write it ({exc.strerror or exc})") from None


__all__ = ["FleetSnapshot", "add_preview_arguments", "cmd_preview", "read_fleet"]
