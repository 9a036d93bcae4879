"""Would a sparse SSA-VLAD (the T nearest attributed centers per descriptor) beat the dense kernel?

    python eval/bench_sparse_ssa.py [--real DIR] [--ks 64 256] [--ts 1 2 4 8] [--reps 7] [--threads 1]

The experiment of issue 14, kept so its figures can be rerun. Per descriptor it keeps the T nearest
centers whose hypersphere holds it (T passes of ``argmin_first`` over the penalised distances), its
Eq. 3 weights renormalised over those T (exact when no descriptor lies in more than T spheres), and
aggregates them as RNN-VLAD does, by one ``index_add_`` of weighted rows per slot. It prints, for each
T, images/s against the library's dense SSA-VLAD in the same run (process CPU time, best of
``--reps``) and the largest deviation of the final unit vectors from the dense ones. Synthetic
SIFT-like data as ``bench_encode.py``, or with ``--real DIR`` the SIFT of ``DIR/query`` with a
codebook (Eq. 1 radii) trained on ``DIR/ref``.

The library keeps the dense kernel: see docs/benchmarks.md for the measured outcome.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import torch

try:
    from bench_encode import load_real, synthetic  # run as a script: eval/ is the first import path
except ImportError:
    from eval.bench_encode import load_real, synthetic  # python -m eval.bench_sparse_ssa

from ssavlad_torch.codebook import Codebook, train_codebook
from ssavlad_torch.encoders import SSAVLAD, normalize_vlad
from ssavlad_torch.encoders.aggregation import _distances
from ssavlad_torch.encoders.assignment import _big, argmin_first, sphere_prepare


def sparse_ssa(x: torch.Tensor, mask: torch.Tensor, centers: torch.Tensor, radii: torch.Tensor,
               sigma: float, T: int, max_elems: int = 1 << 21) -> torch.Tensor:
    """SSA-VLAD (sqrt + L2) of x (B, N, D) from each descriptor's T nearest attributed centers."""
    B, N, D = x.shape
    K = centers.shape[0]
    b_chunk = max(1, max_elems // (N * K))
    buf, spare = x.new_empty(2, b_chunk * N * K).unbind(0)
    gamma, outs = 0.5 / sigma**2, []
    for b0 in range(0, B, b_chunk):
        xc, mc = x[b0 : b0 + b_chunk], mask[b0 : b0 + b_chunk]
        b = xc.shape[0]
        scratch = spare[: b * N * K].view(b, N, K)
        prep = sphere_prepare(_distances(xc, centers, buf[: b * N * K].view(-1, K)), radii, "drop", True,
                              scratch)
        base, picks, vals = prep.base, [], []
        rows = torch.arange(0, base.numel(), K).view(b, N, 1)
        for t in range(T):  # the t-th nearest attributed center, then out of the way
            i = argmin_first(base, scratch)
            picks.append(i)
            vals.append(base.gather(-1, i))
            if t + 1 < T:
                base.view(-1).index_fill_(0, (i + rows).view(-1), math.inf)
        v = torch.cat(vals, -1)
        w = torch.exp(-(v - prep.shift) * gamma) * (v < _big(v.dtype) / 2).to(v.dtype)
        w = (w * (mc.unsqueeze(-1) / w.sum(-1, keepdim=True).clamp_min(1e-30))).reshape(b * N, T)
        bins = b * (K + 1)
        flat = (torch.cat(picks, -1) + (torch.arange(b) * (K + 1)).view(b, 1, 1)).reshape(b * N, T).T
        xf, Vf = xc.reshape(b * N, D), x.new_zeros(bins, D)
        for t in range(T):
            Vf.index_add_(0, flat[t].contiguous(), xf * w[:, t : t + 1])
        mass = torch.bincount(flat.reshape(-1), weights=w.T.reshape(-1), minlength=bins).to(x.dtype)
        V, mass = Vf.view(b, K + 1, D)[:, :K], mass.view(b, K + 1)[:, :K]
        outs.append(normalize_vlad(V - mass.unsqueeze(-1) * centers, mass))
    return torch.cat(outs)


def compare(x: torch.Tensor, mask: torch.Tensor, cb: Codebook, ts: list[int], reps: int, label: str) -> None:
    """Dense SSA-VLAD against sparse_ssa at each T: images/s (same run) and max deviation."""
    dense = SSAVLAD(cb)
    sigma, B = float(dense.sigma), x.shape[0]
    with torch.inference_mode():
        ref = dense(x, mask)
        dev = {T: float((sparse_ssa(x, mask, cb.centers, cb.radii, sigma, T) - ref).abs().max()) for T in ts}
        best = dict.fromkeys(["dense", *ts], math.inf)
        for _ in range(reps):  # interleaved: the same machine load for all
            t = time.process_time()
            dense(x, mask)
            best["dense"] = min(best["dense"], time.process_time() - t)
            for T in ts:
                t = time.process_time()
                sparse_ssa(x, mask, cb.centers, cb.radii, sigma, T)
                best[T] = min(best[T], time.process_time() - t)
    print(f"{label} K={cb.K}: dense {B / best['dense']:.0f} img/s")
    for T in ts:
        print(f"  T={T}: {B / best[T]:6.0f} img/s ({best['dense'] / best[T]:.2f}x dense), "
              f"max |deviation| {dev[T]:.1e}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--real", type=Path, default=None)
    ap.add_argument("--ks", type=int, nargs="+", default=[64, 256])
    ap.add_argument("--ts", type=int, nargs="+", default=[1, 2, 4, 8])
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    g = torch.Generator().manual_seed(0)
    if args.real is not None:
        train, x, mask = load_real(args.real)
    else:
        x = synthetic(64, 1000, 128, g)
        mask, train = torch.ones(64, 1000, dtype=torch.bool), x.reshape(-1, 128)
    for K in args.ks:
        if args.real is not None:
            cb = train_codebook(train, K, seed=0)
        else:
            centers = train[torch.randperm(train.shape[0], generator=g)[:K]].clone()
            cb = Codebook(centers).fit_stats(train[:20000])
        compare(x, mask, cb, args.ts, args.reps, "real" if args.real is not None else "synthetic")


if __name__ == "__main__":
    main()
