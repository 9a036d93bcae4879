"""CLI subcommand ``ssavlad make-world``: generate a synthetic indoor world dataset from a YAML config."""

from __future__ import annotations

import argparse
import time

from . import add_config_arguments, check_device, flag_overrides, show_progress


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser, what="world (e.g. configs/world_small.yaml)", required=True)
    parser.add_argument("--out", required=True,
                        help="dataset folder to write (replaced if it holds a dataset; required)")
    parser.add_argument("--seed", type=int, default=None,
                        help="override the config's seed (default: the config's)")
    parser.add_argument("--device", default="cpu", help="torch device to render on (default: cpu)")
    parser.add_argument("--no-progress", action="store_true",
                        help="no progress bars (default: shown when stderr is a terminal)")


def run(args: argparse.Namespace) -> int:
    from ..config import load_config
    from ..sim.generate import generate_world
    from ..sim.world import WorldConfig

    cfg = load_config(WorldConfig, args.config, overrides=flag_overrides(args, {"seed": "seed"}))
    t0 = time.perf_counter()
    check_device(args.device)
    ds = generate_world(cfg, args.out, progress=show_progress(args), device=args.device)
    dt = time.perf_counter() - t0
    n = sum(len(r.frames) for r in ds.robots if r.frames is not None)
    print(f"{ds.name}: {n} frames, {len(ds.landmarks)} landmarks, {len(ds.anchors)} anchors "
          f"(seed {ds.meta['seed']}) written to {ds.root} in {dt:.1f} s")
    for r in ds.robots:
        parts = [f"{len(r.frames)} frames" if r.frames is not None else None]
        for label, stream in (("odometry", r.odometry), ("sightings", r.sightings), ("beacons", r.beacons)):
            if stream is not None:
                parts.append(f"{len(stream)} {label}")
        print(f"  {r.name:8s} " + ", ".join(p for p in parts if p))
    return 0
