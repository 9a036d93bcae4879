"""Print the position-error table (metres) of a radio run's results.csv, one row per method:
``python -m eval.radio_table runs/ble_flat/results.csv``."""

from __future__ import annotations

import argparse
import csv


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("results", help="a results.csv written by `ssavlad eval` for a kind: radio dataset")
    args = ap.parse_args(argv)
    with open(args.results, newline="") as f:
        rows = list(csv.DictReader(f))
    print("| dataset | method | mean (m) | RMSE (m) | median (m) | p95 (m) | n | no fix |")
    print("|---|---|---|---|---|---|---|---|")
    for key in dict.fromkeys((r["dataset"], r["method"]) for r in rows):
        v = {r["metric"]: float(r["value"]) for r in rows if (r["dataset"], r["method"]) == key}
        if "pos_mean" not in v:
            continue
        print(f"| {key[0]} | `{key[1]}` | {v['pos_mean']:.2f} | {v['pos_rmse']:.2f} | "
              f"{v['pos_median']:.2f} | "
              f"{v['pos_p95']:.2f} | {int(v.get('pos_n', 0))} | {int(v.get('no_fix', 0))} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
