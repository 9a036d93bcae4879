"""The codebook trained with each rank holding a shard of the descriptors (1e8-1e9 of them).

Every rank holds its own rows; nothing of size N ever moves. The seeding is k-means||
(:func:`~ssavlad_torch.kmeans_seeding.kmeans_parallel`: sums and gathers of the sampled candidates
only), each Lloyd iteration all-reduces one float64 buffer [K x D sums, K counts, objective]
(:func:`~ssavlad_torch.kmeans.lloyd` with ``comm``), and the Eq. 1 statistics come from one more
pass: radii by an all-reduced max, counts, objective and mean distance by sums, and the radius
quantiles and the median distance from all-reduced per-center histograms of ``bins`` bins over
``[0, r_i]`` (exact to one bin width, ``r_i / bins``; one process's :meth:`Codebook.fit_stats`
is exact).

With the same data in rank order, seed and settings, the centers equal those of one process's
``train_codebook(x, k, init="k-means||")`` for any number of ranks (float64 sums: up to rounding).
"""

from __future__ import annotations

import time
from typing import Sequence

import torch

from ..codebook import DEFAULT_QUANTILES, Codebook, warn_degenerate_radii
from ..kmeans import _nearest, lloyd
from ..kmeans_seeding import kmeans_parallel
from .comm import LOCAL, Comm

__all__ = ["train_codebook_sharded", "fit_stats_sharded"]


def train_codebook_sharded(
    x: torch.Tensor, k: int, *, comm: Comm = LOCAL, seed: int = 0, n_iter: int = 50, tol: float = 1e-4,
    init_max_points: int | None = 100_000, quantiles: Sequence[float] = DEFAULT_QUANTILES,
    chunk_elems: int = 1 << 22, bins: int = 4096, progress: bool = False, **meta: object,
) -> Codebook:
    """k-means|| seeding, Lloyd and the Eq. 1 statistics over ``comm``'s ranks.

    Args:
        x: (N_r, D) this rank's descriptors (rank order is the global row order; a rank may hold none).
        k, seed, n_iter, tol, init_max_points, quantiles, chunk_elems: as
            :func:`~ssavlad_torch.codebook.train_codebook` (``init="k-means||"``).
        bins: histogram bins per center for the radius quantiles.
        meta: extra metadata stored with the codebook (feature type, file hash, ...).

    Returns:
        The same :class:`~ssavlad_torch.codebook.Codebook` on every rank.
    """
    bad = torch.tensor([0.0 if bool(torch.isfinite(x).all()) else 1.0], device=x.device)
    if float(comm.all_reduce_max(bad)[0]) > 0:
        raise ValueError("descriptors: hold NaN or inf (on some rank)")
    t0 = time.perf_counter()
    c0 = kmeans_parallel(x, k, seed=seed, max_points=init_max_points, chunk_elems=chunk_elems, comm=comm)
    centers, info = lloyd(x, c0, n_iter=n_iter, tol=tol, chunk_elems=chunk_elems, progress=progress,
                          comm=comm)
    _, n_all = comm.offsets(x.shape[0])
    cb = Codebook(centers, meta={
        **meta, "seed": seed, "backend": "torch", "init": "k-means||", "n_iter": info["n_iter"],
        "converged": info["converged"], "n_reseeded": info["n_reseeded"],
        "objective_history": info["objective"], "train_points": n_all, "world_size": comm.world_size,
    })
    fit_stats_sharded(cb, x, comm=comm, quantiles=quantiles, chunk_elems=chunk_elems, bins=bins)
    cb.meta["train_seconds"] = time.perf_counter() - t0
    if comm.rank == 0:
        warn_degenerate_radii(cb)
    return cb


def _hist_quantile(hist: torch.Tensor, width: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    """Linear-interpolation quantiles (as ``numpy.quantile``) at 0-based order positions ``pos``
    (R, Q) of R histograms ``hist`` (R, B) with bin widths ``width`` (R,): the two order statistics
    around each position are placed uniformly within their bins, so each, and the interpolation
    between them, is within one bin width of the exact value."""
    cum = hist.cumsum(1)

    def order_stat(i: torch.Tensor) -> torch.Tensor:
        j = torch.searchsorted(cum, i.contiguous(), right=True).clamp(max=hist.shape[1] - 1)
        h = hist.gather(1, j)
        frac = ((i - (cum.gather(1, j) - h) + 0.5) / h.clamp_min(1)).clamp(0, 1)
        return width[:, None] * (j.to(torch.float64) + frac)

    lo, hi = order_stat(pos.floor()), order_stat(pos.ceil())
    return lo + (pos - pos.floor()) * (hi - lo)


@torch.no_grad()
def fit_stats_sharded(cb: Codebook, x: torch.Tensor, *, comm: Comm = LOCAL,
                      quantiles: Sequence[float] = DEFAULT_QUANTILES, chunk_elems: int = 1 << 22,
                      bins: int = 4096) -> Codebook:
    """:meth:`Codebook.fit_stats` over sharded descriptors ``x`` (N_r, D): radii, counts, objective
    and mean exact; radius quantiles and the median nearest-center distance from histograms."""
    c = cb.centers.to(device=x.device, dtype=x.dtype)
    K = cb.K
    idx, d2 = _nearest(x, c, chunk_elems)
    dist = d2.clamp_min(0).sqrt().to(torch.float64)
    counts = comm.all_reduce_sum(torch.bincount(idx, minlength=K).to(torch.float64))
    radii = comm.all_reduce_max(torch.zeros(K, dtype=torch.float64, device=x.device).scatter_reduce(
        0, idx, dist, "amax", include_self=True))
    sums = comm.all_reduce_sum(torch.stack([d2.sum(dtype=torch.float64), dist.sum()]))
    n = int(counts.sum())
    rk = radii / bins
    b = (dist / rk[idx].clamp_min(1e-300)).floor().long().clamp(0, bins - 1)
    hist = torch.bincount(idx * bins + b, minlength=K * bins).to(torch.float64)
    hist = comm.all_reduce_sum(hist).view(K, bins)
    q = torch.as_tensor(list(quantiles), dtype=torch.float64, device=x.device)
    pos = (counts - 1).clamp_min(0)[:, None] * q[None]  # (K, Q)
    rq = _hist_quantile(hist, rk, pos).minimum(radii[:, None]).T  # (Q, K)
    top = float(radii.max()) / (bins * 16)
    g = (dist / max(top, 1e-300)).floor().long().clamp(0, bins * 16 - 1)
    ghist = comm.all_reduce_sum(torch.bincount(g, minlength=bins * 16).to(torch.float64))[None]
    median = float(_hist_quantile(ghist, torch.tensor([top], dtype=torch.float64, device=x.device),
                                  torch.tensor([[0.5 * (n - 1)]], dtype=torch.float64, device=x.device)))
    empty = counts == 0
    cb.radii = radii.to(x.dtype)
    cb.counts = counts.long()
    cb.quantile_levels = q.cpu()
    cb.radius_quantiles = torch.where(empty[None], 0.0, rq).to(x.dtype)
    cb.stats = {"objective": float(sums[0]), "n_descriptors": n, "nn_dist_median": median,
                "nn_dist_mean": float(sums[1]) / max(n, 1), "empty_clusters": int(empty.sum())}
    cb.meta.update({"n_descriptors": n, "radius_quantiles": f"histogram, {bins} bins per center"})
    return cb
