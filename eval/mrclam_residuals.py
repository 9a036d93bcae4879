"""MRCLAM sightings against the Vicon ground truth: range and bearing residuals, no filter.

    python -m eval.mrclam_residuals ../shared/data/mrclam/Dataset6

For each sighting, the true range and bearing from the interpolated ground-truth pose to the
surveyed landmark; per robot the median and robust std (1.4826 x MAD) of the residuals, then the
range residual's robust std by range bin. A check of the tuned noise model
(``ssavlad mrclam tune``) that does not go through the filter. Robust statistics, because a few
sightings are misread barcodes (bearing residuals of radians).

``--oracle-bearing-bias``: a diagnostic, not a method. It subtracts each robot's median bearing
residual (read off this same dataset's ground truth, so never a setting) and reruns
``ekf_range_bearing``, to bound what a per-robot bearing-bias model could gain.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from ssavlad_torch.datasets.mrclam import load_mrclam
from ssavlad_torch.datasets.types import Dataset
from ssavlad_torch.evaluation.mrclam import evaluate_mrclam
from ssavlad_torch.evaluation.mrclam_sightings import robust_std, sighting_residuals


def residuals(ds: Dataset) -> list[float]:
    """Print the residual tables; return each robot's median bearing residual (rad)."""
    rows, medians = [], []
    print(f"{ds.name}: sightings vs Vicon      n   range median  range rstd  bearing median  bearing rstd")
    for r in ds.robots:  # 5 robots; each robot's sightings are vectorised in sighting_residuals
        s = r.sightings
        if r.ground_truth is None or s is None or len(s) == 0:  # nothing to score: named, 0 for the oracle
            why = "no ground truth" if r.ground_truth is None else "no sightings"
            print(f"{r.name:<28}      0  (skipped: {why})")
            medians.append(0.0)
            continue
        res = sighting_residuals(dataclasses.replace(ds, robots=[r]))
        rt, er, eb = res.true_range, res.range_residual, res.bearing_residual
        rows.append((rt, er, eb))
        medians.append(float(np.median(eb)))
        print(f"{r.name:<28}{len(er):7d}  {np.median(er):12.3f}  {robust_std(er):10.3f}  "
              f"{np.median(eb):14.4f}  {robust_std(eb):12.4f}")
    if not rows:
        return medians
    rt, er, eb = (np.concatenate(c) for c in zip(*rows))
    print("true range (m)      n   range median  range rstd  rstd / range  bearing rstd")
    for lo, hi in ((0, 2), (2, 3), (3, 4), (4, 7)):
        m = (rt >= lo) & (rt < hi)
        print(f"{lo}-{hi}{'':<13}{int(m.sum()):6d}  {np.median(er[m]):12.3f}  {robust_std(er[m]):10.3f}  "
              f"{robust_std(er[m]) / np.median(rt[m]):12.3f}  {robust_std(eb[m]):12.4f}")
    return medians


def oracle_bearing_bias(ds: Dataset, medians: list[float]) -> None:
    """ekf_range_bearing's RMSE as loaded, and with each robot's median bearing residual removed."""
    before = evaluate_mrclam(ds, variants=["ekf_range_bearing"])["variants"]["ekf_range_bearing"]
    for r, m in zip(ds.robots, medians):
        r.sightings.bearing = r.sightings.bearing - m
    after = evaluate_mrclam(ds, variants=["ekf_range_bearing"])["variants"]["ekf_range_bearing"]
    print(f"ekf_range_bearing RMSE: {before['overall']['rmse']:.4f} m as loaded, "
          f"{after['overall']['rmse']:.4f} m with the median bearing residuals removed (oracle)")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dataset_dir", help="an MRCLAM dataset folder")
    p.add_argument("--oracle-bearing-bias", action="store_true",
                   help="also rerun ekf_range_bearing without each robot's median bearing residual")
    a = p.parse_args()
    ds = load_mrclam(a.dataset_dir)
    medians = residuals(ds)
    if a.oracle_bearing_bias:
        oracle_bearing_bias(ds, medians)


if __name__ == "__main__":
    main()
