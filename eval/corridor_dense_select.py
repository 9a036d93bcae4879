"""Dense spatial re-ranking (ssavlad_torch.rerank_dense) scored on the map alone (evaluation.map_split):
pseudo-query recall@1 of VLAD's shortlists of 10 before and after the dense re-sort, for a few shift
radii, on the map split (gaps 4/6/8, shifts 0 and g/2, codebooks on the pseudo-maps). A diagnostic:
the corridor config's radius was fixed a priori (docs/results.md, "Dense spatial re-ranking") and
this script chooses nothing. The query folder is never read.

    python eval/corridor_dense_select.py [--seeds 0] [--k 64] [--cache DIR]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ssavlad_torch.evaluation.map_split import SIGMA_GAPS, split_shortlists
from ssavlad_torch.features import SIFTConfig, extract_folder
from ssavlad_torch.features.sift import prepare_gray
from ssavlad_torch.rerank import order_by_inliers
from ssavlad_torch.rerank_dense import DenseGridConfig, grid_layout, image_grids, pair_scores

REF = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "corridor" / "ref"
RADII = (0.0, 8.0, 16.0, 24.0, 32.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ref", type=Path, default=REF)
    ap.add_argument("--k", type=int, default=64)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--cache", default=None, help="feature cache folder")
    args = ap.parse_args()
    sift = SIFTConfig(detector="dense", root_sift=True, dense_backend="torch")   # configs/corridor.yaml's
    fs = extract_folder(args.ref, sift, num_workers=0, progress=False, cache=args.cache)
    layout = grid_layout(*prepare_gray(fs.paths[0], sift).shape, sift.dense_sizes, sift.dense_step)
    grids = image_grids(fs.descriptors, layout)
    for sd in args.seeds:
        runs = split_shortlists(fs.descriptors, [("VLAD", None)], k=args.k, seed=sd,
                                encoder={"power": 0.5, "intra": True}, gap=list(SIGMA_GAPS), shifts=True,
                                shortlist=10)
        hits, total = {"none": 0, **{r: 0 for r in RADII}}, 0
        for g, _, q, per in runs:
            top = per[0][0]
            hits["none"] += int((np.abs(top[:, 0] - q) == g // 2).sum())
            qi = np.repeat(q, top.shape[1])
            for r in RADII:
                sc = pair_scores(grids, grids, qi, top.reshape(-1), layout, DenseGridConfig(radius_px=r))
                best = order_by_inliers(top, sc.numpy().reshape(top.shape))[:, 0]
                hits[r] += int((np.abs(best - q) == g // 2).sum())
            total += len(q)
        table = ", ".join(f"{'no re-rank' if r == 'none' else f'{r:g} px'}: {h / total:.3f}"
                          for r, h in hits.items())
        print(f"seed {sd}, {total} pseudo-queries: {table}")


if __name__ == "__main__":
    main()
