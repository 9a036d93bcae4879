"""k-means on tensors: greedy k-means++ seeding, batched Lloyd iterations, the faiss backend.

The clustering behind :func:`~ssavlad_torch.codebook.train_codebook`, on plain (N, D) tensors (no
codebook object here):

- :func:`initial_centers`: ``"k-means||"`` (:func:`kmeans_parallel`, a few sampling rounds),
  ``"k-means++"`` (greedy, :func:`kmeans_plusplus`), each on a seeded subset of about
  ``init_max_points`` points, ``"random"`` (k distinct points) or given centers (both seedings are
  in :mod:`ssavlad_torch.kmeans_seeding`);
- :func:`lloyd` (``backend="torch"``): batched Lloyd iterations on CPU or GPU, distances computed in
  chunks so memory stays bounded (``chunk_elems`` floats), empty clusters re-seeded at the points
  farthest from their centers, deterministic for a seed, stopped when the relative decrease of the
  objective falls below ``tol``; sharded over ranks with ``comm`` (:mod:`ssavlad_torch.distributed`);
- :func:`_faiss_kmeans` (``backend="faiss"``): ``faiss.Kmeans``. faiss silently trains on at most
  ``max_points_per_centroid * k`` points; here that cap is explicit (default: no cap) and a warning
  says when it subsamples.

>>> x = torch.tensor([[0.0], [0.2], [10.0], [10.2]])
>>> centers, info = lloyd(x, x[[0, 2]])
>>> centers, info["converged"]
(tensor([[ 0.1000],
        [10.1000]]), True)
"""

from __future__ import annotations

import logging
import warnings
from typing import Any, Literal

import numpy as np
import torch
from tqdm.auto import tqdm

from ._checks import check_shape
from .distributed.comm import LOCAL, Comm
from .kmeans_seeding import kmeans_parallel, kmeans_plusplus

__all__ = ["initial_centers", "kmeans_plusplus", "kmeans_parallel", "lloyd"]

log = logging.getLogger(__name__)


def _chunk_rows(k: int, chunk_elems: int) -> int:
    """Rows per chunk so that a (rows, k) distance block holds about ``chunk_elems`` floats."""
    return max(256, chunk_elems // max(k, 1))


@torch.no_grad()
def _nearest(
    x: torch.Tensor, centers: torch.Tensor, chunk_elems: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest center of every row: indices (N,) and exact squared distances (N,).

    The assignment uses the expansion ``|c|^2/2 - x.c`` (one GEMM per chunk); the distance to the
    chosen center is then recomputed directly, so it carries no cancellation error.
    """
    k = centers.shape[0]
    cT = centers.T.contiguous()
    half = 0.5 * (centers * centers).sum(1)
    rows = _chunk_rows(k, chunk_elems)
    idx = torch.empty(x.shape[0], dtype=torch.long, device=x.device)
    d2 = torch.empty(x.shape[0], dtype=x.dtype, device=x.device)
    for s in range(0, x.shape[0], rows):
        xc = x[s : s + rows]
        i = torch.addmm(half, xc, cT, alpha=-1).argmin(1)
        idx[s : s + rows] = i
        d2[s : s + rows] = ((xc - centers[i]) ** 2).sum(1)
    return idx, d2


@torch.no_grad()
def lloyd(
    x: torch.Tensor,
    init: torch.Tensor,
    *,
    n_iter: int = 50,
    tol: float = 1e-4,
    chunk_elems: int = 1 << 22,
    progress: bool = False,
    comm: Comm = LOCAL,
) -> tuple[torch.Tensor, dict[str, Any]]:
    """Batched Lloyd iterations from given initial centers, on one process or sharded over ranks.

    Each iteration assigns every point to its nearest center (one GEMM per chunk of rows, then a
    row-wise min) and moves each center to the mean of its points (``index_add_``; the mean divided
    in float64 and rounded to x's dtype, which equals the division in x's dtype). Sharded
    (``comm``), each rank holds rows of the data and the ranks all-reduce one float64 buffer per
    iteration: [K x D sums, K counts, objective]. A center left with no points is
    re-seeded at the point farthest from its center (:func:`_farthest`: the same points for any
    sharding), so K centers always carry data. Iterations stop after ``n_iter`` or when the
    objective decreased by less than ``tol`` (relative) in one iteration; ``tol=0`` runs all.

    Args:
        x: (N, D) points (this rank's rows), float32 or float64, any device.
        init: (K, D) initial centers (the same on every rank).
        comm: the ranks (:data:`~ssavlad_torch.distributed.comm.LOCAL`: one process).

    Returns:
        centers (K, D) and info: ``objective`` (per iteration, at assignment, float64 sums),
        ``n_iter``, ``converged``, ``n_reseeded`` (total empty-cluster re-seeds).
    """
    n, d = x.shape
    k = init.shape[0]
    check_shape(init, "init", ("K", "D"), D=d)
    c = init.to(dtype=x.dtype, device=x.device).clone()
    start, _ = comm.offsets(n)
    rows = _chunk_rows(k, chunk_elems)
    x_sq = (x * x).sum(1)
    min_d2 = torch.empty(n, dtype=x.dtype, device=x.device)
    buf = torch.empty(min(rows, n), k, dtype=x.dtype, device=x.device)
    objective: list[float] = []
    n_reseeded, converged, it = 0, False, 0
    bar = tqdm(total=n_iter, desc="k-means", unit="it", disable=not progress or comm.rank != 0, leave=False)
    for it in range(1, n_iter + 1):
        cT = c.T.contiguous()
        half = 0.5 * (c * c).sum(1)
        red = torch.zeros(k * d + k + 1, dtype=torch.float64, device=x.device)  # [sums, counts, obj]
        local = torch.zeros(k, d, dtype=x.dtype, device=x.device)
        for s in range(0, n, rows):
            xc = x[s : s + rows]
            out = buf if xc.shape[0] == buf.shape[0] else None
            mn, i = torch.addmm(half, xc, cT, alpha=-1, out=out).min(1)
            # |x - c|^2 = |x|^2 + 2 (|c|^2/2 - x.c)
            min_d2[s : s + rows] = (x_sq[s : s + rows] + 2 * mn).clamp_min_(0)
            local.index_add_(0, i, xc)
            red[k * d : k * d + k] += torch.bincount(i, minlength=k)
        # this rank's sums in x's dtype, as one process has always summed; the ranks' in float64
        red[: k * d] = local.flatten()
        red[-1] = min_d2.sum(dtype=torch.float64)
        comm.all_reduce_sum(red)
        sums = red[: k * d].view(k, d)
        counts = red[k * d : k * d + k]
        objective.append(float(red[-1]))
        c = (sums / counts.clamp_min(1).unsqueeze(1)).to(x.dtype)
        empty = torch.nonzero(counts == 0).flatten()
        if empty.numel():
            far = _farthest(x, min_d2, int(empty.numel()), start, comm)
            c[empty[: far.shape[0]]] = far
            n_reseeded += int(empty.numel())
        bar.update(1)
        bar.set_postfix(obj=f"{objective[-1]:.4g}")
        if len(objective) > 1 and tol > 0 and empty.numel() == 0:
            prev, cur = objective[-2], objective[-1]
            if prev - cur <= tol * max(abs(cur), 1e-30):
                converged = True
                break
    bar.close()
    return c, {"objective": objective, "n_iter": it, "converged": converged, "n_reseeded": n_reseeded}


def _farthest(x: torch.Tensor, d2: torch.Tensor, e: int, start: int, comm: Comm) -> torch.Tensor:
    """The (<= e, D) points with the largest ``d2`` over all ranks, farthest first, ties to the lower
    global row: each rank offers its own top e, the ranks gather them and every rank picks the same."""
    top = torch.topk(d2, min(e, d2.shape[0])).indices
    val = comm.all_gather_rows(d2[top].to(torch.float64))
    row = comm.all_gather_rows(top + start)
    pts = comm.all_gather_rows(x[top])
    order = torch.sort(row, stable=True).indices  # by row, then (stable) by distance descending
    order = order[torch.sort(val[order], descending=True, stable=True).indices]
    return pts[order[:e]]


def initial_centers(
    x: torch.Tensor,
    k: int,
    init: Literal["k-means||", "k-means++", "random"] | torch.Tensor,
    *,
    generator: torch.Generator,
    init_max_points: int | None = 100_000,
    seed: int = 0,
    chunk_elems: int = 1 << 22,
) -> tuple[torch.Tensor, str]:
    """The (k, D) starting centers of ``x`` (N, D) and the name of the rule that chose them.

    Args:
        init: ``"k-means||"`` (:func:`~ssavlad_torch.kmeans_seeding.kmeans_parallel`, from ``seed``
            and a Bernoulli subsample of about ``init_max_points`` points), ``"k-means++"``
            (greedy, from a seeded random subset of at most ``init_max_points`` points; ``None``:
            all), ``"random"`` (k distinct points), or a (k, D) tensor.
        generator: the random source (on x's device) of ``"k-means++"`` and ``"random"``.

    Returns:
        centers (k, D) and ``"k-means||"``, ``"k-means++"``, ``"random"`` or ``"given"``.
    """
    n, d = x.shape
    if isinstance(init, torch.Tensor):
        c0 = init.to(x)
        check_shape(c0, "init", ("K", "D"), K=k, D=d)
        return c0, "given"
    if init == "random":
        return x[torch.randperm(n, generator=generator, device=x.device)[:k]].clone(), "random"
    if init == "k-means||":
        return kmeans_parallel(x, k, seed=seed, max_points=init_max_points, chunk_elems=chunk_elems), init
    if init == "k-means++":
        pool = x
        if init_max_points is not None and n > init_max_points:
            pool = x[torch.randperm(n, generator=generator, device=x.device)[:init_max_points]]
            log.info("k-means++ seeds from %d of %d points (init_max_points)", init_max_points, n)
        return kmeans_plusplus(pool, k, generator=generator), "k-means++"
    raise ValueError(f"init: expected 'k-means||', 'k-means++', 'random' or a (k, D) tensor, got {init!r}")


def _faiss_kmeans(
    x: torch.Tensor, k: int, init: torch.Tensor, seed: int, n_iter: int, max_ppc: int | None
) -> tuple[torch.Tensor, dict[str, Any]]:
    """``faiss.Kmeans`` from ``init`` (k, D) on ``x`` (N, D), on at most ``max_ppc * k`` points
    (``None``: all; a warning names the subsampling). Returns centers (k, D) and an info dict like
    :func:`lloyd`'s, plus ``train_points``."""
    import faiss  # imported here: only this backend needs it

    n, d = x.shape
    xn = np.ascontiguousarray(x.detach().cpu().numpy(), dtype=np.float32)
    cap = max_ppc if max_ppc is not None else -(-n // k) + 1  # None: a cap above N, no subsampling
    if n > cap * k:
        warnings.warn(
            f"faiss k-means trains on {cap * k} of {n} points (faiss_max_points_per_centroid={cap}); "
            "radii and stats still use every point",
            stacklevel=3,
        )
    km = faiss.Kmeans(d, k, niter=n_iter, seed=seed, max_points_per_centroid=cap, min_points_per_centroid=1)
    km.train(xn, init_centroids=np.ascontiguousarray(init.detach().cpu().numpy(), dtype=np.float32))
    centers = torch.from_numpy(np.array(km.centroids)).to(device=x.device, dtype=x.dtype)
    stats = km.iteration_stats
    return centers, {
        "objective": [float(v) for v in km.obj], "n_iter": n_iter, "converged": False,
        "n_reseeded": int(sum(s.get("nsplit", 0) for s in stats)) if stats else 0,
        "train_points": min(n, cap * k),
    }
