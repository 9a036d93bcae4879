"""Encoding throughput: VLAD, RNN-VLAD, SSA-VLAD vs a numpy + faiss one-image-at-a-time baseline.

    python eval/bench_encode.py [--device cpu|cuda] [--ks 64 256] [--n 1000] [--batch 64] [--reps 5]

Prints images/s of each encoder, its speed-up over the baseline measured in the same run, and its share
of the FLOP bound (4*N*K*D FLOPs per image: the distance GEMM plus a dense aggregation GEMM, at the
matmul peak measured in the same run).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from ssavlad_torch.codebook import Codebook
from ssavlad_torch.encoders import RNNVLAD, SSAVLAD, VLAD


def baseline_vlad(x: np.ndarray, centers: np.ndarray, index) -> np.ndarray:
    """Hard VLAD of one image as it is commonly written: faiss nearest center, then a numpy sum of
    residuals per center, signed sqrt, L2. This is THE baseline the floors refer to."""
    _, idx = index.search(x, 1)
    idx = idx[:, 0]
    K, D = centers.shape
    V = np.zeros((K, D), np.float32)
    for i in range(K):
        sel = idx == i
        if sel.any():
            V[i] = (x[sel] - centers[i]).sum(0)
    V = np.sign(V) * np.sqrt(np.abs(V))
    v = V.ravel()
    return v / max(float(np.linalg.norm(v)), 1e-12)


def scatter_vlad(x: np.ndarray, centers: np.ndarray, index) -> np.ndarray:
    """A stronger per-image reference: the same, with the per-center loop replaced by np.add.at."""
    _, idx = index.search(x, 1)
    idx = idx[:, 0]
    K, D = centers.shape
    V = np.zeros((K, D), np.float32)
    np.add.at(V, idx, x)
    V -= np.bincount(idx, minlength=K)[:, None].astype(np.float32) * centers
    V = np.sign(V) * np.sqrt(np.abs(V))
    v = V.ravel()
    return v / max(float(np.linalg.norm(v)), 1e-12)


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def timeit(fn, reps: int, device: torch.device) -> float:
    fn()
    sync(device)
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        sync(device)
        best = min(best, time.perf_counter() - t)
    return best


def main() -> None:
    import faiss

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--ks", type=int, nargs="+", default=[64, 256])
    ap.add_argument("--n", type=int, default=1000, help="descriptors per image")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--compile", action="store_true",
                    help="also time torch.compile'd encoders (inductor, check_inputs=False: one graph)")
    args = ap.parse_args()
    dev = torch.device(args.device)
    B, N, D = args.batch, args.n, 128
    g = torch.Generator().manual_seed(0)
    # SIFT-like data: non-negative, norm ~512
    x = torch.rand(B, N, D, generator=g) ** 3
    x = x / x.norm(dim=-1, keepdim=True) * 512
    print(f"device={dev} torch={torch.__version__} threads={torch.get_num_threads()} "
          f"B={B} N={N} D={D} float32")
    for K in args.ks:
        centers = x.reshape(-1, D)[torch.randperm(B * N, generator=g)[:K]].clone()
        cb = Codebook(centers).fit_stats(x.reshape(-1, D)[:20000])
        xs = x.to(dev)
        mask = torch.ones(B, N, dtype=torch.bool, device=dev)
        # matmul peak for the FLOP bound, same shapes as the distance GEMM
        a, ct = xs.reshape(B * N, D), centers.to(dev).T.contiguous()
        t_mm = timeit(lambda: a @ ct, args.reps, dev)
        peak = 2 * B * N * K * D / t_mm
        bound = peak / (4 * N * K * D)
        # baseline: one image at a time, numpy + faiss
        xn, cn = x.numpy(), centers.numpy()
        index = faiss.IndexFlatL2(D)
        index.add(cn)
        t_base = timeit(lambda: [baseline_vlad(xn[b], cn, index) for b in range(B)], args.reps,
                        torch.device("cpu"))
        t_scat = timeit(lambda: [scatter_vlad(xn[b], cn, index) for b in range(B)], args.reps,
                        torch.device("cpu"))
        base, scat = B / t_base, B / t_scat
        print(f"\nK={K}: matmul peak {peak / 1e9:.0f} GFLOP/s -> FLOP bound {bound:.0f} img/s; "
              f"baseline (numpy+faiss, per image) {base:.0f} img/s; np.add.at variant {scat:.0f} img/s")
        encs = {
            "VLAD": VLAD(cb),
            "RNN-VLAD (r=3)": RNNVLAD(cb, r=3),
            "SSA-VLAD (sigma auto)": SSAVLAD(cb),
        }
        if args.compile:
            for name, cls in (("VLAD", VLAD), ("RNN-VLAD (r=3)", RNNVLAD),
                              ("SSA-VLAD (sigma auto)", SSAVLAD)):
                encs[name + " compiled"] = torch.compile(cls(cb, check_inputs=False).to(dev), fullgraph=True)
        ref = torch.from_numpy(np.stack([baseline_vlad(xn[b], cn, index) for b in range(B)]))
        for name, enc in encs.items():
            enc = enc.to(dev)
            with torch.inference_mode():
                t = timeit(lambda: enc(xs, mask), args.reps, dev)
                if name == "VLAD":
                    err = float((enc(xs, mask).cpu() - ref).abs().max())
            ips = B / t
            extra = f"  (max |diff| vs baseline {err:.1e})" if name == "VLAD" else ""
            if name.endswith("compiled"):
                with torch.inference_mode():
                    extra = (f"  (max |diff| vs eager "
                             f"{float((enc(xs, mask) - encs[name[:-9]](xs, mask)).abs().max()):.1e})")
            print(f"  {name:24s} {ips:8.0f} img/s  {ips / base:5.2f}x baseline  "
                  f"{ips / scat:5.2f}x np.add.at  {ips / bound:5.1%} of FLOP bound{extra}")


if __name__ == "__main__":
    main()
