"""Figures of a Corridor-like dataset: recall@N against N per method (from each query's rank of its
first correct map frame, pooled over seeds) and an example strip of query / top match / verified
(re-ranked) match, for evenly spaced queries (not picked by outcome).

The runner (:mod:`.kind_corridor`) hands these over as samples: ``rank:K<K>:<label>`` (Q,) ranks
(1-based; ``inf`` for a query without features) and ``strip:<what>`` (n, H, W) gray images with
``strip:ok`` (n, 2) the correctness of the top and the verified match.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["write_corridor_figures", "STRIP_QUERIES"]

STRIP_QUERIES = 6


def _plot_recall_at_n(samples: dict[str, np.ndarray], name: str, K: int, p: Path) -> bool:
    import matplotlib.pyplot as plt

    ranks = {k.split(":", 2)[2]: v for k, v in samples.items() if k.startswith(f"rank:K{K}:")}
    if not ranks:
        return False
    n = np.arange(1, 26)
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, r in ranks.items():
        ax.plot(n, [(np.asarray(r) <= x).mean() for x in n], label=label, marker=".")
    ax.set_xlabel("N (candidates)")
    ax.set_ylabel("recall@N")
    ax.set_title(f"{name}: recall@N, K = {K}, pooled over seeds")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.savefig(p, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return True


def _plot_strip(samples: dict[str, np.ndarray], name: str, p: Path) -> bool:
    import matplotlib.pyplot as plt

    cols = [("query", "query"), ("top", "top match"), ("verified", "verified match")]
    if not all(f"strip:{c}" in samples for c, _ in cols):
        return False
    n = len(samples["strip:query"])
    ok = samples.get("strip:ok", np.zeros((n, 2)))
    fig, axes = plt.subplots(n, 3, figsize=(6, 1.6 * n), squeeze=False)
    for i in range(n):
        for j, (c, title) in enumerate(cols):
            ax = axes[i, j]
            ax.imshow(samples[f"strip:{c}"][i], cmap="gray", vmin=0, vmax=255)
            ax.set_xticks([])
            ax.set_yticks([])
            if j:
                right = bool(ok[i, j - 1])
                for s in ax.spines.values():
                    s.set_color("green" if right else "red")
                    s.set_linewidth(2)
            if i == 0:
                ax.set_title(title, fontsize=8)
    fig.suptitle(f"{name}: green = a correct frame (±tolerance), red = wrong", fontsize=8)
    fig.savefig(p, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return True


def write_corridor_figures(samples: dict[str, np.ndarray], name: str, out: Path, K: int) -> list[Path]:
    """``recall_at_n_<name>.png`` (at codebook size ``K``) and ``strip_<name>.png`` into ``out``;
    returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    written = []
    p = out / f"recall_at_n_{name}.png"
    if _plot_recall_at_n(samples, name, K, p):
        written.append(p)
    p = out / f"strip_{name}.png"
    if _plot_strip(samples, name, p):
        written.append(p)
    return written
