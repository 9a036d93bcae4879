"""Bootstrap intervals of a finished Corridor run's recall@1, from its own per-query ranks (nothing is
recomputed): every unit's ``rank:K<k>:<label>`` samples (``parts/<dataset>/*.samples``, the ranks the
recall@N figure uses) give each variant's (seeds, queries) hits at rank 1; then ``n_boot`` resamples
of the seeds and the queries with replacement, the same draw for every variant (paired), as
``eval/corridor_bootstrap.py`` does.

    python eval/corridor_bootstrap_runs.py runs/X [--k 64] [--n-boot 10000] [--dataset corridor]

Prints each variant's mean R@1 with a 95 % percentile interval, and its difference to VLAD.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import numpy as np


def hits(run: Path, dataset: str, k: int) -> dict[str, np.ndarray]:
    """label -> (S, Q) bool: rank 1 hits per seed (units in seed order)."""
    per: dict[str, dict[int, np.ndarray]] = {}
    for sdir in sorted((run / "parts" / dataset).glob(f"K{k}_seed*.samples")):
        seed = int(re.match(rf"K{k}_seed(\d+)_", sdir.name).group(1))
        for i, label in enumerate(json.loads((sdir / "index.json").read_text())):
            if label.startswith(f"rank:K{k}:"):
                per.setdefault(label.split(":", 2)[2], {})[seed] = np.load(sdir / f"{i}.npy") == 1
    if not per:
        raise SystemExit(f"{run}: no rank samples of K = {k} under parts/{dataset}/")
    return {lab: np.stack([v[s] for s in sorted(v)]) for lab, v in per.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path)
    ap.add_argument("--k", type=int, default=64)
    ap.add_argument("--n-boot", type=int, default=10000)
    ap.add_argument("--dataset", default="corridor")
    args = ap.parse_args()
    h = hits(args.run, args.dataset, args.k)
    rng = np.random.default_rng(0)
    S, Q = next(iter(h.values())).shape
    si = rng.integers(0, S, (args.n_boot, S))
    qi = rng.integers(0, Q, (args.n_boot, Q))
    boot = {lab: v[si[:, :, None], qi[:, None, :]].mean((1, 2)) for lab, v in h.items()}  # (n_boot,)
    print(f"{args.run}: K={args.k} seeds={S} queries={Q} resamples={args.n_boot} (seeds and queries)")
    for lab, v in h.items():
        lo, hi = np.percentile(boot[lab], [2.5, 97.5])
        line = f"  {lab:36s} R@1 {v.mean():.3f}  95% CI [{lo:.3f}, {hi:.3f}]"
        if lab != "VLAD" and "VLAD" in h:
            d = boot[lab] - boot["VLAD"]
            dlo, dhi = np.percentile(d, [2.5, 97.5])
            line += (f"   - VLAD {v.mean() - h['VLAD'].mean():+.3f} [{dlo:+.3f}, {dhi:+.3f}], "
                     f"P(diff <= 0) {float((d <= 0).mean()):.2f}")
        print(line)


if __name__ == "__main__":
    main()
