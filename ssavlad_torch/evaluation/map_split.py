"""Settings chosen on the map alone: a split of the reference (map) traversal into a pseudo-map and
pseudo-queries, so no test query is looked at when a feature setting or a sigma is picked.

The rule (fixed before any test query was scored): with a ``gap`` g, the map frames
``0, g, 2g, ...`` are the pseudo-map, the frames half way between them (``g/2, 3g/2, ...``) the
pseudo-queries; a pseudo-query is matched correctly when its top match is one of the two pseudo-map
frames around it (``g/2`` frames away). ``g = 2`` (adjacent frames) saturates at recall 1 on
Corridor for every setting, so the default is ``g = 4``. The codebook is trained on the
pseudo-map only. Each candidate's recall@1 is the mean over the given codebook seeds; the winner is
the highest, ties (within ``tie``) going to the earlier candidate of the list.

>>> split_indices(9, 4)
(array([0, 4, 8]), array([2, 6]))
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch

from ..codebook import train_codebook
from ..encoders import build_encoder, encoder_options
from ..features import pad_descriptors
from ..retrieval import KeyframeDatabase

__all__ = ["split_indices", "map_split_recall", "pick"]


def split_indices(n: int, gap: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """(pseudo-map, pseudo-query) frame indices of an ``n``-frame map traversal (``gap`` even)."""
    if gap < 2 or gap % 2:
        raise ValueError(f"gap: expected an even number >= 2, got {gap}")
    m = np.arange(0, n, gap)
    return m, np.arange(gap // 2, int(m[-1]) if len(m) else 0, gap)


def map_split_recall(descriptors: Sequence[np.ndarray], variants: Sequence[tuple[str, float | None]], *,
                     k: int, seeds: Sequence[int], encoder: dict[str, Any], backend: str = "faiss",
                     gap: int = 4) -> dict[tuple[str, float | None], float]:
    """Recall@1 on the map split (module docstring) of each ``(method, sigma_scale)`` variant.

    Args:
        descriptors: the map traversal's per-image descriptors (N_i, D), in frame order.
        variants: ``(method, sigma_scale)`` pairs (``sigma_scale`` ``None`` except for SSA-VLAD).
        k, seeds: codebook size and the codebook seeds averaged over.
        gap: the split's spacing (module docstring).
        encoder: the sweep's flat encoder options (``power``, ``intra``, ...).

    Returns:
        variant -> mean recall@1 over ``seeds``.
    """
    m, q = split_indices(len(descriptors), gap)
    xm, mm = pad_descriptors([descriptors[i] for i in m])
    xq, mq = pad_descriptors([descriptors[i] for i in q])
    train = np.concatenate([descriptors[i] for i in m])
    out: dict[tuple[str, float | None], list[float]] = {v: [] for v in variants}
    for sd in seeds:
        cb = train_codebook(train, k, seed=sd, backend=backend)
        for method, sig in variants:
            enc = build_encoder(method, cb, **encoder_options(method, sigma_scale=sig, **encoder))
            with torch.inference_mode():
                _, idx = KeyframeDatabase(enc(xm, mm)).search(enc(xq, mq), 1)
            top = m[idx[:, 0].numpy()]
            out[(method, sig)].append(float((np.abs(top - q) == gap // 2).mean()))
    return {v: float(np.mean(r)) for v, r in out.items()}


def pick(scores: dict, tie: float = 0.0) -> Any:
    """The key with the highest score; within ``tie`` of the best, the earliest in insertion order."""
    best = max(scores.values())
    return next(k for k, v in scores.items() if v >= best - tie)
