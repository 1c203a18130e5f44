"""The metrics of one simulated run, for summary.json and for a sweep's runs.csv.

:func:`evaluate` takes one run's samples (states (S, N, 12), inputs (S, N, 4)) and its
Mission and returns the checkpoints plus flat scalars; every metric comes from
:mod:`flightcore.metrics` and costs O(N log N) per sample at most. The pair set of the
distance error (:func:`mission_pairs`) is every pair up to
``metrics.ALL_PAIRS_MAX_N`` vehicles, else the graph's edges plus each slot's
``metrics.KNN_K`` nearest slots; it is named in summary.json under ``metrics``.

:data:`DEFINITIONS` describes each flat metric (units, how it is taken); sweep.json
carries it.
"""

from __future__ import annotations

import math

import numpy as np

from flightcore import metrics
from flightcore.scenario import Mission

SETTLING_TOL_M = 0.05  # distance error below which the formation counts as settled

DEFINITIONS = {
    "distance_error_end": "m; largest |d_ij - d_ij*| over the metric pairs at the last sample (t = duration) "
                          "(every pair up to metrics.threshold_n vehicles, else graph edges + k nearest slots)",
    "cm_error_end": "m; horizontal distance of the centre of mass from its reference at the last sample",
    "slot_error_end": "m; largest distance of a vehicle from its slot relative to the CM (all vehicles, exact)",
    "coordination_error_end": "m; RMS over every pair of (p_i - p_j) - (p_i* - p_j*) (exact closed form)",
    "altitude_error_end": "m; largest |z_i - z_ref - z_slot_i| at the last sample",
    "distance_error_max": "m; largest distance error over every sample of the run",
    "distance_error_at_<T>s": "m; distance error at the sample just before the reference change at T s "
                              "(one column per change inside the run)",
    "cm_error_at_<T>s": "m; CM error at the sample just before the reference change at T s, from the "
                        "reference it had until then (one column per change inside the run)",
    "settling_s": f"s; time after the last reference change (t = 0 without one) from which the "
                  f"distance error stays below {SETTLING_TOL_M} m to the end; nan if it never does",
    "min_separation_m": "m; closest approach of two vehicles, 3-D centre to centre, over every sample (exact)",
    "min_separation_t": "s; when the closest approach happens",
    "max_tilt_rad": "rad; largest angle between a body z axis and the vertical, acos(cos roll cos pitch)",
    "max_abs_tau": "rad/s^2 (normalised); largest |tau_roll| or |tau_pitch| of any vehicle",
    "max_abs_tau_yaw": "rad/s^2; largest |tau_yaw| of any vehicle",
    "finite": "true unless a state became non-finite (the run diverged)",
}


def mission_pairs(mission: Mission) -> metrics.PairSet:
    """Pairs for the distance error: every pair for small fleets, else edges + k nearest slots."""
    return metrics.metric_pairs(mission.slots[:, :2], edges=np.asarray(mission.graph.edges, dtype=np.int64))


def _f(x) -> float | None:
    """A JSON-safe float: None for nan/inf."""
    x = float(x)
    return x if math.isfinite(x) else None


def _checkpoint(mission: Mission, t: np.ndarray, states: np.ndarray, i: int, d: float) -> dict:
    ref_k = int(np.searchsorted(mission.ref_t, t[i], side="right")) - 1
    slots2 = mission.slots[:, :2]
    pos = states[i, :, 0:2]
    cm = metrics.centre_of_mass(pos)
    ref = np.array([mission.ref_x[ref_k], mission.ref_y[ref_k]])
    return {
        "t": float(t[i]),
        "cm": cm.tolist(),
        "cm_reference": ref.tolist(),
        "cm_error_m": float(np.hypot(*(cm - ref))),
        "distance_error_m": float(d),
        "slot_error_m": float(metrics.slot_error(pos, slots2)),
        "coordination_error_m": float(metrics.coordination_error(pos, slots2)),
        "altitude_error_m": float(np.abs(states[i, :, 2] - mission.ref_z[ref_k]
                                         - mission.slots[:, 2]).max()),
    }


def _sample_before(t: np.ndarray, tc: float) -> int:
    i = int(np.searchsorted(t, tc - 1e-9, side="right")) - 1
    return max(0, min(i, len(t) - 1))


def checkpoints(mission: Mission, t: np.ndarray, states: np.ndarray, pairs: metrics.PairSet,
                derr: np.ndarray | None = None) -> list[dict]:
    """Formation and CM errors at the sample just before each reference change inside the
    run and just before the end (summary.json's ``checkpoints``, in time order); a change at
    or after the end (a run shorter than its schedule) has none: its sample would be the
    last one, a second end checkpoint.

    states : (S, N, 12) of one run; derr : the distance error at every sample, if known."""
    times = [float(x) for x in mission.ref_t[1:] if float(x) < float(t[-1])] + [float(t[-1])]
    out = []
    for tc in times:
        i = _sample_before(t, tc)
        d = derr[i] if derr is not None else metrics.distance_error(states[i, :, 0:2], mission.slots[:, :2], pairs)
        out.append(_checkpoint(mission, t, states, i, float(d)))
    return out


def evaluate(mission: Mission, t: np.ndarray, states: np.ndarray, inputs: np.ndarray,
             pairs: metrics.PairSet | None = None) -> dict:
    """Metrics of one run: ``checkpoints`` (list of dicts), ``scalars`` (flat, for runs.csv),
    ``min_separation_pair`` (1-based [i, j] or None) and ``method`` (summary.json's
    ``metrics`` entry). states : (S, N, 12); inputs : (S, N, 4)."""
    pairs = mission_pairs(mission) if pairs is None else pairs
    derr = metrics.distance_error(states[..., 0:2], mission.slots[:, :2], pairs)
    cps = checkpoints(mission, t, states, pairs, derr)
    sep, k, si, sj = metrics.closest_approach(states[..., 0:3])
    changes = [float(x) for x in mission.ref_t[1:] if float(x) < float(t[-1])]
    t_from = changes[-1] if changes else 0.0
    settle = metrics.settling_time(t, derr, SETTLING_TOL_M, t_from)
    tilt = metrics.tilt(states[..., 3], states[..., 4])
    end = _checkpoint(mission, t, states, len(t) - 1, derr[-1])
    scalars = {
        "distance_error_end": end["distance_error_m"],
        "cm_error_end": end["cm_error_m"],
        "slot_error_end": end["slot_error_m"],
        "coordination_error_end": end["coordination_error_m"],
        "altitude_error_end": end["altitude_error_m"],
        "distance_error_max": float(np.max(derr)) if np.all(np.isfinite(derr)) else math.nan,
    }
    for tc in changes:
        scalars[f"distance_error_at_{tc:g}s"] = float(derr[_sample_before(t, tc)])
    for tc in changes:
        scalars[f"cm_error_at_{tc:g}s"] = _checkpoint(mission, t, states, _sample_before(t, tc), 0.0)["cm_error_m"]
    scalars.update({
        "settling_s": settle - t_from if math.isfinite(settle) else math.nan,
        "min_separation_m": sep if math.isfinite(sep) else math.nan,
        "min_separation_t": float(t[k]) if k >= 0 else math.nan,
        "max_tilt_rad": float(np.max(tilt)),
        "max_abs_tau": float(np.abs(inputs[..., 1:3]).max()),
        "max_abs_tau_yaw": float(np.abs(inputs[..., 3]).max()),
        "finite": bool(np.all(np.isfinite(states))),
    })
    pair = [si + 1, sj + 1] if si >= 0 else None
    method = {**pairs.describe(),
              "min_separation": "all pairs" if mission.n <= pairs.threshold_n else "k-d tree nearest neighbour (exact)",
              "settling_tolerance_m": SETTLING_TOL_M, "settling_from_s": t_from}
    return {"checkpoints": cps, "scalars": scalars, "min_separation_pair": pair, "method": method}


def summary_fields(ev: dict) -> dict:
    """The fields :func:`evaluate` adds to summary.json (JSON-safe: nan -> null)."""
    s = ev["scalars"]
    return {
        "metrics": ev["method"],
        "min_separation_m": _f(s["min_separation_m"]),
        "min_separation_t": _f(s["min_separation_t"]),
        "min_separation_pair": ev["min_separation_pair"],
        "max_tilt_rad": _f(s["max_tilt_rad"]),
        "max_abs_tau_yaw": _f(s["max_abs_tau_yaw"]),
        "distance_error_max_m": _f(s["distance_error_max"]),
        "settling_s": _f(s["settling_s"]),
    }
