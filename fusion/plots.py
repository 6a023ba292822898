"""Figures in the style of the paper's Figs. 11–12: angles and Euler rates against truth, with errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fusion.metrics import AXES, Alignment

__all__ = ["plot_alignment"]


def plot_alignment(alignment: Alignment, path: str | Path, *, title: str = "estimate vs truth") -> None:
    """Write a PNG: per axis, angle (estimate and truth), angle error (with ±1σ band if known), rate error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a = alignment
    t = a.t_s
    fig, axs = plt.subplots(3, 3, figsize=(15, 9), sharex=True, constrained_layout=True)
    for i, ax_name in enumerate(AXES):
        truth_deg = np.rad2deg(a.truth_euler_rad[:, i])
        est_deg = np.rad2deg(a.est_euler_rad[:, i])
        err_deg = np.rad2deg(a.angle_error_rad[:, i])
        axs[i, 0].plot(t, truth_deg, "k-", lw=1.2, label="truth")
        axs[i, 0].plot(t, est_deg, "r--", lw=1.0, label="estimate")
        axs[i, 0].set_ylabel(f"{ax_name} (°)")
        axs[i, 1].plot(t, err_deg, "r-", lw=0.8)
        if a.est_sigma_rad is not None:
            s = np.rad2deg(a.est_sigma_rad[:, i])
            axs[i, 1].fill_between(t, -s, s, color="0.8", label="±1σ")
        axs[i, 1].set_ylabel(f"{ax_name} error (°)")
        axs[i, 2].plot(t, a.est_rate_rad_s[:, i] - a.truth_rate_rad_s[:, i], "b-", lw=0.8)
        axs[i, 2].set_ylabel(f"{ax_name} rate error (rad/s)")
        for col in range(3):
            axs[i, col].grid(True, alpha=0.3)
    axs[0, 0].legend(loc="upper right")
    if a.est_sigma_rad is not None:
        axs[0, 1].legend(loc="upper right")
    for col in range(3):
        axs[2, col].set_xlabel("t (s)")
    fig.suptitle(title)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
