"""Cost of re-ranking on Corridor, both models: spatial verification (ssavlad_torch.rerank: local
features per image, then RANSAC of 10 candidates per query) and dense spatial re-ranking
(ssavlad_torch.rerank_dense: the retrieval's own dense RootSIFT grids, scored against 10 candidates
per query, all queries in one batch and one query at a time). Random candidates: the cost does not
depend on which.

    python eval/bench_rerank.py [--data DIR] [--k 10] [--skip-ransac]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from ssavlad_torch.datasets import load_corridor
from ssavlad_torch.features import SIFTConfig, extract_folder
from ssavlad_torch.features.sift import prepare_gray
from ssavlad_torch.rerank import RerankConfig, inlier_count, local_features
from ssavlad_torch.rerank_dense import DenseGridConfig, grid_layout, image_grids, pair_scores

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "corridor"


def _ransac(db: list, q: list, cand: np.ndarray) -> str:
    rc = RerankConfig(k=cand.shape[1])
    t = time.perf_counter()
    fd, fq = [local_features(p, rc) for p in db], [local_features(p, rc) for p in q]
    tf = (time.perf_counter() - t) / (len(db) + len(q))
    t = time.perf_counter()
    for i, row in enumerate(cand):
        for j in row:
            inlier_count(fq[i], fd[j], rc)
    tr = (time.perf_counter() - t) / len(q)
    return (f"fundamental: local features {tf * 1e3:.1f} ms/image; verification of {cand.shape[1]} "
            f"candidates {tr * 1e3:.1f} ms/query; keypoints/image {np.mean([len(f.des) for f in fq]):.0f}")


def _dense(db: list, q: list, cand: np.ndarray) -> str:
    sift = SIFTConfig(detector="dense", root_sift=True, dense_backend="torch")   # configs/corridor.yaml's
    fd = extract_folder(db, sift, num_workers=0, progress=False).descriptors
    fq = extract_folder(q, sift, num_workers=0, progress=False).descriptors
    layout = grid_layout(*prepare_gray(db[0], sift).shape, sift.dense_sizes, sift.dense_step)
    t = time.perf_counter()
    gd, gq = image_grids(fd, layout), image_grids(fq, layout)
    tg = (time.perf_counter() - t) / (len(db) + len(q))
    cfg, k = DenseGridConfig(k=cand.shape[1]), cand.shape[1]
    t = time.perf_counter()
    pair_scores(gq, gd, np.repeat(np.arange(len(q)), k), cand.reshape(-1), layout, cfg)
    tb = (time.perf_counter() - t) / len(q)
    t = time.perf_counter()
    for i, row in enumerate(cand):   # one query at a time, as online: its k candidates in one batch
        pair_scores([g[i:i + 1] for g in gq], gd, np.zeros(k, np.int64), row, layout, cfg)
    t1 = (time.perf_counter() - t) / len(q)
    return (f"dense-grid ({sum(g.ny * g.nx for g in layout)} cells, radius {cfg.radius_px:g} px): grids "
            f"{tg * 1e3:.2f} ms/image (the descriptors are the retrieval's); scoring {k} candidates "
            f"{tb * 1e3:.1f} ms/query all queries batched, {t1 * 1e3:.1f} ms/query one query at a time")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--skip-ransac", action="store_true", help="time the dense model only")
    args = ap.parse_args()
    ds = load_corridor(args.data)
    db, q = ds.robots[0].frames.image, ds.robots[1].frames.image
    rng = np.random.default_rng(0)
    cand = np.stack([rng.choice(len(db), args.k, replace=False) for _ in q])
    print(_dense(db, q, cand))
    if not args.skip_ransac:
        print(_ransac(db, q, cand))


if __name__ == "__main__":
    main()
