"""SeqSLAM-style sequence matching (Milford & Wyeth 2012) over a query x map similarity matrix.

1. Each query's row of similarities is normalised by its own mean and standard deviation over the
   map (:func:`normalize_rows`): a per-query statistic, so nothing of any other (future) query is
   used. (SeqSLAM's original local contrast enhancement uses a window of neighbouring queries,
   future ones included; it is left out for that reason.)
2. The score of (query t, map j) is the mean of the normalised similarities along a straight line
   through the matrix, ``(t - l, j - round(v l))`` for the window's offsets ``l`` and each velocity
   ``v`` (map frames per query frame), the best velocity kept (:func:`sequence_scores`):

   - ``causal``: ``l = 0 .. L-1``, past and present queries only, usable online;
   - ``lag``: fixed lag, ``l = -L//2 .. L-1-L//2``: ``L//2`` frames of look-ahead, so the answer for
     query t is known only at t + L//2.

   A line's terms before the first query are left out (the first queries have shorter windows);
   terms off the map count as 0, the normalised similarity's expectation (so a line does not win
   by having fewer, noisier terms near the map's ends).

>>> import torch
>>> S = torch.eye(6, dtype=torch.float64)
>>> sequence_scores(S, 3, "causal").argmax(1).tolist()
[0, 1, 2, 3, 4, 5]
"""

from __future__ import annotations

from typing import Literal, Sequence

import torch

__all__ = ["normalize_rows", "sequence_scores"]


def normalize_rows(sim: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """(Q, M) similarities, each row minus its mean over the map and divided by its std (ddof 0)."""
    mu = sim.mean(1, keepdim=True)
    return (sim - mu) / sim.std(1, correction=0, keepdim=True).clamp_min(eps)


def _offsets(L: int, mode: str) -> range:
    if mode == "causal":
        return range(0, L)
    if mode == "lag":
        return range(-(L // 2), L - L // 2)
    raise ValueError(f"mode: expected 'causal' or 'lag', got {mode!r}")


def sequence_scores(sim: torch.Tensor, L: int, mode: Literal["causal", "lag"] = "causal", *,
                    velocities: Sequence[float] = (1.0,), normalize: bool = True) -> torch.Tensor:
    """Sequence scores of every (query, map frame) pair.

    Args:
        sim: (Q, M) similarities, queries in time order, map in traversal order.
        L: window length in frames (``L >= 1``; ``L = 1`` is single-frame matching).
        mode: ``"causal"`` (past only) or ``"lag"`` (``L//2`` frames of look-ahead).
        velocities: map frames per query frame tried; the best line wins.
        normalize: apply :func:`normalize_rows` first.

    Returns:
        (Q, M) scores (float64); the row's argmax is the sequence match of that query.
    """
    if sim.ndim != 2:
        raise ValueError(f"sim: expected shape (Q, M), got {tuple(sim.shape)}")
    if L < 1:
        raise ValueError(f"L: expected >= 1, got {L}")
    s = sim.to(torch.float64)
    s = normalize_rows(s) if normalize else s
    Q, M = s.shape
    best = None
    for v in velocities:
        tot, cnt = torch.zeros_like(s), torch.zeros_like(s)
        for lag in _offsets(L, mode):  # a loop over the window's few offsets, each a shifted slice
            dj = round(v * lag)
            t0, t1 = max(0, lag), min(Q, Q + lag)      # rows t with 0 <= t - lag < Q
            j0, j1 = max(0, dj), min(M, M + dj)
            if t0 >= t1:
                continue
            cnt[t0:t1] += 1
            if j0 < j1:
                tot[t0:t1, j0:j1] += s[t0 - lag:t1 - lag, j0 - dj:j1 - dj]
        score = tot / cnt.clamp_min(1)
        best = score if best is None else torch.maximum(best, score)
    return best
