"""Recall@1 of a Corridor run folder per method and SSA-VLAD sigma rule: mean over the codebook seeds and
each seed's value, at one K and the full dimension (no PCA), or at a PCA dimension.

    python eval/corridor_table.py runs/X [runs/Y ...] [--k 64] [--dim D] [--metric recall@1]

Rows: VLAD, RNN-VLAD, SSA-VLAD at every fixed sigma scale (scenario ``retrieval``), and SSA-VLAD at
the sigma a rule picked per seed (``retrieval-sigma-map``: the map split; ``retrieval-sigma-spread``:
the spread rule), with the picks.
"""

from __future__ import annotations

import argparse
import math
from collections import defaultdict
from pathlib import Path

from ssavlad_torch.evaluation.results import read_rows

RULES = {"retrieval-sigma-map": ("map split", "sigma_map_split_factor"),
         "retrieval-sigma-spread": ("spread rule", "sigma_spread_factor")}


def table(run: Path, k: int, dim: int | None, metric: str) -> list[str]:
    rows = [r for r in read_rows(run / "results.csv") if r.K == k]
    full = max(r.dim for r in rows)
    want = full if dim is None else dim
    cells: dict[str, dict[int, float]] = defaultdict(dict)
    picks: dict[str, dict[int, float]] = defaultdict(dict)
    for r in rows:
        if r.metric in ("sigma_map_split_factor", "sigma_spread_factor"):
            picks[r.metric][r.seed] = r.value
        if r.metric != metric or r.dim != want:
            continue
        if r.scenario == "retrieval":
            name = r.method if math.isnan(r.sigma) else f"{r.method} sigma {r.sigma:g}"
        elif r.scenario in RULES:
            rule, key = RULES[r.scenario]
            name = f"{r.method} sigma by the {rule}"
        else:
            continue
        cells[name][r.seed] = r.value
    out = [f"{run} (K = {k}, dim {want}, {metric})"]
    for name, per in cells.items():
        seeds = sorted(per)
        vals = ", ".join(f"{per[s]:.3f}" for s in seeds)
        extra = ""
        for rule, key in RULES.values():
            if rule in name and picks[key]:
                extra = "  picks " + ", ".join(f"{picks[key][s]:.3g}" for s in seeds)
        out.append(f"  {name:34s} {sum(per.values()) / len(per):.3f} ({vals}){extra}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", type=Path, nargs="+")
    ap.add_argument("--k", type=int, default=64)
    ap.add_argument("--dim", type=int, default=None, help="a PCA dimension (default: the full one)")
    ap.add_argument("--metric", default="recall@1")
    args = ap.parse_args()
    for run in args.runs:
        print("\n".join(table(run, args.k, args.dim, args.metric)))


if __name__ == "__main__":
    main()
