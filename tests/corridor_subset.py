"""A small Corridor dataset for sweep tests: the first ``n`` frames of each traversal, as symlinks."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np


def small_corridor(src: Path, dst: Path, n: int = 8, gt_of: Callable[[int], list[int]] | None = None,
                   flip_queries: bool = False) -> Path:
    """``dst`` with ``ref/`` and ``query/`` holding the first ``n`` frames of ``src``'s, and their truth.

    ``gt_of(i)``: the map frames that count as right for query ``i`` (default: ``i - 1 .. i + 1``, the
    ±1-frame tolerance on the subset). ``flip_queries``: the query images mirrored (other images, the
    same map), written instead of linked."""
    for sub in ("ref", "query"):
        (dst / sub).mkdir(parents=True)
        for p in sorted((src / sub).iterdir())[:n]:
            if sub == "query" and flip_queries:
                cv2.imwrite(str(dst / sub / p.name), cv2.flip(cv2.imread(str(p)), 1))
            else:
                (dst / sub / p.name).symlink_to(p)
    gt = np.empty((n, 2), dtype=object)
    for i in range(n):
        gt[i] = [i, gt_of(i) if gt_of is not None else [j for j in (i - 1, i, i + 1) if 0 <= j < n]]
    np.save(dst / "ground_truth_new.npy", gt, allow_pickle=True)
    return dst
