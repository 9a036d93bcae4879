"""Where an encoder's time goes: per-op shares, passes over the (B, N, K) blocks, GEMM throughput.

    python eval/profile_encode.py [--encoders SSA-VLAD RNN-VLAD VLAD] [--k 64] [--threads 1 2]
                                  [--reps 5] [--real DIR]

For each encoder and thread count, on the benchmark's batch (``bench_encode.py``: B = 64 synthetic
SIFT-like images of N = 1000 descriptors, D = 128, float32; or ``--real DIR`` as there), it runs
``torch.profiler`` over ``--reps`` forwards and prints, per aten op, the calls per forward, how many
of them touch a (b, n, K) block (``passes``: an op whose input or output has a chunk's b*n*K
entries; views and allocations excluded), and its share of the time (a top-level op with its
children's time). It also times the chunk's two GEMMs alone (the distance
``addmm`` and the aggregation ``bmm``, best of ``--reps``) and a 2048^2 ``mm``, as GFLOP/s, so
their efficiency is stated against what this machine reaches. Profiler times include its overhead
(a few percent) and, on a shared machine, other jobs: the shares, not the milliseconds, are what
to read.
"""

from __future__ import annotations

import argparse
import os
import time
from collections import defaultdict
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

try:
    from bench_encode import load_real, synthetic  # run as a script: eval/ is the first import path
except ImportError:
    from eval.bench_encode import load_real, synthetic  # python -m eval.profile_encode

from ssavlad_torch.codebook import Codebook, train_codebook
from ssavlad_torch.encoders import DEFAULT_MAX_ELEMS, aggregation, build_encoder


def _best(fn, reps: int) -> float:
    fn()
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def gemm_rates(x: torch.Tensor, centers: torch.Tensor, reps: int) -> dict[str, float]:
    """GFLOP/s of one chunk's distance GEMM and aggregation bmm, and of a square 2048 mm."""
    B, N, D = x.shape
    K = centers.shape[0]
    b = min(B, max(1, DEFAULT_MAX_ELEMS // (N * K)))
    xc = x[:b].contiguous()
    W = torch.rand(b, N, K)
    out = torch.empty(b * N, K)
    flops = 2 * b * N * K * D
    sq = torch.rand(2048, 2048)
    return {"distance addmm": flops / _best(lambda: out.addmm_(xc.view(-1, D), centers.T, alpha=-2.0), reps),
            "aggregation bmm": flops / _best(lambda: torch.bmm(W.transpose(1, 2), xc), reps),
            "mm 2048^2": 2 * 2048**3 / _best(lambda: sq @ sq, reps)}


# views and allocations: no pass over memory
_NO_PASS = {f"aten::{n}" for n in ("view", "reshape", "_reshape_alias", "as_strided", "transpose", "t",
                                   "permute", "expand", "slice", "select", "unbind", "alias", "empty",
                                   "empty_like", "new_empty", "empty_strided", "unsqueeze", "squeeze",
                                   "detach", "lift_fresh", "_unsafe_view", "resolve_conj", "resolve_neg")}


def op_table(enc, x: torch.Tensor, mask: torch.Tensor, reps: int, block: int) -> list[tuple]:
    """(op, calls per forward, passes per forward, share of op time) sorted by share: top-level aten
    ops with their children's time; ``passes``: calls whose arguments include a (b, n, K) block."""
    with torch.inference_mode():
        enc(x, mask)
        with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
            for _ in range(reps):
                enc(x, mask)
    calls, passes, self_us = defaultdict(int), defaultdict(int), defaultdict(float)
    for ev in prof.events():
        if ev.cpu_parent is not None and ev.cpu_parent.name.startswith("aten::"):
            continue  # top-level aten ops only, with their children's time (index_add_ -> scatter_add_)
        if not ev.name.startswith("aten::") or ev.name in _NO_PASS:
            continue
        calls[ev.name] += 1
        self_us[ev.name] += ev.cpu_time_total
        sizes = [int(torch.Size(s).numel()) for s in (ev.input_shapes or []) if isinstance(s, list) and s]
        passes[ev.name] += any(n == block for n in sizes)
    total = sum(self_us.values())
    rows = [(k, calls[k] / reps, passes[k] / reps, self_us[k] / total) for k in self_us]
    return sorted(rows, key=lambda r: -r[3])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--encoders", nargs="+", default=["SSA-VLAD", "RNN-VLAD", "VLAD"])
    ap.add_argument("--k", type=int, default=64)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--real", type=Path, default=None)
    ap.add_argument("--top", type=int, default=14, help="ops listed per encoder")
    args = ap.parse_args()
    g = torch.Generator().manual_seed(0)
    if args.real is not None:
        train, x, mask = load_real(args.real)
        cb = train_codebook(train, args.k, seed=0)
    else:
        x = synthetic(64, 1000, 128, g)
        mask = torch.ones(x.shape[:2], dtype=torch.bool)
        train = x.reshape(-1, 128)
        cb = Codebook(train[torch.randperm(train.shape[0], generator=g)[: args.k]].clone()).fit_stats(
            train[:20000])
    B, N, D = x.shape
    b = min(B, max(1, DEFAULT_MAX_ELEMS // (N * args.k)))
    print(f"torch {torch.__version__}, B={B} N={N} D={D} K={args.k}, chunk {b} images; "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    for th in args.threads:
        torch.set_num_threads(th)
        rates = gemm_rates(x, cb.centers, args.reps)
        print(f"\n{th} thread(s): " + ", ".join(f"{k} {v / 1e9:.0f} GFLOP/s" for k, v in rates.items()))
        for name in args.encoders:
            opts = {"sigma": "auto"} if name == "SSA-VLAD" else {}
            enc = build_encoder(name, cb, **opts)
            with torch.inference_mode():
                t = _best(lambda: enc(x, mask), args.reps)
            gemm_s = (2 if name == "SSA-VLAD" else 1) * 2 * B * N * args.k * D / rates["distance addmm"]
            print(f"  {name}: {t * 1e3:.1f} ms per batch ({B / t:.0f} img/s); its GEMM FLOPs at the "
                  f"addmm rate would take {gemm_s * 1e3:.1f} ms ({gemm_s / t:.0%})")
            elems = DEFAULT_MAX_ELEMS if name == "SSA-VLAD" else aggregation.SPARSE_MAX_ELEMS  # their cap
            rows = op_table(enc, x, mask, args.reps, min(B, max(1, elems // (N * args.k))) * N * args.k)
            n_pass = sum(r[2] for r in rows)
            print(f"    {'op':28s} {'calls':>6s} {'passes':>6s} {'share':>6s}   "
                  f"({n_pass:.0f} passes over a block per batch)")
            for op, c, p, share in rows[: args.top]:
                print(f"    {op:28s} {c:6.0f} {p:6.0f} {share:6.1%}")


if __name__ == "__main__":
    main()
