"""Cost of spatial verification (ssavlad_torch.rerank) on Corridor: local features per image and the
verification of 10 candidates per query (random candidates: the cost does not depend on which).

    python eval/bench_rerank.py [--data DIR] [--k 10]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from ssavlad_torch.datasets import load_corridor
from ssavlad_torch.rerank import RerankConfig, inlier_count, local_features

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "corridor"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--k", type=int, default=10)
    args = ap.parse_args()
    ds = load_corridor(args.data)
    db, q = ds.robots[0].frames.image, ds.robots[1].frames.image
    rc = RerankConfig(k=args.k)
    t = time.perf_counter()
    fd, fq = [local_features(p, rc) for p in db], [local_features(p, rc) for p in q]
    tf = (time.perf_counter() - t) / (len(db) + len(q))
    rng = np.random.default_rng(0)
    t = time.perf_counter()
    for i in range(len(q)):
        for j in rng.choice(len(db), args.k, replace=False):
            inlier_count(fq[i], fd[j], rc)
    tr = (time.perf_counter() - t) / len(q)
    print(f"local features {tf * 1e3:.1f} ms/image; verification of {args.k} candidates "
          f"{tr * 1e3:.1f} ms/query; keypoints/image {np.mean([len(f.des) for f in fq]):.0f}")


if __name__ == "__main__":
    main()
