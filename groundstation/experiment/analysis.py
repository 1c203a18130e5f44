"""Metrics of the yaw experiment (pure numpy): tracking errors, lag, per-hold final errors.

Inputs are samples at simulated times ``t`` (s): the reference the GCS had sent, the
leader's and the follower's heading (rad). Angle differences are wrapped to [-pi, pi).
:func:`pair_headings` makes those samples from the two vehicles' broadcasts.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import asdict, dataclass
from typing import Mapping

import numpy as np

TOLERANCE_RAD = 0.02  # acceptance: heading errors at the end of every hold
MAX_LAG_S = 5.0


def wrap(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


FILLED_NONE, FILLED_FOLLOWER, FILLED_MISSING = "none", "follower", "missing"  # yaw.csv's filled column


def _wrap1(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def heading_at(samples: Mapping[int, float], times: list[int], t_ms: int) -> tuple[float, bool]:
    """A vehicle's heading at ``t_ms`` from its broadcasts ``samples`` (time_boot_ms -> yaw,
    ``times`` their sorted keys): (yaw, filled). The broadcast at ``t_ms`` itself if there is
    one (filled False); else the linear interpolation between the last broadcast before and
    the first after (the wrapped difference); else the last one before (held, at the end of
    a run); nan if there is none at or before ``t_ms``. Never a later heading alone."""
    if t_ms in samples:
        return float(samples[t_ms]), False
    k = bisect.bisect_left(times, t_ms)
    if k == 0:
        return math.nan, True
    t0 = times[k - 1]
    y0 = float(samples[t0])
    if k == len(times):
        return y0, True
    t1 = times[k]
    y1 = float(samples[t1])
    return _wrap1(y0 + _wrap1(y1 - y0) * (t_ms - t0) / (t1 - t0)), True


def pair_headings(leader: Mapping[int, float], follower: Mapping[int, float]) -> list[tuple[float, float, float, str]]:
    """Rows (t s, leader yaw, follower yaw, filled) at every time the leader broadcast its
    ATTITUDE (``time_boot_ms`` -> yaw, rad). The follower's heading is its broadcast at that
    simulated time or, when it broadcast at other times (broadcast slots, a lost frame), the
    :func:`heading_at` value; ``filled`` says which (``none`` / ``follower``; ``missing`` for
    the nan of a time before its first broadcast). Only simulated
    times are used, so the rows do not depend on when the frames arrived."""
    f_times = sorted(follower)
    rows = []
    for ms in sorted(leader):
        yf, filled = heading_at(follower, f_times, ms)
        kind = FILLED_NONE if not filled else FILLED_FOLLOWER if math.isfinite(yf) else FILLED_MISSING
        rows.append((ms / 1000.0, float(leader[ms]), yf, kind))
    return rows


def xcorr_lag(t: np.ndarray, a: np.ndarray, b: np.ndarray, max_lag_s: float = MAX_LAG_S) -> float:
    """Delay (s) of ``b`` behind ``a``: the lag (0 .. ``max_lag_s``, and at most half the
    record) whose normalised
    cross-correlation is largest, the correlation coefficient of the two over the samples
    they share at that lag (each overlap's means removed: resampled on a uniform grid,
    parabolic refinement); nan without variation. Normalising per overlap keeps the estimate
    from shrinking with the record: the plain sum over an overlap that shortens with the lag
    favours short lags (a 30 s yaw experiment read 0.58 s where its 100 s run read 1.76 s)."""
    if t.size < 4:
        return math.nan
    dt = float(np.median(np.diff(t)))
    if not dt > 0:
        return math.nan
    grid = np.arange(t[0], t[-1], dt)
    x = np.interp(grid, t, a)
    y = np.interp(grid, t, b)
    if not (np.ptp(x) > 0 and np.ptp(y) > 0):
        return math.nan
    # every lag keeps at least half the record in common: the coefficient of a short overlap is
    # noise (of two samples, exactly +-1) and would win
    kmax = min(int(max_lag_s / dt), grid.size // 2)
    c = np.full(kmax + 1, -np.inf)
    for k in range(kmax + 1):
        xs = x[: x.size - k] - np.mean(x[: x.size - k])
        ys = y[k:] - np.mean(y[k:])
        den = math.sqrt(float(np.dot(xs, xs)) * float(np.dot(ys, ys)))
        if den > 0:
            c[k] = float(np.dot(xs, ys)) / den
    k = int(np.argmax(c))
    if not np.isfinite(c[k]):
        return math.nan
    frac = 0.0
    if 0 < k < kmax and np.isfinite(c[k - 1]) and np.isfinite(c[k + 1]):
        den = c[k - 1] - 2 * c[k] + c[k + 1]
        if den != 0:
            frac = 0.5 * (c[k - 1] - c[k + 1]) / den
    return float((k + frac) * dt)


@dataclass(frozen=True)
class HoldResult:
    """One hold of the profile and the errors at its last sample (rad)."""

    start_s: float
    end_s: float
    ref_rad: float
    sample_t_s: float
    leader_rad: float
    follower_rad: float
    leader_error_rad: float  # leader - reference
    follower_error_rad: float  # follower - leader
    ok: bool


def analyse(t, ref, leader, follower, holds: list[tuple[float, float, float]],
            tol_rad: float = TOLERANCE_RAD) -> dict:
    """metrics.json content: RMS errors, lags, per-hold final errors, the acceptance verdict."""
    t, ref, leader, follower = (np.asarray(a, dtype=float) for a in (t, ref, leader, follower))
    good = np.isfinite(ref) & np.isfinite(leader) & np.isfinite(follower)
    t, ref, leader, follower = t[good], ref[good], leader[good], follower[good]
    if t.size == 0:
        return {"samples": 0, "pass": False, "reason": "no samples with a reference and both headings"}
    e_fl = wrap(follower - leader)
    e_lr = wrap(leader - ref)
    results = []
    for start, end, value in holds:
        idx = np.nonzero((t >= start) & (t < end))[0]
        if idx.size == 0:
            continue
        k = int(idx[-1])
        ok = bool(abs(e_fl[k]) <= tol_rad and abs(e_lr[k]) <= tol_rad)
        results.append(HoldResult(start, end, value, float(t[k]), float(leader[k]), float(follower[k]),
                                  float(e_lr[k]), float(e_fl[k]), ok))
    return {
        "samples": int(t.size),
        "t_first_s": float(t[0]),
        "t_last_s": float(t[-1]),
        "rms_follower_leader_rad": float(np.sqrt(np.mean(e_fl ** 2))),
        "rms_leader_ref_rad": float(np.sqrt(np.mean(e_lr ** 2))),
        "max_abs_follower_leader_rad": float(np.max(np.abs(e_fl))),
        "lag_follower_behind_leader_s": xcorr_lag(t, leader, follower),
        "lag_leader_behind_ref_s": xcorr_lag(t, ref, leader),
        "tolerance_rad": tol_rad,
        "holds": [asdict(r) for r in results],
        "pass": bool(results) and all(r.ok for r in results),
    }
