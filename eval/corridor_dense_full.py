"""The dense score of ssavlad_torch.rerank_dense as a retrieval of its own: every Corridor query
scored against every map frame (no shortlist), recall@1 and @5 against the ground truth. A
diagnostic measured on the test queries after the re-ranking was fixed and run; it chooses nothing.

    python eval/corridor_dense_full.py [--data DIR] [--radius 16]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from ssavlad_torch.datasets import load_corridor
from ssavlad_torch.features import SIFTConfig, extract_folder
from ssavlad_torch.features.sift import prepare_gray
from ssavlad_torch.rerank_dense import DenseGridConfig, grid_layout, image_grids, pair_scores
from ssavlad_torch.retrieval import correct_by_frames, recall_at_k

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "corridor"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--radius", type=float, default=16.0, help="shift radius in px (the config's)")
    args = ap.parse_args()
    ds = load_corridor(args.data)
    db, q = ds.robots[0].frames.image, ds.robots[1].frames.image
    sift = SIFTConfig(detector="dense", root_sift=True, dense_backend="torch")   # configs/corridor.yaml's
    layout = grid_layout(*prepare_gray(db[0], sift).shape, sift.dense_sizes, sift.dense_step)
    gd = image_grids(extract_folder(db, sift, num_workers=0, progress=False).descriptors, layout)
    gq = image_grids(extract_folder(q, sift, num_workers=0, progress=False).descriptors, layout)
    qi, dj = np.repeat(np.arange(len(q)), len(db)), np.tile(np.arange(len(db)), len(q))
    sc = pair_scores(gq, gd, qi, dj, layout, DenseGridConfig(radius_px=args.radius)).reshape(len(q), len(db))
    top = sc.topk(5, dim=1).indices
    r = recall_at_k(correct_by_frames(top, ds.correspondences), (1, 5))
    print(f"dense score alone over the whole map ({len(q)} queries x {len(db)} frames, radius "
          f"{args.radius:g} px): recall@1 {r[1]:.3f}, recall@5 {r[5]:.3f}")


if __name__ == "__main__":
    torch.set_grad_enabled(False)
    main()
