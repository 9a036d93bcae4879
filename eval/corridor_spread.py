"""The spread sigma rule's statistics on Corridor's MAP images only (the query folder is never read):
per feature type and codebook seed, the mean weight perplexity of the map descriptors at a few sigma
scales, and the scale the rule picks for each target (ssavlad_torch.encoders.sigma_spread).

    python eval/corridor_spread.py [--k 64] [--seeds 0 1 2] [--targets 3] [--cache DIR]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from ssavlad_torch.codebook import train_codebook
from ssavlad_torch.encoders import mean_perplexity, spread_sigma_scale
from ssavlad_torch.features import SIFTConfig, extract_folder

REF = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "corridor" / "ref"
FEATURES = {
    "dog-sift": SIFTConfig(),
    "dense-rootsift 8/12/16 step 0.5": SIFTConfig(detector="dense", root_sift=True, dense_backend="torch"),
}
SCALES = (0.1, 0.15, 0.25, 0.5, 1.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ref", type=Path, default=REF)
    ap.add_argument("--k", type=int, default=64)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--targets", type=float, nargs="+", default=[3.0])
    ap.add_argument("--cache", default=None, help="feature cache folder")
    args = ap.parse_args()
    for name, cfg in FEATURES.items():
        x = np.concatenate(extract_folder(args.ref, cfg, num_workers=0, progress=False,
                                          cache=args.cache).descriptors)
        sub = torch.from_numpy(x[np.sort(np.random.default_rng(0).choice(len(x), min(len(x), 20_000),
                                                                          replace=False))])
        for sd in args.seeds:
            cb = train_codebook(x, args.k, seed=sd, backend="faiss")
            med = cb.stats["nn_dist_median"]
            pp = mean_perplexity(sub, cb, [s * med for s in SCALES])
            picks = [spread_sigma_scale(cb, x, t)[0] for t in args.targets]
            print(f"{name:32s} seed {sd}: mean perplexity at scales {SCALES}: "
                  f"{', '.join(f'{float(v):.2f}' for v in pp)}; spread rule "
                  + ", ".join(f"target {t:g} -> scale {s:.3f}" for t, s in zip(args.targets, picks)))


if __name__ == "__main__":
    main()
