"""Encoding throughput: VLAD, RNN-VLAD, SSA-VLAD vs a numpy + faiss one-image-at-a-time baseline.

    python eval/bench_encode.py [--device cpu|cuda] [--ks 64 256] [--n 1000] [--batch 64] [--reps 5]
                                [--compile] [--real DIR] [--threads T] [--cpu-time] [--residual-norm]

Prints images/s of each encoder, its speed-up over the baseline measured in the same run, and its share
of the FLOP bound (4*N*K*D FLOPs per image: the distance GEMM plus a dense aggregation GEMM, at the
matmul peak measured in the same run on one encoder chunk's GEMM shape).

``--real DIR``: instead of the synthetic SIFT-like batch, real SIFT descriptors of a Corridor-style
folder (``DIR/ref`` trains the codebook, Eq. 1 radii included; ``DIR/query`` is encoded as one padded
batch, the baseline runs on each image's unpadded descriptors). ``--cpu-time``: time by process CPU
time instead of wall time (steadier on a shared machine; with one thread both measure the same work).
The load average at the start is printed: the figures of a busy machine are not quiet figures.
``--residual-norm``: each encoder again with ``residual_norm=True`` (its cost, in the same run).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
import torch

from ssavlad_torch.codebook import Codebook, train_codebook
from ssavlad_torch.encoders import DEFAULT_MAX_ELEMS, RNNVLAD, SSAVLAD, VLAD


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


def timeit(fn, reps: int, device: torch.device, clock=time.perf_counter) -> float:
    fn()
    sync(device)
    best = float("inf")
    for _ in range(reps):
        t = clock()
        fn()
        sync(device)
        best = min(best, clock() - t)
    return best


def load_real(folder: Path) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """SIFT of ``folder/ref`` (stacked, for the codebook) and of ``folder/query`` (padded, mask)."""
    from ssavlad_torch.features import extract_folder

    ref = extract_folder(folder / "ref", progress=False)
    x, mask = extract_folder(folder / "query", progress=False).padded()
    return ref.stack(), x, mask


def synthetic(B: int, N: int, D: int, g: torch.Generator) -> torch.Tensor:
    """SIFT-like data: non-negative, norm ~512."""
    x = torch.rand(B, N, D, generator=g) ** 3
    return x / x.norm(dim=-1, keepdim=True) * 512


def main() -> None:
    import faiss

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--ks", type=int, nargs="+", default=[64, 256])
    ap.add_argument("--n", type=int, default=1000, help="descriptors per image")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--compile", action="store_true",
                    help="also time torch.compile'd encoders (inductor, check_inputs=False: one graph) and "
                         "SSA-VLAD's regional compilation (compile_weights=True)")
    ap.add_argument("--real", type=Path, default=None, help="a Corridor-style folder with ref/ and query/")
    ap.add_argument("--threads", type=int, default=None, help="torch and faiss threads (default: torch's)")
    ap.add_argument("--cpu-time", action="store_true", help="time by process CPU time, not wall time")
    ap.add_argument("--residual-norm", action="store_true", help="also each encoder with residual_norm")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
        faiss.omp_set_num_threads(args.threads)
    dev = torch.device(args.device)
    clock = time.process_time if args.cpu_time else time.perf_counter
    g = torch.Generator().manual_seed(0)
    if args.real is not None:
        train, x, mask = load_real(args.real)
        B, N, D = x.shape
        n_mean = float(mask.sum(1).float().mean())
        what = f"real SIFT of {args.real}/query (ref/ trains the codebook), mean N {n_mean:.0f}"
    else:
        B, N, D = args.batch, args.n, 128
        x = synthetic(B, N, D, g)
        mask = torch.ones(B, N, dtype=torch.bool)
        train, what = x.reshape(-1, D), "synthetic SIFT-like"
    print(f"device={dev} torch={torch.__version__} threads={torch.get_num_threads()} B={B} N={N} D={D} "
          f"float32 {what}; clock={'cpu' if args.cpu_time else 'wall'}; "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    for K in args.ks:
        if args.real is not None:
            cb = train_codebook(train, K, seed=0)  # fit_stats inside: Eq. 1 radii
        else:
            centers = train[torch.randperm(train.shape[0], generator=g)[:K]].clone()
            cb = Codebook(centers).fit_stats(train[:20000])
        bench_k(x, mask, cb, args, dev, clock)


def bench_k(x: torch.Tensor, mask: torch.Tensor, cb: Codebook, args, dev: torch.device, clock) -> None:
    """One codebook size: the matmul peak, the two per-image baselines, then every encoder."""
    import faiss

    B, N, D = x.shape
    K = cb.K
    centers = cb.centers
    xs, ms = x.to(dev), mask.to(dev)
    # matmul peak for the FLOP bound, at the shape of one chunk's distance GEMM (the encoders' chunks
    # keep their output in cache; the whole (B*N, K) product measured up to 2x slower at K = 256)
    rows = min(B, max(1, DEFAULT_MAX_ELEMS // (N * K))) * N
    a, ct = xs.reshape(B * N, D)[:rows].contiguous(), centers.to(dev).T.contiguous()
    t_mm = timeit(lambda: a @ ct, args.reps, dev, clock)
    peak = 2 * rows * K * D / t_mm
    n_mean = float(mask.sum(1).float().mean())
    bound = peak / (4 * n_mean * K * D)
    # baseline: one image at a time, numpy + faiss, on each image's real descriptors
    xn = [x[b][mask[b]].numpy() for b in range(B)]
    cn = centers.numpy()
    index = faiss.IndexFlatL2(D)
    index.add(cn)
    cpu = torch.device("cpu")
    t_base = timeit(lambda: [baseline_vlad(v, cn, index) for v in xn], args.reps, cpu, clock)
    t_scat = timeit(lambda: [scatter_vlad(v, cn, index) for v in xn], args.reps, cpu, clock)
    base, scat = B / t_base, B / t_scat
    print(f"\nK={K}: matmul peak {peak / 1e9:.0f} GFLOP/s -> FLOP bound {bound:.0f} img/s; "
          f"baseline (numpy+faiss, per image) {base:.0f} img/s; np.add.at variant {scat:.0f} img/s")
    encs = {
        "VLAD": VLAD(cb),
        "RNN-VLAD (r=3)": RNNVLAD(cb, r=3),
        "SSA-VLAD (sigma auto)": SSAVLAD(cb),
    }
    if args.residual_norm:
        encs |= {"VLAD, residual norm": VLAD(cb, residual_norm=True),
                 "RNN-VLAD, residual norm": RNNVLAD(cb, r=3, residual_norm=True),
                 "SSA-VLAD, residual norm": SSAVLAD(cb, residual_norm=True)}
    if args.compile:
        for name, cls in (("VLAD", VLAD), ("RNN-VLAD (r=3)", RNNVLAD),
                          ("SSA-VLAD (sigma auto)", SSAVLAD)):
            encs[name + " compiled"] = torch.compile(cls(cb, check_inputs=False).to(dev), fullgraph=True)
        # regional: only the weight passes compiled, the GEMMs and the checks eager
        encs["SSA-VLAD (sigma auto) regional compiled"] = SSAVLAD(cb, compile_weights=True)
    ref = torch.from_numpy(np.stack([baseline_vlad(v, cn, index) for v in xn]))
    for name, enc in encs.items():
        enc = enc.to(dev)
        with torch.inference_mode():
            if "compiled" in name:  # the first call compiles (or loads inductor's cache): its time
                t0 = time.perf_counter()
                enc(xs, ms)
                sync(dev)
                print(f"  ({name}: first call {time.perf_counter() - t0:.1f} s, compiling included)")
            t = timeit(lambda: enc(xs, ms), args.reps, dev, clock)
            if name == "VLAD":
                err = float((enc(xs, ms).cpu() - ref).abs().max())
        ips = B / t
        extra = f"  (max |diff| vs baseline {err:.1e})" if name == "VLAD" else ""
        if name.endswith("compiled"):
            with torch.inference_mode():
                eager = encs[name.split(" regional")[0] if "regional" in name else name[:-9]]
                extra = f"  (max |diff| vs eager {float((enc(xs, ms) - eager(xs, ms)).abs().max()):.1e})"
        print(f"  {name:39s} {ips:8.0f} img/s  {ips / base:5.2f}x baseline  "
              f"{ips / scat:5.2f}x np.add.at  {ips / bound:5.1%} of FLOP bound{extra}")


if __name__ == "__main__":
    main()
