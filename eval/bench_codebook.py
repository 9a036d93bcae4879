"""k-means end to end, seeding included: the torch backend vs faiss.Kmeans, on all the data.

    python eval/bench_codebook.py [--sizes 100000 1000000] [--ks 64 256] [--iters 10] [--device cpu]
        [--inits k-means|| k-means++] [--threads T]

Each torch row: a seeding (``k-means||`` or greedy ``k-means++``, on a seeded subset of about 100k
points, as ``train_codebook``'s default ``init_max_points``), then ``--iters`` Lloyd iterations on
every point (the tolerance stop off). faiss: ``faiss.Kmeans`` with its own seeding (a random sample
of k points) and the same number of iterations on every point (``max_points_per_centroid = N``).
``total`` is seeding plus iterations; ``ratio`` is torch total / faiss total, timed in the same run.
The objective is the sum of squared distances of every point to its nearest final center, computed
the same way for both.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from ssavlad_torch.codebook import Codebook
from ssavlad_torch.kmeans import initial_centers, lloyd


def clustered(n: int, d: int, k_true: int, seed: int) -> torch.Tensor:
    """SIFT-like clustered data: a Gaussian mixture of k_true anisotropic blobs, non-negative."""
    g = torch.Generator().manual_seed(seed)
    centers = torch.rand(k_true, d, generator=g) * 60
    scale = torch.rand(k_true, d, generator=g) * 12 + 2
    lab = torch.randint(0, k_true, (n,), generator=g)
    x = centers[lab] + torch.randn(n, d, generator=g) * scale[lab]
    return x.clamp_min_(0)


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def main() -> None:
    import faiss

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000])
    ap.add_argument("--ks", type=int, nargs="+", default=[64, 256])
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--inits", nargs="+", default=["k-means||", "k-means++"])
    ap.add_argument("--threads", type=int, help="torch and faiss threads (default: torch's)")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
        faiss.omp_set_num_threads(args.threads)
    d = 128
    print(f"torch {torch.__version__} ({torch.get_num_threads()} threads), faiss {faiss.__version__} "
          f"({faiss.omp_get_max_threads()} threads), D={d}, {args.iters} Lloyd iterations, no subsampling")
    print(f"{'N':>9} {'K':>4} {'seeding':>9} | {'seed s':>7} {'lloyd s':>7} {'total s':>7} | {'faiss s':>7} "
          f"{'ratio':>6} | {'torch obj':>12} {'faiss obj':>12} {'obj diff':>8}")
    for n in args.sizes:
        x = clustered(n, d, 200, seed=n)
        xn, xd = x.numpy(), x.to(args.device)
        for k in args.ks:
            km = faiss.Kmeans(d, k, niter=args.iters, seed=1, max_points_per_centroid=n,
                              min_points_per_centroid=1)
            t = time.perf_counter()
            km.train(xn)
            t_faiss = time.perf_counter() - t
            obj_f = Codebook(torch.from_numpy(np.array(km.centroids))).fit_stats(x).stats["objective"]
            for init in args.inits:
                _sync(args.device)
                t = time.perf_counter()
                gen = torch.Generator(args.device).manual_seed(1)
                c0, _ = initial_centers(xd, k, init, generator=gen, seed=1)
                _sync(args.device)
                t_seed = time.perf_counter() - t
                c_torch, _ = lloyd(xd, c0, n_iter=args.iters, tol=0)
                _sync(args.device)
                t_all = time.perf_counter() - t
                obj_t = Codebook(c_torch.cpu()).fit_stats(x).stats["objective"]
                print(f"{n:>9} {k:>4} {init:>9} | {t_seed:7.2f} {t_all - t_seed:7.2f} {t_all:7.2f} | "
                      f"{t_faiss:7.2f} {t_all / t_faiss:6.2f} | {obj_t:12.5e} {obj_f:12.5e} "
                      f"{100 * (obj_t - obj_f) / obj_f:+7.3f}%",
                      flush=True)


if __name__ == "__main__":
    main()
