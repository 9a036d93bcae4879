"""``ssavlad fit-pca IMAGE_DIR --codebook cb.pt --method SSA-VLAD --dim 128 -o encoder.pt``: fit the
encoder's PCA (the paper's "dimension length") on training images and save the encoder."""

from __future__ import annotations

import argparse

import torch

from ..codebook import Codebook
from ..encoders import ENCODERS, build_encoder, save_encoder
from ..features import SIFTConfig, extract_folder


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("image_dir", help="folder of training images (more images than --dim)")
    p.add_argument("--codebook", required=True, help="codebook file from train-codebook")
    p.add_argument("--method", choices=list(ENCODERS), default="SSA-VLAD")
    p.add_argument("--dim", type=int, required=True, help="output dimension")
    p.add_argument("-o", "--out", required=True, help="encoder file (.pt)")
    p.add_argument("--sigma", default="auto", help="SSA-VLAD sigma: a number or 'auto'")
    p.add_argument("--sigma-scale", type=float, default=0.25, help="with --sigma auto: x median nn distance")
    p.add_argument("--r", type=int, default=3, help="RNN-VLAD: centers per descriptor")
    p.add_argument("--no-whiten", action="store_true", help="plain PCA, no whitening")
    p.add_argument("--root-sift", action="store_true", help="RootSIFT (must match the codebook)")
    p.add_argument("--on-error", choices=["raise", "skip"], default="raise")
    p.add_argument("--workers", type=int)
    p.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    cb = Codebook.load(args.codebook, expected_dim=128)
    sift = SIFTConfig(**(cb.meta.get("sift") or {})) if cb.meta.get("sift") else SIFTConfig(root_sift=args.root_sift)
    options: dict = {}
    if args.method == "SSA-VLAD":
        options = {"sigma": "auto" if args.sigma == "auto" else float(args.sigma), "sigma_scale": args.sigma_scale}
    elif args.method == "RNN-VLAD":
        options = {"r": args.r}
    enc = build_encoder(args.method, cb, **options)
    fs = extract_folder(args.image_dir, sift, num_workers=args.workers, on_error=args.on_error,
                        progress=not args.no_progress)
    x, mask = fs.padded()
    with torch.inference_mode():
        enc.fit_pca(x, mask, args.dim, whiten=not args.no_whiten)
    kept = enc.pca_explained
    save_encoder(args.out, enc, args.method, options)
    print(f"images       {len(fs)} read, {len(fs.skipped)} skipped, {fs.n_empty} without keypoints")
    print(f"encoder      {args.method} K={enc.K} D={enc.D} -> PCA {args.dim}{'' if args.no_whiten else ' (whitened)'}")
    print(f"variance     {100 * kept:.1f}% of the training descriptors' variance kept")
    print(f"wrote        {args.out}")
    return 0
