"""CLI subcommand ``ssavlad mrclam DATASET_DIR --out OUT.json``: the five localization variants (plus
range-gated connectivity) on one MRCLAM dataset folder, all robots batched; per-robot and overall errors."""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import yaml

from .. import __version__
from .._io import atomic_write_json
from ..config import ConfigError, load_config, to_plain
from ..evaluation.mrclam import VARIANTS, MrclamConfig, evaluate_mrclam
from . import add_config_arguments, show_progress


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dataset_dir", nargs="?",
                   help="an MRCLAM dataset folder (Barcodes.dat, RobotN_*.dat, ...; "
                        "required unless --print-config)")
    p.add_argument("--out", help="output JSON file (default: print only)")
    add_config_arguments(p, what="MRCLAM experiment (sections as --print-config writes; every key optional)")
    p.add_argument("--print-config", action="store_true",
                   help="print the config in effect (the Dataset6-tuned defaults with --config/--set "
                        "applied) and exit (default: off)")
    p.add_argument("--variants", default=",".join(VARIANTS),
                   help=f"comma-separated subset of {','.join(VARIANTS)} (default: all)")
    p.add_argument("--compile", action="store_true",
                   help="torch.compile the filter kernels (faster runs after a one-off compile; "
                        "default: off)")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar per filter run (default: shown when stderr is a terminal)")
    p.add_argument("--progress", action="store_true",
                   help="kept for old scripts: progress is now the default on a terminal (default: off)")


def _git_revision() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).resolve().parent)
    except (OSError, subprocess.SubprocessError):
        return None
    if out.returncode != 0:
        return None
    return out.stdout.strip() or None


def run(args: argparse.Namespace) -> int:
    cfg = load_config(MrclamConfig, args.config, overrides=args.overrides)
    if args.print_config:
        yaml.safe_dump(to_plain(cfg), sys.stdout, sort_keys=False)
        return 0
    if not args.dataset_dir or not args.out:
        raise ConfigError("give DATASET_DIR and --out (or --print-config)")
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    bad = sorted(set(variants) - set(VARIANTS))
    if bad:
        raise ConfigError(f"--variants: unknown {bad}; choose from {list(VARIANTS)}")
    t0 = time.perf_counter()
    result = evaluate_mrclam(args.dataset_dir, cfg, variants=variants, compile=args.compile,
                             progress=show_progress(args))
    result["manifest"] = {"version": __version__, "git_revision": _git_revision(),
                          "seconds": round(time.perf_counter() - t0, 2), "config_file": args.config,
                          "overrides": list(args.overrides)}
    atomic_write_json(args.out, result)
    width = max(len(v) for v in variants)
    print(f"{result['dataset']}: position error (m) vs ground truth, robots {', '.join(result['robots'])}")
    print(f"{'variant':<{width}}  {'rmse':>7} {'mean':>7} {'median':>7} {'std':>7} {'max':>7} {'n':>7}")
    for v in variants:
        o = result["variants"][v]["overall"]
        print(f"{v:<{width}}  {o['rmse']:7.3f} {o['mean']:7.3f} {o['median']:7.3f} {o['std']:7.3f} "
              f"{o['max']:7.3f} {o['n']:7d}")
    print(f"wrote {args.out}")
    return 0
