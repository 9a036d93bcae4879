"""Re-ranking scored on the map alone (evaluation.map_split): pseudo-query recall@1 of VLAD's shortlists
of 10 on the map split (gaps 4/6/8, shifts 0 and g/2, codebooks on the pseudo-maps) after the re-sort.
The query folder is never read.

    python eval/corridor_rerank_select.py [--seeds 0] [--k 64] [--cache DIR]
    python eval/corridor_rerank_select.py --dense [--seeds 0] [--k 64] [--cache DIR]

Default: each verification model's recall after the fused re-sort, for every fusion weight, and the
rule's pick. ``--dense``: dense spatial re-ranking (ssavlad_torch.rerank_dense) before and after the
dense re-sort, for a few shift radii. A diagnostic: the corridor config's radius was fixed a priori
(docs/results.md, "Dense spatial re-ranking") and this chooses nothing.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ssavlad_torch.evaluation.map_split import SIGMA_GAPS, map_split_rerank, split_shortlists
from ssavlad_torch.features import FeatureSet, SIFTConfig, extract_folder
from ssavlad_torch.features.sift import prepare_gray
from ssavlad_torch.rerank import RerankConfig, inlier_count, local_features, order_by_inliers
from ssavlad_torch.rerank_dense import DenseGridConfig, grid_layout, image_grids, pair_scores

REF = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "corridor" / "ref"
MODELS = {  # in order: ties go to the earlier (the default first)
    "fundamental 1 px": RerankConfig(), "fundamental 1 px, mutual": RerankConfig(mutual=True),
    "homography 3 px": RerankConfig(model="homography", threshold=3.0),
    "homography 3 px, mutual": RerankConfig(model="homography", threshold=3.0, mutual=True),
    "similarity 3 px": RerankConfig(model="similarity", threshold=3.0),
    "similarity 3 px, mutual": RerankConfig(model="similarity", threshold=3.0, mutual=True),
}
RADII = (0.0, 8.0, 16.0, 24.0, 32.0)  # --dense: the shift radii (px)


def shortlists(fs: FeatureSet, k: int, seed: int) -> list:
    """VLAD's shortlists of 10 on the map split (:func:`split_shortlists`' runs)."""
    return split_shortlists(fs.descriptors, [("VLAD", None)], k=k, seed=seed,
                            encoder={"power": 0.5, "intra": True}, gap=list(SIGMA_GAPS), shifts=True,
                            shortlist=10)


def verification_models(args: argparse.Namespace) -> None:
    """Each model of :data:`MODELS`: the fusion weight the map-split rule picks, and every weight's recall."""
    fs = extract_folder(args.ref, SIFTConfig(detector="dense", root_sift=True), num_workers=0, progress=False,
                        cache=args.cache)
    loc = [local_features(p) for p in fs.paths]  # the upscale and detector are the same for every model
    for sd in args.seeds:
        runs = shortlists(fs, args.k, sd)
        for name, rc in MODELS.items():
            cache: dict[tuple[int, int], int] = {}

            def inl(i: int, j: int, rc: RerankConfig = rc, cache: dict = cache) -> int:
                if (i, j) not in cache:
                    cache[(i, j)] = inlier_count(loc[i], loc[j], rc)
                return cache[(i, j)]

            w, scores = map_split_rerank(runs, 0, inl)
            table = ", ".join(f"w {k:g}: {v:.3f}" for k, v in scores.items())
            print(f"seed {sd} {name:26s} pick w = {w:g}; {table}")


def dense_radii(args: argparse.Namespace) -> None:
    """Recall@1 without re-ranking and after the dense re-sort at each radius of :data:`RADII`."""
    sift = SIFTConfig(detector="dense", root_sift=True, dense_backend="torch")   # configs/corridor.yaml's
    fs = extract_folder(args.ref, sift, num_workers=0, progress=False, cache=args.cache)
    layout = grid_layout(*prepare_gray(fs.paths[0], sift).shape, sift.dense_sizes, sift.dense_step)
    grids = image_grids(fs.descriptors, layout)
    for sd in args.seeds:
        hits, total = {"none": 0, **{r: 0 for r in RADII}}, 0
        for g, _, q, per in shortlists(fs, args.k, sd):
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ref", type=Path, default=REF)
    ap.add_argument("--k", type=int, default=64)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--cache", default=None, help="feature cache folder")
    ap.add_argument("--dense", action="store_true", help="instead: dense re-ranking, per shift radius")
    args = ap.parse_args()
    (dense_radii if args.dense else verification_models)(args)


if __name__ == "__main__":
    main()
