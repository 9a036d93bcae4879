"""Why spatial verification does not help on Corridor: inlier statistics of the real queries' top-k
(a diagnosis on the test queries, NOT a selection: the re-ranking settings are fitted on the map,
evaluation/map_split.py) and the recall@1 of one re-ranking setting on them.

    python eval/corridor_verify_stats.py [--seed 0] [--k 10] [--model fundamental] [--threshold 1]
                                         [--mutual] [--weight W] [--cache DIR]

Hard VLAD (intra-normalised, K = 64, dense RootSIFT, codebook on the reference images only).
Prints the mean inliers and the share of candidates reaching ``min_inliers`` for correct and wrong
candidates, how many right top-1 answers inlier-only re-sorting breaks and how many it repairs, the
inliers of map frame pairs 2 and 8 frames apart, and recall@1 re-ranked (fused with ``--weight`` if
given, by inliers alone otherwise).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from ssavlad_torch.codebook import train_codebook
from ssavlad_torch.datasets import load_corridor
from ssavlad_torch.encoders import VLAD
from ssavlad_torch.features import SIFTConfig, extract_folder, pad_descriptors
from ssavlad_torch.rerank import RerankConfig, fuse_order, inlier_count, local_features, order_by_inliers
from ssavlad_torch.retrieval import correct_by_frames
from ssavlad_torch.sequence import normalize_rows

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "corridor"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--model", default="fundamental", choices=["fundamental", "homography", "similarity"])
    ap.add_argument("--threshold", type=float, default=1.0)
    ap.add_argument("--mutual", action="store_true")
    ap.add_argument("--weight", type=float, default=None)
    ap.add_argument("--cache", default=None, help="feature cache folder")
    args = ap.parse_args()
    ds = load_corridor(args.data)
    cfg = SIFTConfig(detector="dense", root_sift=True)
    fr = extract_folder(args.data / "ref", cfg, num_workers=0, progress=False, cache=args.cache)
    fq = extract_folder(args.data / "query", cfg, num_workers=0, progress=False, cache=args.cache)
    cb = train_codebook(np.concatenate(fr.descriptors), 64, seed=args.seed, backend="faiss")
    enc = VLAD(cb, intra=True)
    with torch.inference_mode():
        vr, vq = enc(*pad_descriptors(fr.descriptors)), enc(*pad_descriptors(fq.descriptors))
    z, top = normalize_rows((vq @ vr.T).double()).topk(args.k, dim=1)
    ok = correct_by_frames(top, ds.correspondences, 0).numpy()
    rc = RerankConfig(k=args.k, model=args.model, threshold=args.threshold, mutual=args.mutual)
    lr, lq = [local_features(p, rc) for p in fr.paths], [local_features(p, rc) for p in fq.paths]
    top = top.numpy()
    inl = np.array([[inlier_count(lq[i], lr[int(j)], rc) for j in row] for i, row in enumerate(top)])
    print(f"R@1 {ok[:, 0].mean():.3f}, R@{args.k} {ok.any(1).mean():.3f}; mean inliers: correct "
          f"{inl[ok].mean():.1f}, wrong {inl[~ok].mean():.1f}; verified (>= {rc.min_inliers}): correct "
          f"{(inl[ok] > 0).mean():.2f}, wrong {(inl[~ok] > 0).mean():.2f}")
    rows = np.arange(len(top))
    best = inl.argmax(1)
    print(f"inliers alone: breaks {int((~ok[rows, best] & ok[:, 0]).sum())} right top-1 answers, repairs "
          f"{int((ok[rows, best] & ~ok[:, 0]).sum())}")
    near = [inlier_count(lr[i], lr[i + 2], rc) for i in range(0, len(lr) - 2, 3)]
    far = [inlier_count(lr[i], lr[i + 8], rc) for i in range(0, len(lr) - 8, 3)]
    print(f"map pairs: 2 frames apart {np.mean(near):.1f} inliers, 8 apart {np.mean(far):.1f}")
    w = args.weight
    order = order_by_inliers(top, inl) if w is None else fuse_order(top, z.numpy(), inl, w)
    r1 = correct_by_frames(torch.from_numpy(order[:, :1].copy()), ds.correspondences, 0)[:, 0].float().mean()
    print(f"recall@1 re-ranked ({'inliers alone' if args.weight is None else f'fused, w = {args.weight}'}): "
          f"{float(r1):.3f}")


if __name__ == "__main__":
    main()
