"""Formation metrics on sampled trajectories (pure numpy).

positions are (..., N, 2) horizontal positions in metres, slots (N, 2) formation slots.
"""

from __future__ import annotations

import numpy as np


def centre_of_mass(positions: np.ndarray) -> np.ndarray:
    """(..., N, 2) -> (..., 2)."""
    return positions.mean(axis=-2)


def pairwise_distances(positions: np.ndarray) -> np.ndarray:
    """(..., N, 2) -> (..., N, N) horizontal distances."""
    d = positions[..., :, None, :] - positions[..., None, :, :]
    return np.sqrt((d ** 2).sum(axis=-1))


def distance_error(positions: np.ndarray, slots: np.ndarray) -> np.ndarray:
    """Largest |d_ij - d_ij*| over pairs, metres: (..., N, 2) -> (...)."""
    n = positions.shape[-2]
    if n < 2:
        return np.zeros(positions.shape[:-2])
    iu = np.triu_indices(n, 1)
    err = pairwise_distances(positions)[..., iu[0], iu[1]] - pairwise_distances(slots)[iu]
    return np.abs(err).max(axis=-1)


def slot_error(positions: np.ndarray, slots: np.ndarray) -> np.ndarray:
    """Largest distance of a vehicle from its slot relative to the CM, metres: (..., N, 2) -> (...).

    Translation-invariant: the formation shape error, not the tracking error."""
    rel = positions - centre_of_mass(positions)[..., None, :]
    s = slots - slots.mean(axis=0)
    return np.sqrt(((rel - s) ** 2).sum(axis=-1)).max(axis=-1)


def coordination_error(positions: np.ndarray, slots: np.ndarray) -> np.ndarray:
    """RMS over pairs of ((p_i - p_j) - (p_i* - p_j*)), metres: (..., N, 2) -> (...)."""
    n = positions.shape[-2]
    if n < 2:
        return np.zeros(positions.shape[:-2])
    d = positions[..., :, None, :] - positions[..., None, :, :]
    ds = slots[:, None, :] - slots[None, :, :]
    e = ((d - ds) ** 2).sum(axis=-1)
    iu = np.triu_indices(n, 1)
    return np.sqrt(e[..., iu[0], iu[1]].mean(axis=-1))


def settling_time(t: np.ndarray, err: np.ndarray, tol: float, t_from: float = 0.0,
                  t_to: float | None = None) -> float:
    """First time after ``t_from`` from which ``err`` stays below ``tol`` until ``t_to``
    (nan if it never settles)."""
    t_to = t[-1] if t_to is None else t_to
    m = (t >= t_from) & (t <= t_to)
    tt, ee = t[m], err[m]
    if tt.size == 0 or ee[-1] >= tol:
        return float("nan")
    bad = np.nonzero(ee >= tol)[0]
    return float(tt[0] if bad.size == 0 else tt[min(bad[-1] + 1, tt.size - 1)])
