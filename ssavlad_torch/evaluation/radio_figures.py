"""Figures of a radio dataset: the CDF of position errors per method and the trajectory plot
(ground truth, fixes as points, filtered tracks as lines) of the first evaluation run."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["write_radio_figures"]


def write_radio_figures(samples: dict[str, np.ndarray], name: str, out: Path) -> list[Path]:
    """``cdf_<name>.png`` and ``trajectory_<name>.png`` into ``out``; returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    errs = {k: v for k, v in samples.items() if not k.startswith("traj:")}
    if errs:
        fig, ax = plt.subplots(figsize=(6, 4))
        for k, e in errs.items():
            e = np.sort(np.asarray(e))
            if len(e):
                ls = "--" if k.startswith("EKF") else "-"
                ax.plot(e, np.arange(1, len(e) + 1) / len(e), label=k, ls=ls)
        ax.set_xlabel("position error (m)")
        ax.set_ylabel("fraction of fixes")
        ax.set_title(f"{name}: error CDF (evaluation data)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        p = out / f"cdf_{name}.png"
        fig.savefig(p, dpi=120, bbox_inches="tight")
        plt.close(fig)
        written.append(p)
    labels = sorted({k.split(":")[1] for k in samples if k.startswith("traj:")})
    if labels:
        fig, ax = plt.subplots(figsize=(6, 6))
        for lab in labels:
            x, y = samples[f"traj:{lab}:x"], samples[f"traj:{lab}:y"]
            if lab == "ground truth":
                ax.plot(x, y, "k-", lw=2, label=lab)
            elif lab.startswith("EKF") or lab == "dead-reckoning":
                ax.plot(x, y, "-", lw=1, label=lab)
            else:
                ax.plot(x, y, ".", ms=2, alpha=0.5, label=f"{lab} fixes")
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(f"{name}: first evaluation run")
        ax.legend(fontsize=7)
        p = out / f"trajectory_{name}.png"
        fig.savefig(p, dpi=120, bbox_inches="tight")
        plt.close(fig)
        written.append(p)
    return written
