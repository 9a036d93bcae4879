"""Settings chosen on the map alone: a split of the reference (map) traversal into a pseudo-map and
pseudo-queries, so no test query is looked at when a feature setting, a sigma or a re-ranking weight
is picked.

The split (fixed before any test query was scored): with a ``gap`` g and a ``shift`` s, the map
frames ``s, s + g, s + 2g, ...`` are the pseudo-map, the frames half way between two of them the
pseudo-queries; a pseudo-query is matched correctly when its top match is one of the two pseudo-map
frames around it (``g/2`` frames away). ``g = 2`` (adjacent frames) saturates at recall 1 on
Corridor for every setting, so the default is ``g = 4``. The codebook is trained on the pseudo-map
only. ``shifts=True`` pools the two shifts ``s = 0`` and ``s = g/2`` (the second split's pseudo-map is
about the first one's pseudo-queries): twice the pseudo-queries (54 instead of 27 at g = 4: less
noise) for twice the codebooks (every shift would cost g codebooks per gap, too slow on 2 cores).

**The sigma rule "map-split"** (:func:`map_split_sigma`, ``encoder.sigma_rule: map-split``): SSA-VLAD's
sigma scale is the candidate with the highest pooled pseudo-query recall@1 over the gaps
:data:`SIGMA_GAPS` (4, 6, 8: a viewpoint change of 2 to 4 frames, the size of the ±2-frame tolerance
and beyond), both shifts, and the given codebook seeds. Candidates within ``tie`` (0.005) of the best
count as equal, and of those the one nearest (in log scale) to the library default
:data:`SIGMA_PRIOR` (0.25) wins: the map has to show a difference before the default is left.
This rule was written before it was run on Corridor's map; the test queries play no part in it.

**The re-ranking weight** (:func:`map_split_rerank`): the fusion weight ``w`` of
:func:`~ssavlad_torch.rerank.fuse_order` (``z + w log(1 + inliers)``) is the one of
:data:`RERANK_WEIGHTS` (0: no re-ranking, ``inf``: inliers alone) with the highest pseudo-query
recall@1 after re-ranking the pseudo-queries' shortlists on the same splits; within ``tie`` of the
best the smallest weight wins (the retrieval order is kept unless the map shows that verification
helps).

>>> split_indices(9, 4)
(array([0, 4, 8]), array([2, 6]))
>>> split_indices(9, 4, shift=1)
(array([1, 5]), array([3]))
>>> pick_near_prior({0.1: 0.90, 0.25: 0.897, 1.0: 0.5}, prior=0.25, tie=0.005)
0.25
"""

from __future__ import annotations

import math
from typing import Any, Callable, Sequence

import numpy as np
import torch

from ..codebook import train_codebook
from ..encoders import build_encoder, encode_multi, encoder_options
from ..features import pad_descriptors

__all__ = ["split_indices", "split_shortlists", "map_split_recall", "map_split_sigma", "map_split_rerank",
           "runs_recall", "pick", "pick_near_prior", "SIGMA_GAPS", "SIGMA_PRIOR", "RERANK_WEIGHTS"]

SIGMA_GAPS = (4, 6, 8)
SIGMA_PRIOR = 0.25
RERANK_WEIGHTS = (0.0, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, math.inf)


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
        for s in ((0, g // 2) if shifts else (0,)):
            m, q = split_indices(n, g, s)
            if len(q):
                out.append((g, m, q))
    return out


def split_shortlists(descriptors: Sequence[np.ndarray], variants: Sequence[tuple[str, float | None]], *,
                     k: int, seed: int, encoder: dict[str, Any], backend: str = "faiss",
                     gap: int | Sequence[int] = 4, shifts: bool = False,
                     shortlist: int = 1) -> list[tuple[int, np.ndarray, np.ndarray, list]]:
    """Every split's retrieval (module docstring) for one codebook seed: per split ``(gap, pseudo-map
    frames m, pseudo-query frames q, per variant (top frames (Q, s), their normalised similarities
    z (Q, s)))``, ``s = min(shortlist, len(m))``, the top frames as map frame indices, best first;
    ``z`` each pseudo-query's similarities minus its mean over the pseudo-map, over its std."""
    from ..sequence import normalize_rows

    gaps = [gap] if isinstance(gap, int) else list(gap)
    x, mask = pad_descriptors(list(descriptors))
    out = []
    for g, m, q in _splits(len(descriptors), gaps, shifts):
        cb = train_codebook(np.concatenate([descriptors[i] for i in m]), k, seed=seed, backend=backend)
        encs = [build_encoder(meth, cb, **encoder_options(meth, sigma_scale=sig, **encoder))
                for meth, sig in variants]
        sub = np.concatenate([m, q])
        with torch.inference_mode():  # one distance pass for every variant
            vecs = encode_multi(x[sub], mask[sub], cb.centers, [e.assignment() for e in encs],
                                **encs[0].norm_kwargs())
        per = []
        for v in vecs:
            vm, vq = v.vlad[:len(m)], v.vlad[len(m):]
            z = normalize_rows((vq @ vm.T).double())
            top = z.topk(min(shortlist, len(m)), dim=1)
            per.append((m[top.indices.numpy()], top.values.numpy()))
        out.append((g, m, q, per))
    return out


def map_split_recall(descriptors: Sequence[np.ndarray], variants: Sequence[tuple[str, float | None]], *,
                     k: int, seeds: Sequence[int], encoder: dict[str, Any], backend: str = "faiss",
                     gap: int | Sequence[int] = 4,
                     shifts: bool = False) -> dict[tuple[str, float | None], float]:
    """Recall@1 on the map split (module docstring) of each ``(method, sigma_scale)`` variant.

    Args:
        descriptors: the map traversal's per-image descriptors (N_i, D), in frame order.
        variants: ``(method, sigma_scale)`` pairs (``sigma_scale`` ``None`` except for SSA-VLAD).
        k, seeds: codebook size and the codebook seeds averaged over.
        gap: the split's spacing, or several (their pseudo-queries pooled).
        shifts: pool the shifts 0 and ``g/2`` of each gap (module docstring).
        encoder: the sweep's flat encoder options (``power``, ``intra``, ...).

    Returns:
        variant -> recall@1 over all pseudo-queries, mean over ``seeds``.
    """
    out: dict[tuple[str, float | None], list[float]] = {v: [] for v in variants}
    for sd in seeds:
        runs = split_shortlists(descriptors, variants, k=k, seed=sd, encoder=encoder, backend=backend,
                                gap=gap, shifts=shifts)
        for j, v in enumerate(variants):
            out[v].append(runs_recall(runs, j))
    return {v: float(np.mean(r)) for v, r in out.items()}


def runs_recall(runs: Sequence[tuple[int, np.ndarray, np.ndarray, list]], variant: int) -> float:
    """Pseudo-query recall@1 of one variant over :func:`split_shortlists` ``runs``, pooled."""
    hits = sum(int((np.abs(per[variant][0][:, 0] - q) == g // 2).sum()) for g, _, q, per in runs)
    return hits / max(sum(len(q) for _, _, q, _ in runs), 1)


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


def map_split_rerank(runs: Sequence[tuple[int, np.ndarray, np.ndarray, list]], variant: int,
                     inliers_of: Callable[[int, int], int], *, weights: Sequence[float] = RERANK_WEIGHTS,
                     tie: float = 0.005) -> tuple[float, dict[float, float]]:
    """The re-ranking weight rule (module docstring) on :func:`split_shortlists` ``runs``.

    Args:
        runs: the splits' shortlists (``shortlist`` = the re-ranking's k).
        variant: which variant's shortlists (its index in ``split_shortlists``' ``variants``).
        inliers_of: ``(query frame, map frame) -> inlier count`` (the caller caches it).
        weights: the candidates, ascending.

    Returns:
        ``(chosen weight, weight -> pseudo-query recall@1 after re-ranking)``.
    """
    from ..rerank import fuse_order, order_by_inliers

    hits, total = np.zeros(len(weights)), 0
    for g, _, q, per in runs:
        top, z = per[variant]
        inl = np.array([[inliers_of(int(qi), int(j)) for j in row]
                        for qi, row in zip(q, top)]).reshape(top.shape)
        for n, w in enumerate(weights):
            best = (order_by_inliers(top, inl) if math.isinf(w) else fuse_order(top, z, inl, w))[:, 0]
            hits[n] += int((np.abs(best - q) == g // 2).sum())
        total += len(q)
    scores = {float(w): h / max(total, 1) for w, h in zip(weights, hits)}
    best = max(scores.values())
    return next(w for w, v in scores.items() if v >= best - tie), scores
