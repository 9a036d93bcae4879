"""k-means: the torch backend vs faiss.Kmeans, side by side, on all the data (no subsampling).

    python eval/bench_codebook.py [--sizes 100000 1000000] [--ks 64 256] [--iters 10] [--device cpu]

Both start from the same k-means++ centers and run the same number of Lloyd iterations (the torch
tolerance stop is off), so the times compare like for like. Seeding time is printed apart. The
objective is the sum of squared distances of every point to its nearest final center, computed the
same way for both.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from ssavlad_torch.codebook import Codebook, kmeans_plusplus, lloyd


def clustered(n: int, d: int, k_true: int, seed: int) -> torch.Tensor:
    """SIFT-like clustered data: a Gaussian mixture of k_true anisotropic blobs, non-negative."""
    g = torch.Generator().manual_seed(seed)
    centers = torch.rand(k_true, d, generator=g) * 60
    scale = torch.rand(k_true, d, generator=g) * 12 + 2
    lab = torch.randint(0, k_true, (n,), generator=g)
    x = centers[lab] + torch.randn(n, d, generator=g) * scale[lab]
    return x.clamp_min_(0)


def main() -> None:
    import faiss

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000])
    ap.add_argument("--ks", type=int, nargs="+", default=[64, 256])
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    d = 128
    print(f"torch {torch.__version__} ({torch.get_num_threads()} threads), faiss {faiss.__version__} "
          f"({faiss.omp_get_max_threads()} threads), D={d}, {args.iters} Lloyd iterations, no subsampling")
    print(f"{'N':>9} {'K':>4} | {'seed s':>7} | {'torch s':>8} {'faiss s':>8} {'ratio':>6} | "
          f"{'torch obj':>12} {'faiss obj':>12} {'obj diff':>8}")
    for n in args.sizes:
        x = clustered(n, d, 200, seed=n)
        xn = x.numpy()
        for k in args.ks:
            t = time.perf_counter()
            init = kmeans_plusplus(x[torch.randperm(n, generator=torch.Generator().manual_seed(0))[:100_000]],
                                   k, generator=torch.Generator().manual_seed(1))
            t_seed = time.perf_counter() - t
            xd = x.to(args.device)
            if args.device.startswith("cuda"):
                torch.cuda.synchronize()
            t = time.perf_counter()
            c_torch, _ = lloyd(xd, init.to(args.device), n_iter=args.iters, tol=0)
            if args.device.startswith("cuda"):
                torch.cuda.synchronize()
            t_torch = time.perf_counter() - t
            km = faiss.Kmeans(d, k, niter=args.iters, seed=1, max_points_per_centroid=n,
                              min_points_per_centroid=1)
            t = time.perf_counter()
            km.train(xn, init_centroids=init.numpy())
            t_faiss = time.perf_counter() - t
            obj_t = Codebook(c_torch.cpu()).fit_stats(x).stats["objective"]
            obj_f = Codebook(torch.from_numpy(np.array(km.centroids))).fit_stats(x).stats["objective"]
            print(f"{n:>9} {k:>4} | {t_seed:7.2f} | {t_torch:8.2f} {t_faiss:8.2f} {t_torch / t_faiss:6.2f} | "
                  f"{obj_t:12.5e} {obj_f:12.5e} {100 * (obj_t - obj_f) / obj_f:+7.3f}%", flush=True)


if __name__ == "__main__":
    main()
