"""Entry point ``python -m eval.compare_results A.csv B.csv``: compare two sweep ``results.csv``
files row by row (same keys, same order) and print, per metric, the largest relative difference.

Use it to check that a change leaves a run's numbers as they were:

    python -m eval.compare_results runs/before/results.csv runs/after/results.csv --rtol 1e-12

Exit status 1 when the keys differ or a value differs by more than ``--rtol``.
"""

from __future__ import annotations

import argparse
import math
import sys

from ssavlad_torch.evaluation.results import read_rows


def _key(r) -> tuple:
    return (r.dataset, r.method, r.scenario, r.K, r.dim, "" if math.isnan(r.sigma) else r.sigma, r.seed,
            r.metric)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m eval.compare_results", description=__doc__.splitlines()[0])
    p.add_argument("a")
    p.add_argument("b")
    p.add_argument("--rtol", type=float, default=0.0, help="largest accepted relative difference")
    args = p.parse_args(argv)
    ra, rb = read_rows(args.a), read_rows(args.b)
    ka, kb = [_key(r) for r in ra], [_key(r) for r in rb]
    if set(ka) != set(kb):
        only_a, only_b = len(set(ka) - set(kb)), len(set(kb) - set(ka))
        print(f"keys differ: {only_a} only in {args.a}, {only_b} only in {args.b}")
        return 1
    print(f"{len(ra)} rows, same keys; same order: {ka == kb}")
    vb = dict(zip(kb, (r.value for r in rb)))
    worst: dict[str, float] = {}
    n_diff = 0
    for k, r in zip(ka, ra):
        x, y = r.value, vb[k]
        if x == y or (math.isnan(x) and math.isnan(y)):
            continue
        n_diff += 1
        rel = abs(x - y) / max(abs(x), abs(y)) if not (math.isnan(x) or math.isnan(y)) else math.inf
        worst[k[-1]] = max(worst.get(k[-1], 0.0), rel)
    print(f"{n_diff} values differ")
    for metric, rel in sorted(worst.items(), key=lambda t: -t[1]):
        print(f"  {metric:24s} max relative difference {rel:.3g}")
    return 1 if any(rel > args.rtol for rel in worst.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
