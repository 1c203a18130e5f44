"""fig13_yaw.png: the yaw experiment drawn like the paper's Fig. 13 (matplotlib, Agg)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_yaw(path: str | Path, t, ref, leader, follower, metrics: dict | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, ref, leader, follower = (np.asarray(a, dtype=float) for a in (t, ref, leader, follower))
    fig, (ax, ax_e) = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True, gridspec_kw={"height_ratios": [3, 1.3]})
    ax.step(t, ref, where="post", color="0.4", linestyle="--", linewidth=1.0, label="reference (R/C, GCS)")
    ax.plot(t, leader, color="tab:blue", linewidth=1.4, label="leader yaw")
    ax.plot(t, follower, color="tab:red", linewidth=1.2, label="follower yaw")
    ax.set_ylabel("yaw (rad)")
    ax.set_title("Yaw coordination using control law (39) (cf. paper Fig. 13)")
    ax.grid(True, alpha=0.3)
    lo = np.nanmin(np.concatenate([ref, leader, follower]))
    hi = np.nanmax(np.concatenate([ref, leader, follower]))
    pad = max(0.05, 0.35 * (hi - lo))
    ax.set_ylim(lo - pad, hi + 0.1 * pad)
    ax.legend(loc="lower center", ncol=3, fontsize=8, frameon=False)
    err = (follower - leader + np.pi) % (2 * np.pi) - np.pi
    ax_e.plot(t, err, color="tab:purple", linewidth=1.0)
    ax_e.set_ylabel("follower - leader\n(rad)")
    ax_e.set_xlabel("time (s, simulated)")
    ax_e.grid(True, alpha=0.3)
    if metrics and "rms_follower_leader_rad" in metrics:
        ax_e.set_title(f"RMS {metrics['rms_follower_leader_rad']:.3f} rad, lag "
                       f"{metrics['lag_follower_behind_leader_s']:.2f} s", fontsize=9)
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
