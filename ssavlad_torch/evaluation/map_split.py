"""Settings chosen on the map alone: a split of the reference (map) traversal into a pseudo-map and
pseudo-queries, so no test query is looked at when a feature setting, a sigma or a re-ranking weight
is picked.

The split (fixed before any test query was scored): with a ``gap`` g and a ``shift`` s, the map
frames ``s, s + g, s + 2g, ...`` are the pseudo-map, the frames half way between two of them the
pseudo-queries; a pseudo-query is matched correctly when its top match is one of the two pseudo-map
frames around it (``g/2`` frames away). ``g = 2`` (adjacent frames) saturates at recall 1 on
Corridor for every setting, so the default is ``g = 4``. The codebook is trained on the pseudo-map
only. ``shifts=True`` pools the ``g`` shifts ``s = 0 .. g-1``, so every map frame is a pseudo-query
once per gap (111 instead of 27 pseudo-queries at g = 4: less noise).

**The sigma rule "map-split"** (:func:`map_split_sigma`, ``encoder.sigma_rule: map-split``): SSA-VLAD's
sigma scale is the candidate with the highest pooled pseudo-query recall@1 over the gaps
:data:`SIGMA_GAPS` (4, 6, 8: a viewpoint change of 2 to 4 frames, the size of the ±2-frame tolerance
and beyond), all shifts, and the given codebook seeds. Candidates within ``tie`` (0.005) of the best
count as equal, and of those the one nearest (in log scale) to the library default
:data:`SIGMA_PRIOR` (0.25) wins: the map has to show a difference before the default is left.
This rule was written before it was run on Corridor's map; the test queries play no part in it.

>>> split_indices(9, 4)
(array([0, 4, 8]), array([2, 6]))
>>> split_indices(9, 4, shift=1)
(array([1, 5]), array([3]))
>>> pick_near_prior({0.1: 0.90, 0.25: 0.897, 1.0: 0.5}, prior=0.25, tie=0.005)
0.25
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np
import torch

from ..codebook import train_codebook
from ..encoders import build_encoder, encode_multi, encoder_options
from ..features import pad_descriptors
from ..retrieval import KeyframeDatabase

__all__ = ["split_indices", "map_split_recall", "map_split_sigma", "pick", "pick_near_prior",
           "SIGMA_GAPS", "SIGMA_PRIOR"]

SIGMA_GAPS = (4, 6, 8)
SIGMA_PRIOR = 0.25


def split_indices(n: int, gap: int = 4, shift: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(pseudo-map, pseudo-query) frame indices of an ``n``-frame map traversal (``gap`` even,
    ``0 <= shift < gap``)."""
    if gap < 2 or gap % 2:
        raise ValueError(f"gap: expected an even number >= 2, got {gap}")
    if not 0 <= shift < gap:
        raise ValueError(f"shift: expected 0 <= shift < gap={gap}, got {shift}")
    m = np.arange(shift, n, gap)
    return m, (m[:-1] + gap // 2 if len(m) else m)


def _splits(n: int, gaps: Sequence[int], shifts: bool) -> list[tuple[int, np.ndarray, np.ndarray]]:
    out = []
    for g in gaps:
        for s in range(g if shifts else 1):
            m, q = split_indices(n, g, s)
            if len(q):
                out.append((g, m, q))
    return out


def map_split_recall(descriptors: Sequence[np.ndarray], variants: Sequence[tuple[str, float | None]], *,
                     k: int, seeds: Sequence[int], encoder: dict[str, Any], backend: str = "faiss",
                     gap: int | Sequence[int] = 4, shifts: bool = False) -> dict[tuple[str, float | None], float]:
    """Recall@1 on the map split (module docstring) of each ``(method, sigma_scale)`` variant.

    Args:
        descriptors: the map traversal's per-image descriptors (N_i, D), in frame order.
        variants: ``(method, sigma_scale)`` pairs (``sigma_scale`` ``None`` except for SSA-VLAD).
        k, seeds: codebook size and the codebook seeds averaged over.
        gap: the split's spacing, or several (their pseudo-queries pooled).
        shifts: pool every shift of each gap (module docstring).
        encoder: the sweep's flat encoder options (``power``, ``intra``, ...).

    Returns:
        variant -> recall@1 over all pseudo-queries, mean over ``seeds``.
    """
    gaps = [gap] if isinstance(gap, int) else list(gap)
    x, mask = pad_descriptors(list(descriptors))
    out: dict[tuple[str, float | None], list[float]] = {v: [] for v in variants}
    for sd in seeds:
        hits, total = np.zeros(len(variants)), 0
        for g, m, q in _splits(len(descriptors), gaps, shifts):
            cb = train_codebook(np.concatenate([descriptors[i] for i in m]), k, seed=sd, backend=backend)
            encs = [build_encoder(meth, cb, **encoder_options(meth, sigma_scale=sig, **encoder))
                    for meth, sig in variants]
            with torch.inference_mode():  # one distance pass for every variant
                vecs = encode_multi(x, mask, cb.centers, [e.assignment() for e in encs],
                                    **encs[0].norm_kwargs())
            for j, v in enumerate(vecs):
                _, idx = KeyframeDatabase(v.vlad[m]).search(v.vlad[q], 1)
                hits[j] += int((np.abs(m[idx[:, 0].numpy()] - q) == g // 2).sum())
            total += len(q)
        for j, v in enumerate(variants):
            out[v].append(hits[j] / max(total, 1))
    return {v: float(np.mean(r)) for v, r in out.items()}


def pick(scores: dict, tie: float = 0.0) -> Any:
    """The key with the highest score; within ``tie`` of the best, the earliest in insertion order."""
    best = max(scores.values())
    return next(k for k, v in scores.items() if v >= best - tie)


def pick_near_prior(scores: dict[float, float], *, prior: float = SIGMA_PRIOR, tie: float = 0.005) -> float:
    """The sigma scale with the highest score; of those within ``tie`` of the best, the one nearest
    ``prior`` in log scale (the earlier on an exact tie of distance)."""
    best = max(scores.values())
    near = [s for s, v in scores.items() if v >= best - tie]
    return min(near, key=lambda s: abs(math.log(s / prior)))


def map_split_sigma(descriptors: Sequence[np.ndarray], sigma_scales: Sequence[float], *, k: int,
                    seeds: Sequence[int], encoder: dict[str, Any], backend: str = "faiss",
                    gaps: Sequence[int] = SIGMA_GAPS, prior: float = SIGMA_PRIOR,
                    tie: float = 0.005) -> tuple[float, dict[float, float]]:
    """The "map-split" sigma rule (module docstring): ``(chosen sigma scale, scale -> pooled
    pseudo-query recall@1)``, from the map traversal's ``descriptors`` alone."""
    r = map_split_recall(descriptors, [("SSA-VLAD", float(s)) for s in sigma_scales], k=k, seeds=seeds,
                         encoder=encoder, backend=backend, gap=list(gaps), shifts=True)
    scores = {s: v for (_, s), v in r.items()}
    return pick_near_prior(scores, prior=prior, tie=tie), scores
