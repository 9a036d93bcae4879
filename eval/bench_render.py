"""Benchmark the synthetic world's renderer (frames/s at 320x240) and, with --generate, the time to
generate a whole world and the SIFT keypoints per generated frame.

    python -m eval.bench_render --config configs/world_small.yaml --frames 512 --generate

Baselines in the same process: the same renderer fed one pose per call (no batching), and the full
frame pipeline (render + query condition + PNG encoding). The floor the project holds itself to is
50 frames/s at 320x240 on the 2-core development CPU.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from ssavlad_torch.sim.conditions import apply_condition, to_uint8
from ssavlad_torch.sim.generate import generate_world
from ssavlad_torch.sim.robot import sample_free_poses
from ssavlad_torch.sim.world import World, load_world_config, seeded_rng


def _fps(fn, n: int, repeat: int = 3) -> float:
    fn()  # warm-up
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return n / best


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/world_small.yaml")
    ap.add_argument("--frames", type=int, default=512, help="poses rendered per timing")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's default)")
    ap.add_argument("--generate", action="store_true",
                    help="also time a full world generation and count SIFT keypoints")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = load_world_config(args.config)
    t0 = time.perf_counter()
    world = World.build(cfg)
    build_s = time.perf_counter() - t0
    r = world.renderer
    poses = torch.as_tensor(sample_free_poses(world.floorplan, args.frames, 0.4, seeded_rng(0, "train")))
    cam = cfg.camera
    print(f"# bench_render: {args.config}, {cam.width}x{cam.height}, {len(world.floorplan)} wall segments, "
          f"atlas {world.atlas.levels[0].shape}, torch threads {torch.get_num_threads()}")
    print(f"scene build (textures, posters, renderer): {build_s:.2f} s")

    batched = _fps(lambda: r.render(poses), len(poses))
    n_single = min(64, len(poses))
    single = _fps(lambda: [r.render(poses[i : i + 1]) for i in range(n_single)], n_single)
    cond = cfg.queries[0] if cfg.queries else None
    gen = torch.Generator().manual_seed(0)

    def pipeline() -> None:
        for i in range(0, len(poses), r.chunk):
            imgs = r.render(poses[i : i + r.chunk])
            if cond is not None:
                imgs = apply_condition(imgs, cond, generator=gen)
            for img in to_uint8(imgs):
                cv2.imencode(".png", img)

    full = _fps(pipeline, len(poses), repeat=1)
    print("\n| what | frames/s | vs floor (50) |\n|---|---:|---:|")
    print(f"| render, batched (chunk {r.chunk}) | {batched:.0f} | {batched / 50:.1f}x |")
    print(f"| render, one pose per call | {single:.0f} | {single / 50:.1f}x |")
    print(f"| render + query condition + PNG encode | {full:.0f} | {full / 50:.1f}x |")
    print(f"batching speed-up: {batched / single:.1f}x")

    if args.generate:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            ds = generate_world(cfg, Path(tmp) / "world", progress=False)
            gen_s = time.perf_counter() - t0
            sift = cv2.SIFT_create()
            print(f"\ngenerate {cfg.name}: {gen_s:.1f} s, {sum(len(x.frames) for x in ds.robots)} frames")
            print("\n| robot | frames | mean SIFT keypoints | min | 10th pct |\n|---|---:|---:|---:|---:|")
            for robot in ds.robots:
                k = np.array([len(sift.detect(cv2.imread(p, cv2.IMREAD_GRAYSCALE), None))
                              for p in robot.frames.image])
                print(f"| {robot.name} | {len(k)} | {k.mean():.0f} | {k.min()} | "
                      f"{np.percentile(k, 10):.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
