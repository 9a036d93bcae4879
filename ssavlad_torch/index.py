"""An approximate inner-product index for large maps (1e6+ keyframes): faiss ``IndexIVFFlat``.

The database vectors are partitioned by a k-means coarse quantizer into ``nlist`` cells; a query
scans only the ``nprobe`` cells whose centroids are nearest, so a search costs about
``nprobe / nlist`` of the exact one. Defaults by the usual faiss rule: ``nlist = 4 sqrt(M)``
(at least 1, at most M / 39 so every cell trains on 39+ points), ``nprobe`` given by the caller
(recall against exact search vs nprobe: ``eval/bench_index.py``, docs/benchmarks.md).

>>> import torch
>>> g = torch.Generator().manual_seed(0)
>>> x = torch.nn.functional.normalize(torch.randn(2000, 16, generator=g), dim=1)
>>> ivf = IVFIndex(x, nprobe=8)
>>> s, i = ivf.search(x[:5], 1)
>>> i.flatten().tolist()
[0, 1, 2, 3, 4]
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ._checks import check_shape

__all__ = ["IVFIndex", "default_nlist"]


def default_nlist(m: int) -> int:
    """``4 sqrt(M)`` cells, at most ``M // 39`` (faiss warns below 39 training points per cell).

    >>> default_nlist(1_000_000), default_nlist(100)
    (4000, 2)
    """
    return max(1, min(int(round(4 * math.sqrt(m))), m // 39))


class IVFIndex:
    """faiss ``IndexIVFFlat`` (inner product) over (M, F) vectors, CPU.

    Args:
        vectors: (M, F) database vectors (unit length for cosine similarity).
        nlist: coarse cells (default :func:`default_nlist`).
        nprobe: cells scanned per query (at most nlist: a larger value scans every cell).
        train_max: the coarse k-means trains on at most this many vectors (seeded sample).
        seed: that sample's and k-means' seed.
    """

    def __init__(self, vectors: torch.Tensor, *, nlist: int | None = None, nprobe: int = 16,
                 train_max: int = 256 * 4096, seed: int = 0) -> None:
        import faiss  # only this index needs it

        v = np.ascontiguousarray(torch.as_tensor(vectors).detach().cpu().numpy(), dtype=np.float32)
        m, f = check_shape(v, "vectors", ("M", "F")).values()
        self.nlist = int(nlist) if nlist is not None else default_nlist(m)
        if not 1 <= self.nlist <= m:
            raise ValueError(f"nlist: expected 1 <= nlist <= M={m}, got {self.nlist}")
        quantizer = faiss.IndexFlatIP(f)
        self._index = faiss.IndexIVFFlat(quantizer, f, self.nlist, faiss.METRIC_INNER_PRODUCT)
        self._index.cp.seed = seed
        train = v
        if m > train_max:
            train = v[np.random.default_rng(seed).choice(m, train_max, replace=False)]
        self._index.train(train)
        self._index.add(v)
        self._quantizer = quantizer  # the IVF index refers to it: keep it alive
        self.nprobe = min(int(nprobe), self.nlist)

    @property
    def nprobe(self) -> int:
        """Cells scanned per query."""
        return int(self._index.nprobe)

    @nprobe.setter
    def nprobe(self, value: int) -> None:
        if not 1 <= int(value) <= self.nlist:
            raise ValueError(f"nprobe: expected 1 <= nprobe <= nlist={self.nlist}, got {value}")
        self._index.nprobe = int(value)

    def search(self, queries: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Approximate top-k by inner product: similarity (Q, k) descending and index (Q, k) int64
        (-1 and -inf where fewer than k vectors lie in the scanned cells)."""
        q = np.ascontiguousarray(torch.as_tensor(queries).detach().cpu().numpy(), dtype=np.float32)
        s, i = self._index.search(q, k)
        return torch.from_numpy(s), torch.from_numpy(i)
