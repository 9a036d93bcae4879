"""The figure of ``ssavlad localize``: map poses, vision and WSN fixes, filtered path, ground truth."""

from __future__ import annotations

import os
from typing import Any

import numpy as np


def plot_localization(res: Any, map_poses: np.ndarray, path: str | os.PathLike) -> None:
    """Plot a :class:`~ssavlad_torch.localization.LocalizeResult` over the map's (M, 3) poses to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 5), layout="constrained")
    ax.plot(map_poses[:, 0], map_poses[:, 1], ".", color="0.6", ms=4, label="map keyframes")
    v = res.vision_valid
    ax.plot(res.vision_xy[v, 0], res.vision_xy[v, 1], "x", color="tab:blue", ms=4, label="vision fixes")
    if len(res.wsn_t):
        ax.plot(res.wsn_xy[:, 0], res.wsn_xy[:, 1], "+", color="tab:orange", ms=5, label="WSN fixes")
    if len(res.path):
        ax.plot(res.path[:, 0], res.path[:, 1], "-", color="tab:green", lw=1.5, label="filtered path")
    if np.isfinite(res.truth[:, :2]).any():
        ax.plot(res.truth[:, 0], res.truth[:, 1], "--", color="k", lw=1, label="ground truth")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    fig.legend(loc="outside lower center", ncols=3, fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)
