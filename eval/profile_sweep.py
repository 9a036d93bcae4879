"""Where the quick sweep spends its time, and how close each stage comes to the machine's roofline.

    python eval/profile_sweep.py [--config configs/quick.yaml] [--out /tmp/profile_quick] [--json f]

Three runs of the sweep, under the CLI's thread policy (``ssavlad_torch.threads``):

1. fresh (world rendering and SIFT included): each stage's seconds and share, the times used below;
2. the world, features and codebooks cached, every unit recomputed (``--force``; skip it with
   ``--no-forced``);
3. fresh again, in another folder, inside :class:`eval.op_counter.OpCounter`, which counts each
   stage's GEMM FLOPs and the bytes its torch operations read and write (the counting slows it;
   its times are not used).

The machine's peaks are measured in the same process (:func:`eval.bench_roofline.measure_peaks`).
Per stage: achieved GFLOP/s against the float32 GEMM peak, achieved GB/s against the memory
bandwidth, and the roofline efficiency ``max(flops / peak_flops, bytes / bandwidth) / seconds``:
the fraction of the stage's time that its counted work needs at the peaks. Work outside torch
(OpenCV SIFT, PNG writes, faiss, NumPy) is not counted, so those stages show no figure.
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

try:  # run as a script: eval/ is the first import path
    from bench_roofline import measure_peaks
    from op_counter import OpCounter
except ModuleNotFoundError:  # python -m eval.profile_sweep
    from eval.bench_roofline import measure_peaks
    from eval.op_counter import OpCounter
from ssavlad_torch._io import atomic_write_json
from ssavlad_torch.evaluation import sweep as sweep_mod
from ssavlad_torch.evaluation.sweep import run_sweep
from ssavlad_torch.evaluation.sweep_config import load_sweep_config
from ssavlad_torch.threads import apply_thread_policy


def show(title: str, manifest: dict, wall: float) -> None:
    t = manifest["timings_s"]
    total = manifest["total_s"]
    print(f"\n{title}: {total:.1f} s in run_sweep ({wall:.1f} s wall incl. imports)")
    for k, v in sorted(t.items(), key=lambda kv: -kv[1]):
        print(f"  {k:26s} {v:7.2f} s  {100 * v / total:5.1f}%")


def counted_run(cfg, out: Path) -> dict[str, dict[str, int]]:
    """A fresh run into ``out`` inside an :class:`OpCounter`; each stage gets the work counted since
    the previous stage ended (the sweep's stages run one after another, each closed by its timer)."""
    counts: dict[str, dict[str, int]] = {}
    counter = OpCounter()
    last = {"flops": 0, "bytes": 0}
    original = sweep_mod._Timer.add

    def add(timer, key: str, t0: float) -> None:
        original(timer, key, t0)
        c = counts.setdefault(key, {"flops": 0, "bytes": 0})
        for f in ("flops", "bytes"):
            c[f] += getattr(counter, f) - last[f]
            last[f] = getattr(counter, f)

    sweep_mod._Timer.add = add
    try:
        with counter:
            run_sweep(cfg, out, progress=False)
    finally:
        sweep_mod._Timer.add = original
    return counts


def efficiency(timings: dict[str, float], counts: dict[str, dict[str, int]], peaks: dict) -> list[dict]:
    """Per stage: seconds, counted work, achieved rates and their fractions of the peaks."""
    rows = []
    pf, pb = peaks["gemm_flops_float32"], peaks["bandwidth_bytes_per_s"]
    for stage, s in sorted(timings.items(), key=lambda kv: -kv[1]):
        c = counts.get(stage, {"flops": 0, "bytes": 0})
        counted = c["flops"] > 0 or c["bytes"] > 0
        rows.append({"stage": stage, "seconds": s, "gflop": c["flops"] / 1e9, "gbytes": c["bytes"] / 1e9,
                     "flop_frac": c["flops"] / s / pf if counted else None,
                     "bw_frac": c["bytes"] / s / pb if counted else None,
                     "roofline_eff": max(c["flops"] / pf, c["bytes"] / pb) / s if counted else None})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/quick.yaml")
    ap.add_argument("--out", default="/tmp/profile_quick")
    ap.add_argument("--threads", type=int, default=None, help="the thread budget (as ssavlad --threads)")
    ap.add_argument("--json", help="also write the figures here")
    ap.add_argument("--no-forced", action="store_true", help="skip run 2 (cached features, units recomputed)")
    args = ap.parse_args()
    plan = apply_thread_policy(args.threads)
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    cfg = load_sweep_config(args.config)
    t = time.perf_counter()
    fresh = run_sweep(cfg, out, progress=False)
    show("fresh (renders the world, extracts SIFT)", fresh, time.perf_counter() - t)
    forced = None
    if not args.no_forced:
        t = time.perf_counter()
        forced = run_sweep(cfg, out, progress=False, force=True)
        show("features cached, every unit recomputed", forced, time.perf_counter() - t)
    counted_out = out.with_name(out.name + "_counted")
    shutil.rmtree(counted_out, ignore_errors=True)
    counts = counted_run(cfg, counted_out)
    peaks = measure_peaks("cpu")
    rows = efficiency(fresh["timings_s"], counts, peaks)
    print(f"\nroofline ({plan['torch_threads']} torch threads, load average {peaks['load_avg_1min']:.1f}): "
          f"GEMM float32 {peaks['gemm_flops_float32'] / 1e9:.1f} GFLOP/s, "
          f"memory {peaks['bandwidth_bytes_per_s'] / 1e9:.1f} GB/s")
    print(f"  {'stage':26s} {'s':>6} {'GFLOP':>7} {'GB':>7} {'% GEMM peak':>12} {'% bandwidth':>12} "
          f"{'roofline eff.':>14}")
    pct = lambda v: f"{100 * v:11.1f}%" if v is not None else f"{'-':>12}"  # noqa: E731
    for r in rows:
        print(f"  {r['stage']:26s} {r['seconds']:6.2f} {r['gflop']:7.2f} {r['gbytes']:7.2f} "
              f"{pct(r['flop_frac'])} {pct(r['bw_frac'])}  {pct(r['roofline_eff'])}")
    if args.json:
        atomic_write_json(args.json, {"fresh": fresh["timings_s"], "forced": forced and forced["timings_s"],
                                      "counts": counts, "peaks": peaks, "stages": rows, "threads": plan})


if __name__ == "__main__":
    main()
