"""SSA-VLAD vs VLAD vs RNN-VLAD on Corridor with bootstrap confidence intervals over queries and
codebook seeds (map-only codebook, the features and encoder settings of configs/corridor.yaml).

    python eval/corridor_bootstrap.py [--k 64] [--seeds 0 1 2] [--sigma 0.25] [--n-boot 10000]
                                      [--cache DIR] [--set KEY=VALUE ...]

``--set`` overrides the config as ``ssavlad eval`` does (e.g. ``encoder.residual_norm=true``); with
``encoder.sigma_rule=spread`` an SSA-VLAD row at the spread rule's sigma (per seed, from the map's
descriptors: :func:`~ssavlad_torch.encoders.spread_sigma_scale`) is added.

Per (method, seed) the per-query recall@1 hits; then ``n_boot`` resamples, each drawing the seeds
and the queries with replacement (the same draw for every method, so differences are paired). Prints
each method's mean R@1 with a 95 % percentile interval and each difference to VLAD.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from ssavlad_torch.codebook import train_codebook
from ssavlad_torch.datasets import load_corridor
from ssavlad_torch.encoders import build_encoder, encoder_options, spread_sigma_scale
from ssavlad_torch.evaluation.sweep_config import load_sweep_config
from ssavlad_torch.features import extract_folder, pad_descriptors
from ssavlad_torch.retrieval import KeyframeDatabase, correct_by_frames

REPO = Path(__file__).resolve().parents[1]


def hits(cfg, ds, K: int, seeds: list[int], sigma: float, cache: str | None) -> dict[str, np.ndarray]:
    """method -> (S, Q) bool recall@1 hits."""
    sets = [extract_folder(r.frames.image, cfg.sift, cache=cache, progress=False) for r in ds.robots]
    (xd, md), (xq, mq) = (pad_descriptors(s.descriptors) for s in sets)
    e = cfg.encoder
    common = e.flat_options()
    out: dict[str, list] = {"VLAD": [], "RNN-VLAD": [], f"SSA-VLAD {sigma}": []}
    if e.sigma_rule == "spread":
        out["SSA-VLAD spread"] = []
    for sd in seeds:
        cb = train_codebook(sets[0].stack(), K, seed=sd, backend=cfg.codebook.backend)
        for name in out:
            m, tag = name.split()[0], name.split()[-1]
            sig = None if m != "SSA-VLAD" else (
                spread_sigma_scale(cb, sets[0].stack(), e.sigma_spread, radius=e.radius)[0] if tag == "spread"
                else sigma)
            enc = build_encoder(m, cb, **encoder_options(m, sigma_scale=sig, **common))
            with torch.inference_mode():
                _, idx = KeyframeDatabase(enc(xd, md)).search(enc(xq, mq), 1)
            out[name].append(correct_by_frames(idx, ds.correspondences)[:, 0].numpy())
    return {k: np.stack(v) for k, v in out.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", type=Path, default=REPO / "configs" / "corridor.yaml")
    ap.add_argument("--k", type=int, default=64)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--sigma", type=float, default=0.25)
    ap.add_argument("--n-boot", type=int, default=10000)
    ap.add_argument("--cache", default=None, help="feature cache folder")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()
    cfg = load_sweep_config(args.config, overrides=args.overrides)
    ds = load_corridor(cfg.datasets[0].path)
    h = hits(cfg, ds, args.k, args.seeds, args.sigma, args.cache)
    rng = np.random.default_rng(0)
    S, Q = next(iter(h.values())).shape
    si = rng.integers(0, S, (args.n_boot, S))
    qi = rng.integers(0, Q, (args.n_boot, Q))
    boot = {k: v[si[:, :, None], qi[:, None, :]].mean((1, 2)) for k, v in h.items()}  # (n_boot,)
    print(f"K={args.k} seeds={args.seeds} queries={Q} resamples={args.n_boot} (seeds and queries)")
    for k, v in h.items():
        lo, hi = np.percentile(boot[k], [2.5, 97.5])
        print(f"  {k:16s} R@1 {v.mean():.3f}  95% CI [{lo:.3f}, {hi:.3f}]")
    for k in list(h)[1:]:
        d = boot[k] - boot["VLAD"]
        lo, hi = np.percentile(d, [2.5, 97.5])
        print(f"  {k} - VLAD: {h[k].mean() - h['VLAD'].mean():+.3f}  95% CI [{lo:+.3f}, {hi:+.3f}]  "
              f"P(diff <= 0) {float((d <= 0).mean()):.3f}")


if __name__ == "__main__":
    main()
