"""Dense spatial re-ranking: a retrieval shortlist re-sorted by comparing the query's and each
candidate's dense descriptor grids cell by cell, allowing a small shift.

The map and the queries are two traversals of one camera route, so a query and its right map frame
are roughly aligned views: the same structure lies near the same image position. Sparse geometric
verification (:mod:`~ssavlad_torch.rerank`) needs enough DoG matches for RANSAC, which small
frames of a second traversal do not give; the dense grid that the retrieval descriptors are built
from (:mod:`~ssavlad_torch.features.dense`) describes every image position at every patch size, so
it can be compared position by position without any matching or model fitting.

**The score** of a query ``a`` against a candidate ``b`` (both dense grids of the same image size,
RootSIFT descriptors of unit L2 norm, so a dot product is a Hellinger kernel in [0, 1]):

    score(a, b) = (1 / N) sum_l sum_(y, x) max_(|dy|, |dx| <= r_l) <a_l[y, x], b_l[y + dy, x + dx]>

over the patch sizes ``l`` of the grid (each its own ``ny_l x nx_l`` grid, step ``t_l`` pixels) and
every query cell ``(y, x)``; ``N`` is the number of query cells of all sizes (so every descriptor
counts once, as in the VLAD sum). Candidate cells outside the grid are left out of the max (the
unshifted cell is always inside). The shift radius is one number in pixels, ``radius_px``; on the
grid of step ``t_l`` it is ``r_l = round(radius_px / t_l)`` cells. This is the "best match within a
window" idea of Patch-NetVLAD's spatial scoring (Hausler et al. 2021) on the same route's aligned
views, without its mutual nearest neighbours (every query cell votes).

**Batched**: the pairs (query, candidate) are one batch; each query row meets the ``2 r + 1``
candidate rows around it in one matmul (:func:`window_score`), no loop over images, cells or
shifts; the batch is chunked so a block holds at most about ``max_elements`` numbers.

>>> import torch
>>> a = torch.zeros(1, 2, 3, 2); a[0, 0, 0, 0] = 1.0   # one query cell at (0, 0)
>>> b = torch.zeros(1, 2, 3, 2); b[0, 1, 1, 0] = 1.0   # the same descriptor one cell down-right
>>> window_score(a, b, 0).item(), round(window_score(a, b, 1).item() * 6, 6)   # mean over 6 cells
(0.0, 1.0)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Sequence

import numpy as np
import torch

from .features.dense import grid_keypoints
from .rerank import order_by_inliers

__all__ = ["DenseGridConfig", "GridLevel", "grid_layout", "image_grids", "window_score", "pair_scores",
           "dense_rerank"]


@dataclass(frozen=True)
class DenseGridConfig:
    """Dense spatial re-ranking settings.

    Attributes:
        k: shortlist length re-ranked.
        radius_px: the largest shift in pixels a cell may move between query and candidate (module
            docstring). The default, 16 px (one largest patch of the corridor grid, a tenth of a
            160-pixel frame), was fixed a priori: docs/results.md, "Dense spatial re-ranking".
        max_elements: the most numbers one computed block holds (memory bound of the chunking).
    """

    k: int = 10
    radius_px: float = 16.0
    max_elements: int = 1 << 24

    def __post_init__(self) -> None:
        if self.k < 1:
            raise ValueError(f"k: expected >= 1, got {self.k}")
        if not 0 <= self.radius_px < float("inf"):
            raise ValueError(f"radius_px: expected a shift >= 0 pixels, got {self.radius_px}")


class GridLevel(NamedTuple):
    """One patch size's grid inside an image's descriptor list: rows ``start:start + ny * nx``,
    row-major, ``step`` pixels apart."""

    size: int
    step: int
    ny: int
    nx: int
    start: int


def grid_layout(height: int, width: int, sizes: Sequence[int], step: float) -> list[GridLevel]:
    """The grids of a dense descriptor list of an ``height`` x ``width`` image, in the order of
    :func:`~ssavlad_torch.features.dense.grid_keypoints` (sizes in order, row-major within a size).

    >>> [tuple(g) for g in grid_layout(120, 160, (8, 16), 0.5)]
    [(8, 4, 29, 39, 0), (16, 8, 14, 19, 1131)]
    """
    kp = grid_keypoints(height, width, sizes, step)
    out, start = [], 0
    for s in sizes:
        sel = kp[:, 2] == s
        ny, nx = len(np.unique(kp[sel, 1])), len(np.unique(kp[sel, 0]))
        if ny * nx:
            out.append(GridLevel(int(s), max(1, round(step * s)), ny, nx, start))
        start += ny * nx
    return out


def image_grids(descriptors: Sequence[np.ndarray], layout: Sequence[GridLevel], *,
                dtype: torch.dtype = torch.float32, device: torch.device | str | None = None
                ) -> list[torch.Tensor]:
    """Stack images' dense descriptor lists (each (N, D)) into one (B, ny, nx, D) tensor per level.

    Raises:
        ValueError: an image whose descriptor count is not the layout's (a capped grid or another
            image size), naming its position in the list.
    """
    n = sum(g.ny * g.nx for g in layout)
    for i, d in enumerate(descriptors):
        if len(d) != n:
            raise ValueError(f"image {i}: {len(d)} descriptors, expected the full dense grid of {n} "
                             f"(every image of one size, sift.max_keypoints 0)")
    x = torch.as_tensor(np.stack([np.asarray(d) for d in descriptors]) if len(descriptors) else
                        np.zeros((0, n, 128), np.float32), dtype=dtype, device=device)
    return [x[:, g.start:g.start + g.ny * g.nx].reshape(len(x), g.ny, g.nx, -1) for g in layout]


def _window_penalty(ny: int, nx: int, r: int, like: torch.Tensor) -> torch.Tensor:
    """(ny, nx, (2r + 1) nx): 0 where candidate row ``y + w - r`` (w = 0 .. 2r) lies in the grid and
    column ``x'`` is within ``r`` of ``x``, else ``-inf`` (:func:`window_score`'s column order)."""
    y, w, x = (torch.arange(n, device=like.device) for n in (ny, 2 * r + 1, nx))
    row_ok = (y[:, None] + w[None] - r >= 0) & (y[:, None] + w[None] - r < ny)     # (ny, W)
    col_ok = (x[:, None] - x[None]).abs() <= r                                     # (nx, nx')
    ok = row_ok[:, None, :, None] & col_ok[None, :, None, :]                       # (ny, nx, W, nx')
    return like.new_zeros(ok.shape).masked_fill(~ok, -torch.inf).reshape(ny, nx, -1)


def window_score(a: torch.Tensor, b: torch.Tensor, r: int) -> torch.Tensor:
    """(P,) sum over the query cells of ``a`` (P, ny, nx, D) of the best dot product with ``b``'s
    (P, ny, nx, D) cells within ``r`` cells (Chebyshev), divided by ``ny * nx``: one level's term
    of the module docstring's score, per pair.

    One matmul per query row against the ``2r + 1`` candidate rows around it (zero rows padded
    outside the grid, then masked): ``S[p, y, x, w nx + x'] = <a[y, x], b[y + w - r, x']>``, the
    columns outside the window set to ``-inf`` before the max. No loop in Python.
    """
    p, ny, nx, d = a.shape
    wide = 2 * r + 1
    rows = torch.nn.functional.pad(b, (0, 0, 0, 0, r, r)).unfold(1, wide, 1)     # (P, ny, nx, D, W)
    rows = rows.permute(0, 1, 3, 4, 2).reshape(p, ny, d, wide * nx)             # (P, ny, D, W nx)
    s = a @ rows + _window_penalty(ny, nx, r, a)                                 # (P, ny, nx, W nx)
    return s.amax(-1).mean((1, 2))


def pair_scores(queries: Sequence[torch.Tensor], database: Sequence[torch.Tensor], qi: np.ndarray,
                dj: np.ndarray, layout: Sequence[GridLevel], config: DenseGridConfig | None = None
                ) -> torch.Tensor:
    """The dense score (module docstring) of the pairs ``(queries[qi[p]], database[dj[p]])``.

    Args:
        queries, database: :func:`image_grids` of the query and the map images (same layout).
        qi, dj: (P,) query and map image indices of the pairs.
        layout: the grids' :func:`grid_layout`.

    Returns:
        (P,) scores, in the grids' dtype.
    """
    config = config or DenseGridConfig()
    qi = torch.as_tensor(np.asarray(qi), dtype=torch.long)
    dj = torch.as_tensor(np.asarray(dj), dtype=torch.long)
    cells = sum(g.ny * g.nx for g in layout)
    out = queries[0].new_zeros(len(qi)) if queries else torch.zeros(len(qi))
    for g, qa, db in zip(layout, queries, database):
        r, dim = int(round(config.radius_px / g.step)), qa.shape[-1]
        wide = (2 * r + 1) * g.nx
        per_pair = g.ny * g.nx * dim * 2 + g.ny * dim * wide * 2 + g.ny * g.nx * wide   # a, b, rows, s
        chunk = max(1, config.max_elements // per_pair)
        for c in range(0, len(qi), chunk):
            out[c:c + chunk] += window_score(qa[qi[c:c + chunk]], db[dj[c:c + chunk]], r) * (g.ny * g.nx)
    return out / max(1, cells)


def dense_rerank(index: np.ndarray, queries: Sequence[torch.Tensor], database: Sequence[torch.Tensor],
                 layout: Sequence[GridLevel], config: DenseGridConfig | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Score the first ``config.k`` entries of each query's shortlist ``index`` (Q, n) and re-sort
    them by the dense score alone, descending (stable: ties keep the retrieval order).

    Returns:
        the re-ranked index (Q, n) (entries after ``k`` unchanged) and the scores (Q, min(k, n)).
    """
    config = config or DenseGridConfig()
    index = np.asarray(index)
    nq = len(queries[0]) if queries else 0
    if index.ndim != 2 or len(index) != nq:
        raise ValueError(f"index: expected shape (Q={nq}, n), got {index.shape}")
    k = min(config.k, index.shape[1])
    qi = np.repeat(np.arange(len(index)), k)
    sc = pair_scores(queries, database, qi, index[:, :k].reshape(-1), layout, config)
    sc = sc.cpu().numpy().reshape(len(index), k)
    out = index.copy()
    out[:, :k] = order_by_inliers(index[:, :k], sc)
    return out, sc
