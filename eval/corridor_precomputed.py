"""Recall of another method's precomputed matches on Corridor (VPR-Bench layout or a plain (Q, M)
matrix), single-frame and with the SeqSLAM windows of ``ssavlad_torch.sequence``.

    python eval/corridor_precomputed.py [FILE] [--data DIR] [--seq 10]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from ssavlad_torch.datasets import load_corridor
from ssavlad_torch.datasets.precomputed import load_similarity
from ssavlad_torch.retrieval import correct_by_frames, recall_at_k
from ssavlad_torch.sequence import sequence_scores

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "corridor"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("file", nargs="?", type=Path,
                    default=DATA / "precomputed" / "NetVLAD" / "precomputed_data_corrected.npy")
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--seq", type=int, default=10)
    args = ap.parse_args()
    ds = load_corridor(args.data)
    corr = ds.correspondences
    sim = torch.from_numpy(load_similarity(args.file, shape=(len(corr), len(ds.robots[0].frames))))
    r = recall_at_k(correct_by_frames(sim.topk(5, dim=1).indices, corr), (1, 5))
    print(f"{args.file}: R@1 {r[1]:.3f}  R@5 {r[5]:.3f}", end="")
    for mode in ("causal", "lag"):
        top = sequence_scores(sim, args.seq, mode, velocities=(0.8, 1.0, 1.25)).argmax(1, keepdim=True)
        r1 = recall_at_k(correct_by_frames(top, corr), (1,))[1]
        print(f"  R@1 seq {mode} (L={args.seq}) {r1:.3f}", end="")
    print()


if __name__ == "__main__":
    main()
