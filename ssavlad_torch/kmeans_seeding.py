"""k-means seeding: greedy k-means++ and k-means|| (scalable k-means++), single process or sharded.

- :func:`kmeans_plusplus`: greedy k-means++ (Arthur & Vassilvitskii 2007; greedy variant as in
  scikit-learn), optionally weighted. K sequential steps (inherent to k-means++); each step draws
  ``n_trials`` candidates by D^2 sampling and costs one (trials, N) GEMM plus four passes over that
  block, with the min-distances updated incrementally.
- :func:`kmeans_parallel`: k-means|| (Bahmani et al. 2012, Algorithm 2). A few rounds, each of which
  keeps every point independently with probability ``min(1, l d^2(x) / phi)`` (``l`` = oversampling
  x k, ``phi`` the current potential) and updates every point's nearest candidate in one chunked
  GEMM against the new candidates; then the candidates, weighted by how many points are nearest to
  each, are reclustered into k by weighted greedy k-means++. It reads the data ``rounds + 1`` times
  instead of k times, and its only collectives are sums and gathers, so it runs sharded
  (``comm``): every random draw is tied to a point's GLOBAL row (counter-based: block b of 2^16 rows
  draws from its own generator), so any sharding gives the same centers as one process.

>>> x = torch.tensor([[0.0], [0.2], [10.0], [10.2]])
>>> kmeans_plusplus(x, 2, generator=torch.Generator().manual_seed(0)).shape
torch.Size([2, 1])
>>> sorted(int(v // 5) for v in kmeans_parallel(x, 2, seed=0).flatten())   # one center per group
[0, 2]
"""

from __future__ import annotations

import hashlib
import math

import torch

from .distributed.comm import LOCAL, Comm

__all__ = ["kmeans_plusplus", "kmeans_parallel", "counter_uniforms"]

_BLOCK = 1 << 16  # rows per counter-based random block


def _mix(seed: int, stream: str, block: int) -> int:
    """A 63-bit generator seed for (seed, stream, block): independent streams, no arithmetic clash."""
    h = hashlib.blake2b(f"{int(seed)}:{stream}:{int(block)}".encode(), digest_size=8).digest()
    return int.from_bytes(h, "little") >> 1


def counter_uniforms(seed: int, stream: str, start: int, n: int, device: torch.device | str = "cpu",
                     ) -> torch.Tensor:
    """(n,) float64 uniforms in [0, 1) for the GLOBAL rows ``[start, start + n)``: the same value for
    a row whatever the shard that asks (blocks of 2^16 rows, each from its own seeded generator).

    >>> a = counter_uniforms(0, "s", 0, 10)
    >>> torch.equal(a[3:7], counter_uniforms(0, "s", 3, 4))
    True
    """
    out = torch.empty(int(n), dtype=torch.float64, device=device)
    if n == 0:
        return out
    for b in range(start // _BLOCK, (start + n - 1) // _BLOCK + 1):
        g = torch.Generator(device=device).manual_seed(_mix(seed, stream, b))
        u = torch.rand(_BLOCK, generator=g, dtype=torch.float64, device=device)
        lo, hi = max(start, b * _BLOCK), min(start + n, (b + 1) * _BLOCK)
        out[lo - start : hi - start] = u[lo - b * _BLOCK : hi - b * _BLOCK]
    return out


@torch.no_grad()
def kmeans_plusplus(
    x: torch.Tensor, k: int, *, generator: torch.Generator, n_trials: int | None = None,
    weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """Greedy k-means++ seeding: each new center is the best, by the resulting (weighted) potential,
    of ``n_trials`` candidates sampled with probability proportional to ``w(x) d^2(x)``, ``d`` the
    distance to the nearest center so far.

    Args:
        x: (N, D) points.
        k: number of centers, ``k <= N``.
        generator: the random source (on x's device), which makes the result deterministic.
        n_trials: candidates per step; default ``2 + floor(log k)``.
        weights: (N,) non-negative point weights (k-means||'s reclustering), or None (all 1).

    Returns:
        (k, D) initial centers (rows of ``x``).
    """
    n = x.shape[0]
    if k > n:
        raise ValueError(f"kmeans_plusplus: k={k} centers need at least k points, got {n}")
    n_trials = n_trials or 2 + int(math.log(k))
    dev = generator.device
    if weights is None:
        first = int(torch.randint(n, (1,), generator=generator, device=dev))
    else:
        first = int(torch.multinomial(weights.to(x.dtype), 1, generator=generator))
    idx = [first]
    x_sq = (x * x).sum(1)
    xT = x.T.contiguous()  # (D, N): each step's block is (trials, N), reduced along contiguous rows
    closest = (torch.addmm(x_sq, x[first : first + 1], xT, alpha=-2).squeeze(0) + x_sq[first]).clamp_min_(0)
    w = None if weights is None else weights.to(x.dtype)
    buf = torch.empty(n_trials, n, dtype=x.dtype, device=x.device)
    for _ in range(1, k):
        p = closest if w is None else closest * w
        total = p.sum()
        if total <= 0:  # fewer distinct points than k: any point will do
            cand = torch.randint(n, (n_trials,), generator=generator, device=dev)
        else:
            cand = torch.multinomial(p / total, n_trials, replacement=True, generator=generator)
        # |x - c|^2 = |c|^2 - 2 c.x + |x|^2, then the min with the current distances: 4 passes
        torch.addmm(x_sq[cand].unsqueeze(1), x[cand], xT, alpha=-2, out=buf)
        buf.add_(x_sq)
        torch.minimum(buf, closest, out=buf)
        buf.clamp_min_(0)
        pot = buf.sum(1) if w is None else buf @ w
        best = int(pot.argmin())
        idx.append(int(cand[best]))
        closest = buf[best].clone()
    return x[torch.tensor(idx, device=x.device)].clone()


def _update_nearest(x: torch.Tensor, x_sq: torch.Tensor, new: torch.Tensor, base: int,
                    closest: torch.Tensor, nearest: torch.Tensor, chunk_elems: int) -> None:
    """Lower ``closest`` (N,) squared distances to ``new`` (m, D) candidates where nearer, and set
    ``nearest`` (N,) to their candidate numbers (``base`` + row), in place, chunked over rows."""
    if new.shape[0] == 0 or x.shape[0] == 0:
        return
    half = 0.5 * (new * new).sum(1)
    nT = new.T.contiguous()
    rows = max(256, chunk_elems // new.shape[0])
    for s in range(0, x.shape[0], rows):
        mn, i = torch.addmm(half, x[s : s + rows], nT, alpha=-1).min(1)
        d2 = (x_sq[s : s + rows] + 2 * mn).clamp_min_(0)
        better = d2 < closest[s : s + rows]
        closest[s : s + rows] = torch.where(better, d2, closest[s : s + rows])
        nearest[s : s + rows] = torch.where(better, i + base, nearest[s : s + rows])


@torch.no_grad()
def kmeans_parallel(
    x: torch.Tensor, k: int, *, seed: int = 0, rounds: int = 5, oversampling: float = 2.0,
    max_points: int | None = None, n_trials: int | None = None, chunk_elems: int = 1 << 22,
    comm: Comm = LOCAL,
) -> torch.Tensor:
    """k-means|| seeding (Bahmani et al. 2012) of the points ``x``, sharded over ``comm``'s ranks.

    Args:
        x: (N_r, D) this rank's rows (global rows in rank order; any rank may hold none).
        k: number of centers.
        seed: the random seed (with the global row numbers, it fixes every draw).
        rounds: sampling rounds; each adds about ``oversampling * k`` candidates.
        oversampling: ``l / k``.
        max_points: seed from a Bernoulli subsample of about this many points (each kept with
            probability ``max_points / N``, a counter-based draw), or None: all.
        n_trials: greedy trials of the reclustering (:func:`kmeans_plusplus`).
        chunk_elems: distance-block elements (memory bound).
        comm: the ranks (:data:`~ssavlad_torch.distributed.comm.LOCAL`: one process).

    Returns:
        (k, D) centers, rows of the data, the same on every rank. When the candidates are fewer than
        k (fewer distinct points than k), they repeat; Lloyd then re-seeds the empty clusters.
    """
    c, w = _candidates(x, k, seed, rounds, oversampling, max_points, chunk_elems, comm)
    m = c.shape[0]
    if m < k:
        return c[torch.arange(k, device=c.device) % m].clone()
    gen = torch.Generator(device=c.device).manual_seed(_mix(seed, "recluster", 0))
    return kmeans_plusplus(c, k, generator=gen, n_trials=n_trials, weights=w.clamp_min(1e-12))


def _candidates(x: torch.Tensor, k: int, seed: int, rounds: int, oversampling: float, max_points: int | None,
                chunk_elems: int, comm: Comm) -> tuple[torch.Tensor, torch.Tensor]:
    """k-means||'s sampling rounds: the (m, D) candidates (global row order within each round) and
    their (m,) float64 weights (the number of pool points nearest to each)."""
    dev = x.device
    start, n_all = comm.offsets(x.shape[0])
    if n_all < k:
        raise ValueError(f"kmeans_parallel: k={k} centers need at least k points, got {n_all}")
    if max_points is not None and n_all > max_points:  # the seeding pool, the same for any sharding
        keep = counter_uniforms(seed, "pool", start, x.shape[0], dev) < max_points / n_all
        x = x[keep]
        start, n_all = comm.offsets(x.shape[0])
    n = x.shape[0]
    x_sq = (x * x).sum(1)
    g0 = int(torch.randint(n_all, (1,), generator=torch.Generator().manual_seed(_mix(seed, "first", 0))))
    cands = [comm.all_gather_rows(x[g0 - start : g0 - start + 1] if start <= g0 < start + n else x[:0])]
    closest = torch.full((n,), math.inf, dtype=x.dtype, device=dev)
    nearest = torch.zeros(n, dtype=torch.long, device=dev)
    _update_nearest(x, x_sq, cands[0], 0, closest, nearest, chunk_elems)
    m = 1
    for r in range(rounds):
        phi = float(comm.all_reduce_sum(closest.sum(dtype=torch.float64).reshape(1)))
        if phi <= 0:  # every point is a candidate already
            break
        u = counter_uniforms(seed, f"round{r}", start, n, dev)  # kept with probability min(1, l d^2 / phi)
        new = comm.all_gather_rows(x[u * phi < oversampling * k * closest.to(torch.float64)])
        _update_nearest(x, x_sq, new, m, closest, nearest, chunk_elems)
        cands.append(new)
        m += new.shape[0]
    w = comm.all_reduce_sum(torch.bincount(nearest, minlength=m).to(torch.float64))
    return torch.cat(cands), w
