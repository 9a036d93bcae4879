"""CLI subcommand ``ssavlad localize map.pt QUERY_IMAGES --out DIR``: vision and WSN fixes and the
EKF (:func:`~ssavlad_torch.localization.localize`)."""

from __future__ import annotations

import argparse

import numpy as np

from ..config import load_config
from ..localization import LocalizeConfig, localize
from . import add_config_arguments


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("map", help="a map file from 'ssavlad build-map'")
    p.add_argument("images", help="folder of the query images")
    p.add_argument("--out", required=True,
                   help="output folder: trajectory.tum/.kitti, fixes.csv, localization.png (required)")
    p.add_argument("--frames", help="CSV 'image, t[, x, y, theta]': image times and optional ground truth "
                                    "(default: every image, t = its index)")
    p.add_argument("--odometry", help="CSV 't, v, omega' (enables the EKF; needs --frames; default: none)")
    p.add_argument("--radio", help="CSV 't, anchor, rssi' of received beacons (default: none)")
    p.add_argument("--anchors", help="CSV 'id, x, y' of the WSN anchors (with --radio; default: none)")
    add_config_arguments(p, what="keys dt, sections 'retrieval', 'motion', 'init', 'wsn' (docs/config.md)")
    p.add_argument("--workers", type=int, help="SIFT worker processes (default: all cores)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (default: shown)")


def run(args: argparse.Namespace) -> int:
    cfg = load_config(LocalizeConfig, args.config, overrides=list(args.overrides))
    r = localize(args.map, args.images, frames=args.frames, odometry=args.odometry, radio=args.radio,
                 anchors=args.anchors, config=cfg, out=args.out, workers=args.workers,
                 progress=not args.no_progress)
    print(f"vision fixes {int(r.vision_valid.sum())} of {len(r.t)} query images; WSN fixes {len(r.wsn_t)}; "
          f"EKF {'on' if len(r.path) else 'off (no odometry)'}")
    e = r.errors[np.isfinite(r.errors)]
    if len(e):
        print(f"error        mean {e.mean():.3f} m, median {np.median(e):.3f} m, "
              f"RMSE {np.sqrt((e**2).mean()):.3f} m over {len(e)} images with ground truth")
    for name, path in r.files.items():
        print(f"wrote        {path}")
    return 0
