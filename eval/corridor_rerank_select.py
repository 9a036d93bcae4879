"""Re-ranking settings scored on the map alone (evaluation.map_split): each verification model's
pseudo-query recall@1 after the fused re-sort, for every fusion weight, on the map split (gaps 4/6/8,
shifts 0 and g/2, VLAD shortlists of 10, codebooks on the pseudo-maps). The query folder is never read.

    python eval/corridor_rerank_select.py [--seeds 0] [--k 64] [--cache DIR]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ssavlad_torch.evaluation.map_split import SIGMA_GAPS, map_split_rerank, split_shortlists
from ssavlad_torch.features import SIFTConfig, extract_folder
from ssavlad_torch.rerank import RerankConfig, inlier_count, local_features

REF = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "corridor" / "ref"
MODELS = {  # in order: ties go to the earlier (the default first)
    "fundamental 1 px": RerankConfig(), "fundamental 1 px, mutual": RerankConfig(mutual=True),
    "homography 3 px": RerankConfig(model="homography", threshold=3.0),
    "homography 3 px, mutual": RerankConfig(model="homography", threshold=3.0, mutual=True),
    "similarity 3 px": RerankConfig(model="similarity", threshold=3.0),
    "similarity 3 px, mutual": RerankConfig(model="similarity", threshold=3.0, mutual=True),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ref", type=Path, default=REF)
    ap.add_argument("--k", type=int, default=64)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--cache", default=None, help="feature cache folder")
    args = ap.parse_args()
    fs = extract_folder(args.ref, SIFTConfig(detector="dense", root_sift=True), num_workers=0, progress=False,
                        cache=args.cache)
    loc = [local_features(p) for p in fs.paths]  # the upscale and detector are the same for every model
    for sd in args.seeds:
        runs = split_shortlists(fs.descriptors, [("VLAD", None)], k=args.k, seed=sd,
                                encoder={"power": 0.5, "intra": True}, gap=list(SIGMA_GAPS), shifts=True,
                                shortlist=10)
        for name, rc in MODELS.items():
            cache: dict[tuple[int, int], int] = {}

            def inl(i: int, j: int, rc: RerankConfig = rc, cache: dict = cache) -> int:
                if (i, j) not in cache:
                    cache[(i, j)] = inlier_count(loc[i], loc[j], rc)
                return cache[(i, j)]

            w, scores = map_split_rerank(runs, 0, inl)
            table = ", ".join(f"w {k:g}: {v:.3f}" for k, v in scores.items())
            print(f"seed {sd} {name:26s} pick w = {w:g}; {table}")


if __name__ == "__main__":
    main()
