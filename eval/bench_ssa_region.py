"""SSA-VLAD's weight region on one distance chunk: the eager passes against the compiled kernel.

    python eval/bench_ssa_region.py [--k 64] [--threads 1] [--rounds 30]

On one chunk of the benchmark's shape (``bench_encode.py``: 2^21 distance entries, (32 000, 64) at
K = 64; synthetic SIFT-like descriptors, about 16 % of the entries inside a sphere), it times,
interleaved, best of ``--rounds``: a copy of the block (what each variant starts from, as the GEMM's
write), the eager kernel (``sphere_prepare`` + ``sphere_weights`` in place, the driver's path), the
regional kernel of ``SSAVLAD(compile_weights=True)`` (dynamic row dim) and the same compiled
with static shapes, and ``exp2`` alone on the block's exponent (one pass). One thread is timed by
process CPU time, more by wall time. It prints the max |difference| of the compiled W against the eager one.
"""

from __future__ import annotations

import argparse
import math
import os
import time

import torch

try:
    from bench_encode import synthetic  # run as a script
except ImportError:
    from eval.bench_encode import synthetic

from ssavlad_torch.encoders import DEFAULT_MAX_ELEMS, sphere_prepare, sphere_weights


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--k", type=int, default=64)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=30)
    args = ap.parse_args()
    from ssavlad_torch import compiling
    from ssavlad_torch.encoders.sphere_fused import sphere_weights_compiled, sphere_weights_region

    torch.set_num_threads(args.threads)
    clock = time.process_time if args.threads == 1 else time.perf_counter
    g = torch.Generator().manual_seed(0)
    K, n = args.k, 1000
    b = max(1, DEFAULT_MAX_ELEMS // (n * K))
    x = synthetic(b, n, 128, g).reshape(b * n, 128)
    C = x[torch.randperm(b * n, generator=g)[:K]]
    d2 = (torch.cdist(x, C) ** 2).view(b, n, K)
    radii = torch.quantile(d2.sqrt().view(-1, K), 0.16, dim=0)  # about 16 % attributed, as the benchmark
    mask = torch.ones(b, n, dtype=torch.bool)
    sigma = 0.25 * float(d2.amin(-1).sqrt().median())
    blk, scratch = torch.empty_like(d2), torch.empty_like(d2)
    limit = radii * radii * (1.0 + 32.0 * torch.finfo(d2.dtype).eps)
    g2 = torch.tensor((0.5 / math.log(2.0)) / sigma**2)
    static = torch.compile(sphere_weights_region, fullgraph=True, dynamic=False)
    arg = (d2.amin(-1, keepdim=True) - d2) * g2  # the exponent's range (exp2 of large arguments is slower)

    def eager():
        prep = sphere_prepare(blk.copy_(d2), radii, "drop", True, scratch)
        return sphere_weights(prep, mask, sigma, out=prep.base)[0]

    def static_shapes():
        E, f, _, _ = static(blk.copy_(d2).view(-1, K), limit, g2, mask.view(-1), False)
        return E.mul_(f)

    fns = {"copy of the block": lambda: blk.copy_(d2),
           "eager kernel": eager,
           "regional compiled (dynamic rows)":
               lambda: sphere_weights_compiled(blk.copy_(d2), mask, radii, sigma)[0],
           "compiled, static shapes": static_shapes,
           "exp2 alone (of the exponent)": lambda: torch.exp2(arg, out=scratch)}
    with torch.inference_mode():
        ref = eager().clone()
        diff = max(float((fns[k]().view_as(ref) - ref).abs().max()) for k in
                   ("regional compiled (dynamic rows)", "compiled, static shapes"))
        best = dict.fromkeys(fns, float("inf"))
        for _ in range(args.rounds):
            for k, f in fns.items():
                t = clock()
                f()
                best[k] = min(best[k], clock() - t)
    timing = "cpu" if args.threads == 1 else "wall"
    print(f"chunk ({b * n}, {K}), threads={args.threads}, best of {args.rounds} ({timing} time); load average"
          f" {os.getloadavg()[0]:.1f}; max |W compiled - W eager| {diff:.1e}; graphs compiled "
          f"{compiling.recompiles()}, fallbacks {dict(compiling.FALLBACKS)}")
    for k, v in best.items():
        print(f"  {k:34s} {v * 1e3:7.2f} ms")


if __name__ == "__main__":
    main()
