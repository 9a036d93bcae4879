"""Filter-gated retrieval on the synthetic world (ssavlad_torch.retrieval_gate): recall and fix error
of the vision fixes with and without a Mahalanobis gate, and the fused filter's position error.

    python eval/world_gate.py [--config configs/quick.yaml] [--k 64] [--seed 0] [--method VLAD]
                              [--p 0.99] [--cache DIR] [--set KEY=VALUE ...]

The prior at each query frame is the state of an EKF that does not use vision (odometry, the WSN
centroid and the landmarks: the sweep's WSN-only filter), at the last grid step at or before the
frame's time, so it holds no information of that frame. The fused filter (vision + WSN + landmarks,
as the sweep's ``fused`` scenario) then runs once on the ungated and once on the gated fixes.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from ssavlad_torch.evaluation.kind_world import prepare_world
from ssavlad_torch.evaluation.kind_world_vision import _fix_scale
from ssavlad_torch.evaluation.sweep import _load_dataset, _Timer
from ssavlad_torch.evaluation.sweep_config import load_sweep_config
from ssavlad_torch.evaluation.vision import Variant, cached_codebook, encode_variants, variant_encoders
from ssavlad_torch.fusion import Stream, run_filter
from ssavlad_torch.observation import PositionFix
from ssavlad_torch.retrieval import KeyframeDatabase, correct_by_distance
from ssavlad_torch.retrieval_gate import gated_localize

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "quick.yaml"


def _filter(ctx, streams):
    lm = ctx.landmarks is not None
    return run_filter(ctx.grid, ctx.motion, ctx.x0, ctx.P0, streams + ([ctx.landmarks] if lm else []), seed=0,
                      num_landmarks=len(ctx.landmark_xy) if lm else 0, record_cov=True)


def _pos_err(ctx, res) -> np.ndarray:
    e = (res.x[..., :2] - ctx.truth[..., :2]).norm(dim=-1)
    return e[ctx.truth_valid].numpy()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", type=Path, default=CONFIG)
    ap.add_argument("--k", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--method", default="VLAD")
    ap.add_argument("--sigma", type=float, default=None, help="SSA-VLAD sigma scale")
    ap.add_argument("--p", type=float, default=0.99, help="gate probability")
    ap.add_argument("--cache", type=Path, default=Path("runs/world_gate_cache"))
    ap.add_argument("--set", action="append", default=[])
    args = ap.parse_args()
    cfg = load_sweep_config(args.config, overrides=args.set)
    spec = next(d for d in cfg.datasets if d.kind == "world")
    ds = _load_dataset(spec, args.cache, False)
    t0 = time.perf_counter()
    ctx = prepare_world(ds, cfg, args.cache, False, _Timer(), list(cfg.codebook.train_on))
    key = {"dataset": ctx.fingerprint, "train_on": ctx.train_on, "sift": cfg.sift.as_dict()}
    cb = cached_codebook(ctx.train_descriptors, args.k, args.seed, cfg.codebook, cache_dir=args.cache,
                         key=key,
                         feature_type=cfg.sift.feature_type)
    v = Variant(args.method, args.sigma)
    (vecs,) = encode_variants(variant_encoders(cb, [v], cfg.encoder), ctx.sets)
    db = KeyframeDatabase(vecs[ctx.db], torch.from_numpy(ctx.sets[ctx.db].frames.pose))
    factor = _fix_scale(db, vecs, ctx, cfg)
    r = cfg.retrieval
    prior = _filter(ctx, [ctx.wsn])                      # odometry + WSN (+ landmarks): no vision
    rows = {"ungated": [], "gated": []}
    n_fallback = n_q = 0
    for b, qn in enumerate(ctx.queries):
        fr = ctx.sets[qn].frames
        step = np.searchsorted(ctx.grid.t[b].numpy(), fr.t, side="right") - 1
        ok_t = step >= 0
        s = np.clip(step, 0, None)
        mu, P = prior.x[b, s, :2], prior.P[b, s, :2, :2]
        P = torch.where(torch.from_numpy(ok_t)[:, None, None], P, torch.eye(2, dtype=P.dtype) * 1e6)
        fixes = {"ungated": db.localize(vecs[qn], k=r.k, temperature=r.temperature, sigma0=r.sigma0)}
        fixes["gated"], fb = gated_localize(db, vecs[qn], mu, P, p=args.p, k=r.k, temperature=r.temperature,
                                            sigma0=r.sigma0)
        n_fallback, n_q = n_fallback + int(fb.sum()), n_q + len(fb)
        for name, fx in fixes.items():
            rows[name].append((fr, fx))
    print(f"world {ds.name}, {args.method} K={args.k} seed={args.seed}, gate p={args.p}; "
          f"{n_q} query frames, {n_fallback} answered without the gate (empty gate); "
          f"prep {time.perf_counter() - t0:.0f} s")
    print("| fixes | recall@1 0.5 m | recall@1 2 m | fix error mean (m) | median (m) | fused position error "
          "mean (m) | RMSE (m) |")
    print("|---|---|---|---|---|---|---|")
    for name, per in rows.items():
        rec = {th: [] for th in (0.5, 2.0)}
        err = []
        for fr, fx in per:
            ok = fx.valid.numpy()
            for th in rec:
                c = correct_by_distance(fx.index[:, :1], db.poses, torch.from_numpy(fr.pose), th)
                rec[th].append(c[:, 0].numpy() & ok)
            err.append(np.linalg.norm(fx.xy.numpy() - fr.pose[:, :2], axis=1)[ok])
        vt = [fr.t[fx.valid.numpy()] for fr, fx in per]
        vz = [fx.xy.numpy()[fx.valid.numpy()] for _, fx in per]
        vR = [fx.cov.numpy()[fx.valid.numpy()] * factor for _, fx in per]
        vision = Stream.from_lists("vision", vt, vz, vR, PositionFix(), gate=cfg.filter.vision.gate,
                                   adaptive=ctx.adaptive)
        pe = _pos_err(ctx, _filter(ctx, [vision, ctx.wsn]))
        e = np.concatenate(err)
        print(f"| {name} | {np.concatenate(rec[0.5]).mean():.3f} | {np.concatenate(rec[2.0]).mean():.3f} | "
              f"{e.mean():.3f} | {np.median(e):.3f} | {pe.mean():.3f} | {np.sqrt((pe ** 2).mean()):.3f} |")
    pw = _pos_err(ctx, prior)
    print(f"| (prior: no vision) | | | | | {pw.mean():.3f} | {np.sqrt((pw ** 2).mean()):.3f} |")


if __name__ == "__main__":
    main()
