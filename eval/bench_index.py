"""Retrieval for large maps: the faiss IVF index (``KeyframeDatabase(backend="ivf")``) against exact
search, recall and speed.

    python eval/bench_index.py [--m 200000] [--dim 256] [--queries 2000] [--nprobe 1 4 16 64]
        [--noise 0.15]

Synthetic map: M unit descriptors along a random walk on the sphere (consecutive keyframes look
alike, as along a robot's path) in 64 separate corridors; queries are keyframes plus Gaussian noise
of norm about ``--noise``, renormalised. ``recall@1``: the fraction of queries whose IVF top-1 is
the exact top-1; ``recall@10``: the mean overlap of the IVF and exact top-10 lists. Times are per
query batch, the exact search by :class:`~ssavlad_torch.retrieval.KeyframeDatabase` (chunked matmul
+ topk).
"""

from __future__ import annotations

import argparse
import time

import torch

from ssavlad_torch.index import default_nlist
from ssavlad_torch.retrieval import KeyframeDatabase


def walk_map(m: int, dim: int, seed: int) -> torch.Tensor:
    """(m, dim) unit vectors: 64 random walks of m / 64 steps each."""
    g = torch.Generator().manual_seed(seed)
    starts = torch.randn(64, 1, dim, generator=g)
    steps = 0.15 * torch.randn(64, m // 64, dim, generator=g)
    return torch.nn.functional.normalize((starts + steps.cumsum(1)).reshape(-1, dim), dim=1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--m", type=int, default=200_000)
    ap.add_argument("--dim", type=int, default=256)
    ap.add_argument("--queries", type=int, default=2000)
    ap.add_argument("--nprobe", type=int, nargs="+", default=[1, 4, 16, 64])
    ap.add_argument("--noise", type=float, default=0.15, help="query noise norm (unit descriptors)")
    args = ap.parse_args()
    db = walk_map(args.m, args.dim, 0)
    m = db.shape[0]
    g = torch.Generator().manual_seed(1)
    pick = torch.randint(0, m, (args.queries,), generator=g)
    noise = args.noise * torch.randn(args.queries, args.dim, generator=g) / args.dim**0.5
    q = torch.nn.functional.normalize(db[pick] + noise, dim=1)
    exact = KeyframeDatabase(db)
    t = time.perf_counter()
    _, ie = exact.search(q, 10)
    t_exact = time.perf_counter() - t
    t = time.perf_counter()
    ivf = KeyframeDatabase(db, backend="ivf", nprobe=1)
    t_build = time.perf_counter() - t
    print(f"M={m} F={args.dim} Q={args.queries} nlist={default_nlist(m)} (built in {t_build:.1f} s); "
          f"exact search {t_exact:.2f} s ({args.queries / t_exact:.0f} queries/s), {torch.get_num_threads()} "
          "threads")
    print(f"{'nprobe':>6} | {'recall@1':>8} {'recall@10':>9} | {'search s':>8} {'queries/s':>9} "
          f"{'x exact':>7}")
    for nprobe in args.nprobe:
        ivf._index.nprobe = nprobe
        t = time.perf_counter()
        _, ii = ivf.search(q, 10)
        t_ivf = time.perf_counter() - t
        r1 = float((ii[:, 0] == ie[:, 0]).double().mean())
        r10 = float((ii[:, :, None] == ie[:, None, :]).any(2).double().mean())
        print(f"{nprobe:>6} | {r1:8.4f} {r10:9.4f} | {t_ivf:8.3f} {args.queries / t_ivf:9.0f} "
              f"{t_exact / t_ivf:7.1f}", flush=True)


if __name__ == "__main__":
    main()
