"""Heading-reference profiles for the yaw experiment: piecewise-constant (t s, yaw rad).

* :func:`steps`: the paper's R/C-like profile, +amplitude / -amplitude alternating, each
  held ``hold_s`` seconds, from ``start_s``;
* :func:`from_csv`: a CSV file with the header ``t,yaw_ref`` (seconds, radians);
* :func:`from_tlog`: the leader-heading commands a ground station sent (messages from
  sysid 255) in an earlier experiment.tlog or console tlog, at their simulated times.
"""

from __future__ import annotations

import bisect
import csv
import math
from dataclasses import dataclass
from pathlib import Path

from flightcore.errors import UsageError
from mavio.link import GCS_SYSID
from mavio.tlog import read_tlog

from ..commands import is_heading_command

STICK_TIMEOUT_S = 1.0  # the companion's companion.stick_timeout_s default
DEFAULT_STICK_RATE_RADPS = 0.5


class ProfileError(UsageError):
    """A profile file or value is unusable; the message names it."""


@dataclass(frozen=True)
class Profile:
    """Change points: from ``times[k]`` the reference is ``values[k]`` (s, rad), sorted."""

    times: tuple[float, ...]
    values: tuple[float, ...]
    source: str = "steps"

    def __post_init__(self):
        if not self.times:
            raise ProfileError(f"profile {self.source} has no points")
        if any(b < a for a, b in zip(self.times, self.times[1:])):
            raise ProfileError(f"profile {self.source}: times must not decrease")
        if not all(math.isfinite(v) for v in self.times + self.values):
            raise ProfileError(f"profile {self.source}: every t and yaw_ref must be finite")

    def value_at(self, t: float) -> float | None:
        """The reference at ``t`` (None before the first point)."""
        k = bisect.bisect_right(self.times, t) - 1
        return None if k < 0 else self.values[k]

    def holds(self, t_end: float) -> list[tuple[float, float, float]]:
        """(start, end, value) of every hold that starts before ``t_end``."""
        out = []
        for k, (t, v) in enumerate(zip(self.times, self.values)):
            if t >= t_end:
                break
            end = self.times[k + 1] if k + 1 < len(self.times) else t_end
            out.append((t, min(end, t_end), v))
        return out


def _dedupe(points: list[tuple[float, float]], source: str) -> Profile:
    out: list[tuple[float, float]] = []
    for t, v in sorted(points, key=lambda p: p[0]):
        if out and abs(out[-1][1] - v) < 1e-9:
            continue  # a repeated command (resend) is not a new hold
        out.append((t, v))
    return Profile(tuple(p[0] for p in out), tuple(p[1] for p in out), source)


def steps(duration_s: float, amplitude_rad: float = 0.5, hold_s: float = 20.0, start_s: float = 0.0) -> Profile:
    if not hold_s > 0:
        raise ProfileError(f"hold {hold_s!r} s must be positive")
    pts, t, sign = [], start_s, 1.0
    while t < duration_s:
        pts.append((t, sign * amplitude_rad))
        t += hold_s
        sign = -sign
    return Profile(tuple(p[0] for p in pts), tuple(p[1] for p in pts), f"steps +-{amplitude_rad:g} rad / {hold_s:g} s")


def from_csv(path: str | Path) -> Profile:
    p = Path(path)
    try:
        with open(p, newline="") as fh:
            rows = list(csv.DictReader(fh))
            header = list(rows[0].keys()) if rows else None
    except OSError as exc:
        raise ProfileError(f"profile file {str(p)!r} cannot be read: {exc.strerror}") from None
    if not rows or set(header or []) != {"t", "yaw_ref"}:
        raise ProfileError(f"profile file {str(p)!r} must be a CSV with the header t,yaw_ref and at least one row")
    pts: list[tuple[float, float]] = []
    for k, r in enumerate(rows, start=2):
        try:
            t_s, yaw_rad = float(r["t"]), float(r["yaw_ref"])
        except (TypeError, ValueError):
            raise ProfileError(f"profile file {str(p)!r} line {k}: {r!r} is not two numbers t,yaw_ref") from None
        if not (math.isfinite(t_s) and math.isfinite(yaw_rad)):
            raise ProfileError(f"profile file {str(p)!r} line {k}: t {r['t']!r}, yaw_ref {r['yaw_ref']!r} "
                               "must be finite")
        if pts and t_s < pts[-1][0]:  # _dedupe would sort it silently among the others
            raise ProfileError(f"profile file {str(p)!r} line {k}: t {t_s:g} s is before the line above's "
                               f"{pts[-1][0]:g} s (times must not decrease)")
        pts.append((t_s, yaw_rad))
    return _dedupe(pts, str(p))


def from_tlog(path: str | Path, leader: int = 1) -> Profile:
    """Heading references the GCS (sysid 255) sent to ``leader``, at their simulated times.

    An absolute heading (SET_POSITION_TARGET_LOCAL_NED with yaw used) takes the sim time it
    is stamped with (``time_boot_ms``), or, if 0, the tlog time mapped onto the leader's
    clock by the last leader message before it. MANUAL_CONTROL yaw sticks are integrated
    (r / 1000 x YAW_STICK_RATE rad/s, from the last absolute heading or the leader's heading)
    into one point per stick message."""
    p = Path(path)
    if p.is_dir():
        raise ProfileError(f"--from-tlog {str(p)!r} is a directory, not a tlog")
    if not p.is_file():
        raise ProfileError(f"--from-tlog {str(p)!r} does not exist")
    pts: list[tuple[float, float]] = []
    last_leader = None  # (tlog time, sim time, yaw)
    rate = DEFAULT_STICK_RATE_RADPS
    ref = None
    last_stick_t = None
    last_r = 0.0
    try:
        records = list(read_tlog(p))
    except Exception as exc:  # noqa: BLE001 - pymavlink raises many kinds on garbage
        raise ProfileError(f"--from-tlog {str(p)!r} is not a readable tlog: {exc}") from None
    for t_log, m in records:
        src, kind = m.get_srcSystem(), m.get_type()
        if src == leader and kind in ("ATTITUDE", "LOCAL_POSITION_NED"):
            yaw = m.yaw if kind == "ATTITUDE" else (last_leader[2] if last_leader else 0.0)
            last_leader = (t_log, m.time_boot_ms / 1000.0, yaw)
        elif src == leader and kind == "PARAM_VALUE":
            name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode("ascii", "replace")
            if name.rstrip("\x00") == "YAW_STICK_RATE":
                rate = float(m.param_value)
        if src != GCS_SYSID:
            continue
        sim_t = None if last_leader is None else last_leader[1] + (t_log - last_leader[0])
        if is_heading_command(m) and m.target_system in (0, leader):
            t = m.time_boot_ms / 1000.0 if m.time_boot_ms > 0 else (sim_t or 0.0)
            ref = float(m.yaw)
            pts.append((t, ref))
            last_stick_t = None
        elif kind == "MANUAL_CONTROL" and m.target == leader and sim_t is not None and last_leader is not None:
            if ref is None:
                ref = last_leader[2]
            if last_stick_t is not None:  # the previous stick acted until now (or its timeout)
                ref += (last_r / 1000.0) * rate * min(sim_t - last_stick_t, STICK_TIMEOUT_S)
            last_stick_t, last_r = sim_t, float(m.r)
            pts.append((sim_t, ref))
    if not pts:
        raise ProfileError(f"--from-tlog {str(p)!r} holds no heading command from sysid {GCS_SYSID} "
                           f"to vehicle {leader}")
    return _dedupe(pts, f"tlog {p.name}")
