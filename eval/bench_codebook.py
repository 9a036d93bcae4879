"""k-means end to end, seeding included: the torch backend vs faiss.Kmeans, on all the data.

    python eval/bench_codebook.py [--sizes 100000 1000000] [--ks 64 256] [--iters 10] [--device cpu]
        [--inits k-means|| k-means++] [--threads T]

Each torch row: a seeding (``k-means||`` or greedy ``k-means++``, on a seeded subset of about 100k
points, as ``train_codebook``'s default ``init_max_points``), then ``--iters`` Lloyd iterations on
every point (the tolerance stop off). faiss: ``faiss.Kmeans`` with its own seeding (a random sample
of k points) and the same number of iterations on every point (``max_points_per_centroid = N``).
``total`` is seeding plus iterations; ``ratio`` is torch total / faiss total, timed in the same run,
in wall seconds and (brackets) this process's CPU seconds, which a shared machine's load distorts
least with one thread. The objective is the sum of squared distances of every point to its nearest
final center, computed the same way for both; ``to faiss obj``: after how many torch iterations the
centers reach faiss's final objective, and the CPU time that takes (seeding + that share of Lloyd).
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


def _timed(fn, *args, device: str = "cpu", **kw):
    """fn's result, wall seconds and this process's CPU seconds (with one thread, CPU time is what a
    shared machine's load distorts least)."""
    _sync(device)
    t, c = time.perf_counter(), time.process_time()
    out = fn(*args, **kw)
    _sync(device)
    return out, time.perf_counter() - t, time.process_time() - c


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
          f"({faiss.omp_get_max_threads()} threads), D={d}, {args.iters} Lloyd iterations, no subsampling; "
          "wall s (CPU s)")
    print(f"{'N':>9} {'K':>4} {'seeding':>9} | {'seed':>12} {'lloyd':>13} {'total':>13} | {'faiss':>13} "
          f"{'ratio':>11} | {'obj diff':>8} | to faiss obj")
    for n in args.sizes:
        x = clustered(n, d, 200, seed=n)
        xn, xd = x.numpy(), x.to(args.device)
        for k in args.ks:
            km = faiss.Kmeans(d, k, niter=args.iters, seed=1, max_points_per_centroid=n,
                              min_points_per_centroid=1)
            _, f_w, f_c = _timed(km.train, xn)
            obj_f = Codebook(torch.from_numpy(np.array(km.centroids))).fit_stats(x).stats["objective"]
            for init in args.inits:
                gen = torch.Generator(args.device).manual_seed(1)
                (c0, _), s_w, s_c = _timed(initial_centers, xd, k, init, generator=gen, seed=1,
                                           device=args.device)
                (c_t, info), l_w, l_c = _timed(lloyd, xd, c0, n_iter=args.iters, tol=0, device=args.device)
                obj_t = Codebook(c_t.cpu()).fit_stats(x).stats["objective"]
                # centers after i updates reach faiss's final objective (measured at assignment i + 1)
                hist = info["objective"][1:] + [obj_t]
                i = next((j + 1 for j, v in enumerate(hist) if v <= obj_f), None)
                reach = "-" if i is None else (f"{i} it, {s_c + l_c * i / args.iters:.2f} CPU s "
                                               f"({(s_c + l_c * i / args.iters) / f_c:.2f}x)")
                print(f"{n:>9} {k:>4} {init:>9} | {s_w:5.2f} ({s_c:5.2f}) {l_w:6.2f} ({l_c:5.2f}) "
                      f"{s_w + l_w:6.2f} ({s_c + l_c:5.2f}) | {f_w:6.2f} ({f_c:5.2f}) "
                      f"{(s_w + l_w) / f_w:4.2f} ({(s_c + l_c) / f_c:4.2f}) | "
                      f"{100 * (obj_t - obj_f) / obj_f:+7.3f}% | {reach}", flush=True)


if __name__ == "__main__":
    main()
