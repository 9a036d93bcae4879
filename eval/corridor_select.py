"""The map-only selection rule on Corridor (ssavlad_torch.evaluation.map_split): feature settings and
SSA-VLAD sigma scored on a split of the REFERENCE images only; the query folder is never read.

    python eval/corridor_select.py [--gap 4] [--k 64] [--seeds 0 1 2] [--cache DIR]
    python eval/corridor_select.py --pipelines [--gaps 4 6 8] ...

Prints the map-split recall@1 of every (feature, method, sigma) candidate and the rule's pick.
``--pipelines``: instead, the dense RootSIFT feature under each post-processing pipeline of
:data:`PIPELINES` (residual normalisation, power after intra), both shifts of each gap pooled.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ssavlad_torch.evaluation.map_split import map_split_recall, pick
from ssavlad_torch.features import SIFTConfig, extract_folder

REF = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "corridor" / "ref"
CANDIDATES = {  # in order: ties go to the earlier
    "dog-rootsift": SIFTConfig(root_sift=True),
    "dense-rootsift 8/12/16 step 0.5": SIFTConfig(detector="dense", root_sift=True),
}
VARIANTS = [("VLAD", None), ("SSA-VLAD", 0.1), ("SSA-VLAD", 0.25), ("SSA-VLAD", 1.0)]
BASE = {"power": 0.5, "intra": True}
PIPELINES = {
    "as configured": BASE,
    "residual norm": BASE | {"residual_norm": True},
    "power after intra": BASE | {"power_after_intra": True},
    "both": BASE | {"residual_norm": True, "power_after_intra": True},
}


def pipelines(args: argparse.Namespace) -> None:
    """The map split's recall@1 of VLAD and SSA-VLAD under each pipeline (dense RootSIFT)."""
    cfg = SIFTConfig(detector="dense", root_sift=True, dense_backend="torch")  # configs/corridor.yaml's
    fs = extract_folder(args.ref, cfg, num_workers=0, progress=False, cache=args.cache)
    for pipe, enc in PIPELINES.items():
        r = map_split_recall(fs.descriptors, VARIANTS[:3], k=args.k, seeds=args.seeds, encoder=enc,
                             gap=args.gaps, shifts=True)
        cells = [f"{m} {'' if s is None else s} {v:.3f}" for (m, s), v in r.items()]
        print(f"  {pipe:20s} " + "  ".join(cells))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ref", type=Path, default=REF)
    ap.add_argument("--gap", type=int, default=4)
    ap.add_argument("--k", type=int, default=64)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--cache", default=None, help="feature cache folder")
    ap.add_argument("--pipelines", action="store_true", help="score the post-processing pipelines")
    ap.add_argument("--gaps", type=int, nargs="+", default=[4, 6, 8], help="with --pipelines")
    args = ap.parse_args()
    if args.pipelines:
        return pipelines(args)
    scores = {}
    for name, cfg in CANDIDATES.items():
        fs = extract_folder(args.ref, cfg, num_workers=0, progress=False, cache=args.cache)
        r = map_split_recall(fs.descriptors, VARIANTS, k=args.k, seeds=args.seeds,
                             encoder={"power": 0.5, "intra": True}, gap=args.gap)
        for (m, s), v in r.items():
            scores[(name, m, s)] = v
            print(f"  {name:32s} {m:8s} sigma {'-' if s is None else s:>5}  map-split R@1 {v:.3f}")
    vlad = {k: v for k, v in scores.items() if k[1] == "VLAD"}
    print(f"pick (feature, by VLAD): {pick(vlad)[0]}")
    for name in CANDIDATES:
        ssa = {k[2]: v for k, v in scores.items() if k[0] == name and k[1] == "SSA-VLAD"}
        print(f"pick (SSA-VLAD sigma, {name}): {pick(ssa)}")


if __name__ == "__main__":
    main()
