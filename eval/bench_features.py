"""Dense multi-scale SIFT: OpenCV ``compute`` at grid keypoints vs the batched torch descriptor, side by side.

    python eval/bench_features.py [--device cpu|cuda] [--sizes 8 12 16] [--step 0.5] [--batch 64]
                                  [--reps 3] [--seeds 0 1 2] [--k 64] [--no-recall] [--folder]
                                  [--recall-only opencv|torch]

On the Corridor images (ref + query, 160x120): images/s of each extractor in the same run, best of
``--reps`` interleaved repetitions (OpenCV in this process, one image at a time, as the sweep's
workers call it; torch (``features/dense_conv.py``) in batches of ``--batch``, float32), the load
average before and after, how far the torch descriptors are from OpenCV's (mean / max absolute
difference of the 0-255 entries, the share of differing entries, the worst per-descriptor cosine),
and, unless ``--no-recall``, the hard-VLAD (intra-normalised, K = ``--k``) recall@1 of each on
Corridor, codebook trained on the reference images only, per seed of ``--seeds`` and their mean.
With ``--folder``, also what the sweep's feature stage runs: ``extract_folder`` of the same files
(decoding included, RootSIFT, no cache) under the thread policy's workers, one backend after the
other, interleaved, best of ``--reps``. ``--recall-only NAME`` skips the timing and measures one
extractor's recall (each takes minutes on a busy machine: a run per extractor keeps commands short).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from ssavlad_torch import threads
from ssavlad_torch.codebook import train_codebook
from ssavlad_torch.datasets import load_corridor
from ssavlad_torch.encoders import VLAD
from ssavlad_torch.features import SIFTConfig, extract_folder, read_image, to_gray_uint8
from ssavlad_torch.features.dense import dense_sift
from ssavlad_torch.retrieval import KeyframeDatabase, correct_by_frames, recall_at_k

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "corridor"


def opencv_all(grays: list[np.ndarray], sizes: list[int], step: float) -> np.ndarray:
    """(B, N, 128) plain OpenCV SIFT (0-255 integers) of each image, one image at a time."""
    return np.stack([dense_sift(g, sizes, step)[0] for g in grays])


def torch_all(batch: torch.Tensor, sizes: list[int], step: float, chunk: int,
              dev: torch.device) -> torch.Tensor:
    """(B, N, 128) plain SIFT of the (B, H, W) batch, ``chunk`` images at a time on ``dev``."""
    # imported where used, so that `--help` works with an installed package older than the module
    from ssavlad_torch.features.dense_conv import dense_sift_conv

    res = [dense_sift_conv(batch[i:i + chunk].to(dev), sizes, step) for i in range(0, len(batch), chunk)]
    if dev.type == "cuda":
        torch.cuda.synchronize()
    return torch.cat([r.cpu() for r in res])


def folder_rates(paths: list[str], sizes: list[int], step: float, reps: int) -> dict[str, float]:
    """Images/s of ``extract_folder`` with each dense backend (the sweep's call), best of ``reps``."""
    cfgs = {b: SIFTConfig(detector="dense", dense_sizes=tuple(sizes), dense_step=step, root_sift=True,
                          dense_backend=b) for b in ("opencv", "torch")}
    best = dict.fromkeys(cfgs, float("inf"))
    for _ in range(reps):
        for b, cfg in cfgs.items():
            t = time.perf_counter()
            extract_folder(paths, cfg, progress=False)
            best[b] = min(best[b], time.perf_counter() - t)
    return {b: len(paths) / t for b, t in best.items()}


def root(d: np.ndarray) -> list[np.ndarray]:
    """RootSIFT, one (N, 128) array per image (as ``SIFTConfig(root_sift=True)`` gives)."""
    return list(np.sqrt(d / np.maximum(d.sum(-1, keepdims=True), 1e-12)).astype(np.float32))


def difference(a: np.ndarray, b: np.ndarray) -> str:
    """How far descriptors ``a`` are from ``b`` (both (B, N, 128), 0-255 scale)."""
    diff = np.abs(a - b)
    cos = (a * b).sum(-1) / np.maximum(np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1), 1e-12)
    return (f"mean |diff| {diff.mean():.5f}, max {diff.max():.0f}, "
            f"differing entries {(diff > 0).mean():.4%}, "
            f"min cosine {cos.min():.6f}")


def recall(descs: list[np.ndarray], n_ref: int, ds, k: int, seeds: list[int]) -> list[float]:
    """Hard VLAD (intra) R@1 per seed, codebook on the reference images only (map-only)."""
    x = torch.from_numpy(np.stack(descs)).float()
    out = []
    for sd in seeds:
        cb = train_codebook(np.concatenate(descs[:n_ref]), k, seed=sd, backend="faiss")
        v = VLAD(cb, intra=True)(x, torch.ones(x.shape[:2], dtype=torch.bool))
        _, idx = KeyframeDatabase(v[:n_ref]).search(v[n_ref:], 5)
        out.append(recall_at_k(correct_by_frames(idx, ds.correspondences, 0), (1,))[1])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--sizes", type=int, nargs="+", default=[8, 12, 16])
    ap.add_argument("--step", type=float, default=0.5)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--k", type=int, default=64)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--no-recall", action="store_true")
    ap.add_argument("--folder", action="store_true", help="also time extract_folder with each backend")
    ap.add_argument("--recall-only", choices=["opencv", "torch"])
    args = ap.parse_args()
    dev = torch.device(args.device)
    ds = load_corridor(args.data)
    db, q = ds.robots[0].frames.image, ds.robots[1].frames.image
    grays = [to_gray_uint8(read_image(p), color_order="bgr") for p in [*db, *q]]
    batch = torch.from_numpy(np.stack(grays)).float()
    print(f"device={dev} torch={torch.__version__} threads={torch.get_num_threads()} "
          f"opencv={cv2.__version__} threads={cv2.getNumThreads()} images={len(grays)} "
          f"{grays[0].shape[1]}x{grays[0].shape[0]} sizes={args.sizes} step={args.step} "
          f"load={os.getloadavg()[0]:.1f}")
    if args.recall_only:
        d = (opencv_all(grays, args.sizes, args.step) if args.recall_only == "opencv"
             else torch_all(batch, args.sizes, args.step, args.batch, dev).numpy())
        r = recall(root(d), len(db), ds, args.k, args.seeds)
        print(f"  R@1 VLAD K={args.k} map-only, {args.recall_only}: {np.mean(r):.3f} (seeds {args.seeds}: "
              f"{', '.join(f'{v:.3f}' for v in r)})")
        return
    t_cv, t_th = [], []
    for _ in range(args.reps):  # interleaved, best of reps: the machine may be shared
        t = time.perf_counter()
        d_cv = opencv_all(grays, args.sizes, args.step)
        t_cv.append(time.perf_counter() - t)
        t = time.perf_counter()
        d_th = torch_all(batch, args.sizes, args.step, args.batch, dev)
        t_th.append(time.perf_counter() - t)
    ips_cv, ips_th = len(grays) / min(t_cv), len(grays) / min(t_th)
    print(f"  opencv compute (grid keypoints, per image) {ips_cv:8.1f} img/s  ({d_cv.shape[1]} desc/img)  "
          f"reps {', '.join(f'{len(grays) / t:.1f}' for t in t_cv)}")
    print(f"  torch dense_conv (batch {args.batch})         {ips_th:8.1f} img/s  ({d_th.shape[1]} desc/img)  "
          f"{ips_th / ips_cv:.2f}x opencv  reps {', '.join(f'{len(grays) / t:.1f}' for t in t_th)}")
    print(f"  load after {os.getloadavg()[0]:.1f}; torch vs opencv: {difference(d_th.numpy(), d_cv)}")
    if args.folder:
        threads.apply_thread_policy()
        r = folder_rates([*db, *q], args.sizes, args.step, args.reps)
        print(f"  extract_folder, {threads.cpu_budget()} workers: opencv {r['opencv']:.1f} img/s, torch "
              f"{r['torch']:.1f} img/s ({r['torch'] / r['opencv']:.2f}x); load {os.getloadavg()[0]:.1f}")
    if not args.no_recall:
        n = len(db)
        for name, descs in (("opencv", root(d_cv)), ("torch", root(d_th.numpy()))):
            r = recall(descs, n, ds, args.k, args.seeds)
            print(f"  R@1 VLAD K={args.k} map-only, {name:12s}: {np.mean(r):.3f} (seeds {args.seeds}: "
                  f"{', '.join(f'{v:.3f}' for v in r)})")


if __name__ == "__main__":
    main()
