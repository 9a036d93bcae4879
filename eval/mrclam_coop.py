"""Cooperative sightings on MRCLAM: the filters with and without the robots' sightings of each other,
on all of a dataset or on part of it (the out-of-sample check on the second half in time).

    python -m eval.mrclam_coop ../shared/data/mrclam/Dataset6 --time-fraction 0.5,1 --threads 1 \
        --out coop_half.json

Runs, on the same data: ``ekf_range_bearing`` and ``ekf_slam_shared`` (each robot on its own
grid, as ``ssavlad mrclam``), the same two on the cooperative variants' common clock
(``@common_clock``: the control, no robot sightings;
:func:`~ssavlad_torch.evaluation.mrclam_coop.common_clock`) and ``ekf_range_bearing_coop`` /
``ekf_slam_shared_coop``. Prints the position RMSE (m) overall and per robot, the landmark mean
error of the SLAM runs, the robot-sighting counts, and the robot sightings' residuals against
Vicon (the range-bearing between the two robots' ground-truth poses; robust std = 1.4826 MAD): a
description of the data, nothing is fitted on it. Writes the numbers as JSON with ``--out``.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from ssavlad_torch.datasets.mrclam import load_mrclam
from ssavlad_torch.evaluation.metrics import error_stats, position_errors
from ssavlad_torch.evaluation.mrclam import MrclamConfig, prepare_mrclam, run_variant
from ssavlad_torch.evaluation.mrclam_tune import subset_dataset
from ssavlad_torch.threads import apply_thread_policy

RUNS = ("ekf_range_bearing", "ekf_range_bearing@common_clock", "ekf_range_bearing_coop",
        "ekf_slam_shared", "ekf_slam_shared@common_clock", "ekf_slam_shared_coop")


def residuals(ds) -> dict[str, float]:
    """The robot sightings against the ground-truth range-bearing between the two robots."""
    by_name = {r.name: r for r in ds.robots}
    subj = ds.meta["robot_subjects"]
    dr, db = [], []
    for r in ds.robots:
        s = r.robot_sightings
        for k in np.unique(s.subject):
            other = by_name.get(subj.get(int(k), ""))
            if other is None or other.ground_truth is None or r.ground_truth is None:
                continue
            m = s.subject == k
            pi, oki = r.ground_truth.interp(s.t[m])
            pj, okj = other.ground_truth.interp(s.t[m])
            ok = oki & okj
            d = pj[ok, :2] - pi[ok, :2]
            dr.append(s.range[m][ok] - np.hypot(d[:, 0], d[:, 1]))
            db.append(np.angle(np.exp(1j * (s.bearing[m][ok] - np.arctan2(d[:, 1], d[:, 0]) + pi[ok, 2]))))
    e_r, e_b = np.concatenate(dr or [np.zeros(0)]), np.concatenate(db or [np.zeros(0)])
    if not e_r.size:  # no sighting between robots with ground truth
        return {"n": 0, **{k: float("nan") for k in ("range_median", "range_robust_std", "bearing_median",
                                                     "bearing_robust_std")}}

    def robust(e: np.ndarray) -> float:
        return float(1.4826 * np.median(np.abs(e - np.median(e))))

    return {"n": int(e_r.size), "range_median": float(np.median(e_r)), "range_robust_std": robust(e_r),
            "bearing_median": float(np.median(e_b)), "bearing_robust_std": robust(e_b)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dataset_dir")
    p.add_argument("--robots", default=None, help="comma-separated robot names (default: all)")
    p.add_argument("--time-fraction", default="0,1", help="A,B: the part of each run in time (default: 0,1)")
    p.add_argument("--runs", default=",".join(RUNS), help=f"subset of {','.join(RUNS)} (default: all)")
    p.add_argument("--out", default=None, help="JSON file for the numbers (default: none)")
    p.add_argument("--threads", type=int, default=None, help="core budget (threads.py's policy; default: "
                   "$SSAVLAD_THREADS, else the cores)")
    a = p.parse_args()
    # After parsing: `python eval/mrclam_coop.py --help` answers from any installed version.
    from ssavlad_torch.evaluation.mrclam_coop import common_clock

    apply_thread_policy(a.threads)
    frac = tuple(float(v) for v in a.time_fraction.split(","))
    ds = subset_dataset(load_mrclam(a.dataset_dir), a.robots.split(",") if a.robots else None, frac)
    setup = prepare_mrclam(ds, MrclamConfig())
    clock = common_clock(setup)
    names = [r.name for r in ds.robots]
    out = {"dataset": ds.name, "robots": names, "robot_sighting_residuals": residuals(ds), "runs": {}}
    print(f"{ds.name}: robots {', '.join(names)}")
    print("robot sightings vs Vicon:", json.dumps(out["robot_sighting_residuals"]))
    for run in a.runs.split(","):
        variant, _, where = run.partition("@")
        t0 = time.perf_counter()
        xy, truth, valid, res, _ = run_variant(clock if where else setup, variant)
        err, ok = position_errors(xy, truth, valid)
        per = error_stats(err, ok, dim=-1, ddof=1)["rmse"]
        entry = {"rmse": float(error_stats(err, ok, dim=None, ddof=1)["rmse"]), "n": int(ok.sum()),
                 "per_robot_rmse": dict(zip(names, per.tolist())),
                 "seconds": round(time.perf_counter() - t0, 1),
                 "counts": {k: {kk: vv.tolist() for kk, vv in c.items()} for k, c in res.counts.items()}}
        if "slam" in variant:
            true = torch.as_tensor(ds.landmarks.xy)
            e = (res.landmarks[0] - true).norm(dim=-1)[res.landmark_initialized[0]]
            entry["landmark_mean"] = float(e.mean())
        out["runs"][run] = entry
        extra = f"  landmarks mean {entry['landmark_mean']:.3f} m" if "landmark_mean" in entry else ""
        print(f"{run:<32} rmse {entry['rmse']:.4f} m  per robot "
              + " ".join(f"{v:.3f}" for v in per.tolist()) + extra + f"  ({entry['seconds']} s)", flush=True)
        if "robots" in res.counts:
            print("    robot sightings:", {k: sum(v.tolist()) for k, v in res.counts["robots"].items()})
    if a.out:
        with open(a.out, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
