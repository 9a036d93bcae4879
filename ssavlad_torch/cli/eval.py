"""CLI subcommand ``ssavlad eval --config configs/quick.yaml --out runs/quick``: the evaluation sweep."""

from __future__ import annotations

import argparse
import json

from . import add_config_arguments, show_progress


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p, what="sweep (see configs/quick.yaml)", required=True)
    p.add_argument("--out", required=True,
                   help="run folder: results.csv, table1.md, fig1-4.png, manifest.json (required)")
    p.add_argument("--force", action="store_true",
                   help="recompute every unit instead of resuming, and accept a run folder that holds a run "
                        "of another config (default: off)")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bars (default: shown when stderr is a terminal)")


def run(args: argparse.Namespace) -> int:
    from ..evaluation.sweep import run_sweep
    from ..evaluation.sweep_config import load_sweep_config

    cfg = load_sweep_config(args.config, overrides=args.overrides)
    manifest = run_sweep(cfg, args.out, progress=show_progress(args), force=args.force)
    print(f"wrote {args.out}: {', '.join(manifest['outputs'])}")
    print(f"units: {manifest['units']['done']} computed, {manifest['units']['resumed']} resumed; "
          f"{manifest['total_s']:.1f} s; timings {json.dumps(manifest['timings_s'])}")
    return 0
