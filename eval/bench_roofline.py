"""The machine's roofline: peak GEMM FLOP/s and memory bandwidth, as torch reaches them here.

    python eval/bench_roofline.py [--device cpu|cuda] [--threads N] [--json out.json]

- GEMM: ``torch.mm`` of two n x n matrices (n = 2048 on CPU, 8192 on CUDA), 2 n^3 FLOP, float32
  and float64; best of ``--reps``.
- Bandwidth: ``copy_`` between two 256 MB buffers (``--mb``; read + write: 2 x 256 MB per copy)
  and ``torch.add(a, b, out=c)`` (3 x 256 MB); best of ``--reps``. Both far exceed the caches.

Best-of figures: the attainable peaks that :mod:`eval.profile_sweep` divides by. On a shared
machine they are lower than the hardware's (the same load slows the stages measured against them).
"""

from __future__ import annotations

import argparse
import os
import time

import torch

from ssavlad_torch._io import atomic_write_json

__all__ = ["measure_peaks"]


def _best(fn, reps: int, device: torch.device) -> float:
    """Fastest of ``reps`` calls of ``fn`` (after one warm-up), in seconds."""
    fn()
    best = float("inf")
    for _ in range(reps):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        best = min(best, time.perf_counter() - t0)
    return best


def measure_peaks(device: torch.device | str = "cpu", reps: int = 5, mb: int = 256) -> dict:
    """Peak GEMM FLOP/s (float32, float64) and memory bandwidth (copy, add) in bytes/s on ``device``
    with torch's current thread count."""
    device = torch.device(device)
    n = 8192 if device.type == "cuda" else 2048
    out: dict = {"device": str(device), "threads": torch.get_num_threads(), "gemm_n": n,
                 "load_avg_1min": os.getloadavg()[0]}
    for dt in (torch.float32, torch.float64):
        a = torch.randn(n, n, device=device, dtype=dt)
        b = torch.randn(n, n, device=device, dtype=dt)
        c = torch.empty_like(a)
        out[f"gemm_flops_{str(dt)[6:]}"] = 2 * n**3 / _best(lambda: torch.mm(a, b, out=c), reps, device)
        del a, b, c
    numel = mb * 2**20 // 4
    a = torch.rand(numel, device=device)
    b = torch.rand(numel, device=device)
    c = torch.empty_like(a)
    nbytes = a.numel() * a.element_size()
    out["copy_bytes_per_s"] = 2 * nbytes / _best(lambda: c.copy_(a), reps, device)
    out["add_bytes_per_s"] = 3 * nbytes / _best(lambda: torch.add(a, b, out=c), reps, device)
    out["bandwidth_bytes_per_s"] = max(out["copy_bytes_per_s"], out["add_bytes_per_s"])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--mb", type=int, default=256, help="size of each bandwidth buffer, MB")
    ap.add_argument("--json")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    p = measure_peaks(args.device, args.reps, args.mb)
    print(f"{p['device']}, {p['threads']} torch threads, load average {p['load_avg_1min']:.1f}:")
    print(f"  GEMM float32 {p['gemm_flops_float32'] / 1e9:8.1f} GFLOP/s   float64 "
          f"{p['gemm_flops_float64'] / 1e9:8.1f} GFLOP/s   (n = {p['gemm_n']})")
    print(f"  memory copy  {p['copy_bytes_per_s'] / 1e9:8.1f} GB/s      add     "
          f"{p['add_bytes_per_s'] / 1e9:8.1f} GB/s")
    if args.json:
        atomic_write_json(args.json, p)


if __name__ == "__main__":
    main()
