"""CLI subcommand ``ssavlad build-map IMAGES POSES.csv --out map.pt``: a map in one file
(:func:`~ssavlad_torch.mapping.build_map`)."""

from __future__ import annotations

import argparse
import time

from ..config import load_config
from ..mapping import MapConfig, build_map
from . import add_config_arguments, flag_overrides

FLAGS = {"k": "codebook.k", "method": "encoder.method"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("images", help="folder of the map images")
    p.add_argument("poses", help="CSV 'image, x, y[, theta]' with each map image's pose (docs/datasets.md)")
    p.add_argument("--out", required=True, help="the map file to write (.pt) (required)")
    add_config_arguments(p, what="sections 'sift', 'codebook', 'encoder' (docs/config.md)")
    p.add_argument("-k", type=int, help="codebook size K (default: codebook.k = 64)")
    p.add_argument("--method", choices=["VLAD", "RNN-VLAD", "SSA-VLAD"],
                   help="image descriptor (default: encoder.method = SSA-VLAD)")
    p.add_argument("--workers", type=int, help="SIFT worker processes (default: all cores)")
    p.add_argument("--cache", help="feature cache folder (default: none)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (default: shown)")


def run(args: argparse.Namespace) -> int:
    cfg = load_config(MapConfig, args.config, overrides=flag_overrides(args, FLAGS))
    t0 = time.perf_counter()
    m = build_map(args.images, args.poses, cfg, args.out, workers=args.workers, cache=args.cache,
                  progress=not args.no_progress)
    print(f"map          {len(m.images)} keyframes, {m.method}, K={m.codebook.K}, "
          f"{m.descriptors.shape[1]}-d descriptors, {time.perf_counter() - t0:.1f} s")
    print(f"wrote        {args.out}")
    return 0
