"""CLI subcommand ``ssavlad fit-pca IMAGE_DIR --codebook cb.pt --method SSA-VLAD --dim 128 -o encoder.pt``:
fit the encoder's PCA (the paper's "dimension length") on training images and save the encoder."""

from __future__ import annotations

import argparse
import dataclasses
from typing import Literal

import torch

from ..codebook import Codebook
from ..config import ConfigError, load_config
from ..encoders import ENCODERS, build_encoder, save_encoder
from ..features import SIFTConfig, extract_folder
from . import add_config_arguments, flag_overrides, show_progress


@dataclasses.dataclass
class FitPCAConfig:
    """``--config`` of ``ssavlad fit-pca``: the encoder and its PCA.

    ``sigma``: SSA-VLAD's Gaussian width, a number or ``"auto"`` (``sigma_scale`` times the
    codebook's median nearest-center distance); ``r``: RNN-VLAD's centers per descriptor.
    """

    method: Literal["VLAD", "RNN-VLAD", "SSA-VLAD"] = "SSA-VLAD"
    dim: int | None = None
    sigma: Literal["auto"] | float = "auto"
    sigma_scale: float = 0.25
    r: int = 3
    whiten: bool = True

    def encoder_options(self) -> dict:
        if self.method == "SSA-VLAD":
            return {"sigma": self.sigma, "sigma_scale": self.sigma_scale}
        return {"r": self.r} if self.method == "RNN-VLAD" else {}


FLAGS = {"method": "method", "dim": "dim", "sigma": "sigma", "sigma_scale": "sigma_scale", "r": "r",
         "whiten": "whiten"}


def _number_or_auto(v: str) -> float | str:
    return v if v == "auto" else float(v)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("image_dir", help="folder of training images (more images than --dim)")
    p.add_argument("--codebook", required=True, help="codebook file from train-codebook (required)")
    p.add_argument("-o", "--out", required=True, help="encoder file (.pt) (required)")
    add_config_arguments(p, what="encoder (keys of FitPCAConfig: method, dim, sigma, sigma_scale, r, whiten)")
    p.add_argument("--method", choices=list(ENCODERS), help="encoder (default SSA-VLAD)")
    p.add_argument("--dim", type=int, help="output dimension (required here or in the config)")
    p.add_argument("--sigma", type=_number_or_auto, help="SSA-VLAD sigma: a number or 'auto' (default)")
    p.add_argument("--sigma-scale", type=float, help="with --sigma auto: x median nn distance (default 0.25)")
    p.add_argument("--r", type=int, help="RNN-VLAD: centers per descriptor (default 3)")
    p.add_argument("--no-whiten", dest="whiten", action="store_const", const=False,
                   help="plain PCA, no whitening (default: whitened, or the config's whiten)")
    p.add_argument("--root-sift", action="store_true",
                   help="RootSIFT (must match the codebook; default: off)")
    p.add_argument("--on-error", choices=["raise", "skip"], default="raise",
                   help="an unreadable image: stop, or skip it and report it (default: raise)")
    p.add_argument("--workers", type=int, help="extraction worker processes (default: all cores)")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bars (default: shown when stderr is a terminal)")


def run(args: argparse.Namespace) -> int:
    cfg = load_config(FitPCAConfig, args.config, overrides=flag_overrides(args, FLAGS))
    if cfg.dim is None:
        raise ConfigError("dim: give --dim (or dim in the config)")
    cb = Codebook.load(args.codebook, expected_dim=128)
    sift = (SIFTConfig(**(cb.meta.get("sift") or {})) if cb.meta.get("sift")
            else SIFTConfig(root_sift=args.root_sift))
    options = cfg.encoder_options()
    enc = build_encoder(cfg.method, cb, **options)
    fs = extract_folder(args.image_dir, sift, num_workers=args.workers, on_error=args.on_error,
                        progress=show_progress(args))
    x, mask = fs.padded()
    with torch.inference_mode():
        enc.fit_pca(x, mask, cfg.dim, whiten=cfg.whiten)
    kept = enc.pca_explained
    save_encoder(args.out, enc, cfg.method, options)
    print(f"images       {len(fs)} read, {len(fs.skipped)} skipped, {fs.n_empty} without keypoints")
    print(f"encoder      {cfg.method} K={enc.K} D={enc.D} -> PCA {cfg.dim}"
          f"{' (whitened)' if cfg.whiten else ''}")
    print(f"variance     {100 * kept:.1f}% of the training descriptors' variance kept")
    print(f"wrote        {args.out}")
    return 0
