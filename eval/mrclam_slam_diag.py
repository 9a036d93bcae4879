"""Where the per-robot EKF-SLAM map error of MRCLAM comes from (``ekf_slam``; issue 13).

    python -m eval.mrclam_slam_diag ../shared/data/mrclam/Dataset6 [--time-fraction A,B] \\
        [--config C.yaml] [--set key=value ...] [--threads N] [--out diag.json]

Runs ``ekf_slam`` once (all robots, one batched call, exactly as ``ssavlad mrclam``) and prints,
per robot: the map's raw and SE(2)-aligned landmark errors, the heading error over time, the gate's
rejections and the NIS of the accepted sightings; per (robot, landmark): when and from how far the
landmark was first sighted, the robot's pose error then, the error of that first placement
``g(pose, z)`` from the estimated pose and from the true pose (the sighting's own error), the
number of sightings, and the landmark's final error. ``--out`` writes all of it as JSON.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from ssavlad_torch.config import load_config
from ssavlad_torch.datasets.mrclam import load_mrclam
from ssavlad_torch.evaluation.mrclam import MrclamConfig, prepare_mrclam
from ssavlad_torch.evaluation.mrclam_slam import rigid_align_2d, run_slam_variant
from ssavlad_torch.evaluation.mrclam_tune import subset_dataset
from ssavlad_torch.geometry import wrap_angle
from ssavlad_torch.threads import apply_thread_policy


def _place(pose: np.ndarray, r: float, b: float) -> np.ndarray:
    """The inverse range-bearing observation ``g(pose, z)`` (2,)."""
    a = pose[2] + b
    return pose[:2] + r * np.array([np.cos(a), np.sin(a)])


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


def first_sightings(setup, res) -> list[dict]:
    """One row per (robot, landmark) sighted: the first sighting and the landmark's outcome."""
    lm_true = np.asarray(setup.dataset.landmarks.xy)
    ids = np.asarray(setup.dataset.landmarks.ids)
    x, truth = res.x.cpu().numpy(), setup.truth.numpy()
    t_grid = setup.grid.t.numpy()
    final = res.landmarks.cpu().numpy()
    rows = []
    for b in range(setup.grid.batch_size):  # 5 robots x 15 landmarks, once: diagnostics only
        ok = setup.s_valid[b].numpy()
        t, lmk = setup.s_t[b].numpy()[ok], setup.s_landmark[b].numpy()[ok]
        rng, brg = setup.s_range[b].numpy()[ok], setup.s_bearing[b].numpy()[ok]
        n_valid = int(setup.grid.valid[b].sum())
        for i in np.unique(lmk):
            sel = np.flatnonzero(lmk == i)
            j = sel[0]
            k = min(int(np.searchsorted(t_grid[b, :n_valid], t[j])), n_valid - 1)
            pe, pt = x[b, k], truth[b, k]
            m_est, m_tru = _place(pe, rng[j], brg[j]), _place(pt, rng[j], brg[j])
            # the range / bearing the true pose would have seen: the sighting's own error
            d = lm_true[i] - pt[:2]
            rows.append({
                "robot": b, "landmark": int(ids[i]), "t_first": float(t[j] - t_grid[b, 0]),
                "n_sightings": int(sel.size), "range": float(rng[j]), "bearing": float(brg[j]),
                "range_err": float(rng[j] - np.hypot(*d)),
                "bearing_err": _wrap(brg[j] - (np.arctan2(d[1], d[0]) - pt[2])),
                "pos_err_at_init": float(np.hypot(*(pe[:2] - pt[:2]))),
                "heading_err_at_init": _wrap(pe[2] - pt[2]),
                "init_err_est_pose": float(np.hypot(*(m_est - lm_true[i]))),
                "init_err_true_pose": float(np.hypot(*(m_tru - lm_true[i]))),
                "final_err": float(np.hypot(*(final[b, i] - lm_true[i]))),
                "median_range": float(np.median(rng[sel])),
            })
    return rows


def robot_summary(setup, res, names: list[str]) -> list[dict]:
    """Per robot: raw / aligned map errors, heading error over time, gate rejections, NIS."""
    lm_true = torch.as_tensor(np.asarray(setup.dataset.landmarks.xy), dtype=torch.float64)
    x, truth, tv = res.x.cpu(), setup.truth, setup.truth_valid
    out = []
    for b, name in enumerate(names):  # 5 robots, once
        ini = res.landmark_initialized[b].cpu()
        est = res.landmarks[b].cpu()[ini]
        raw = (est - lm_true[ini]).norm(dim=-1)
        Rot, tr = rigid_align_2d(est, lm_true[ini])
        ali = (est @ Rot.T + tr - lm_true[ini]).norm(dim=-1)
        ok = tv[b]
        dth = wrap_angle(x[b, ok, 2] - truth[b, ok, 2])
        pos = (x[b, ok, :2] - truth[b, ok, :2]).norm(dim=-1)
        q = np.linspace(0, dth.numel() - 1, 11).astype(int)
        acc = res.accepted["landmarks"][b].cpu()
        nis = res.nis["landmarks"][b].cpu()
        c = {k: int(v[b]) for k, v in res.counts["landmarks"].items()}
        out.append({
            "robot": name, "landmarks": int(ini.sum()),
            "raw_mean": float(raw.mean()), "raw_max": float(raw.max()),
            "aligned_mean": float(ali.mean()),
            "align_rotation_deg": float(np.degrees(np.arctan2(Rot[1, 0], Rot[0, 0]))),
            "align_shift": [float(v) for v in tr],
            "heading_err_deg_deciles": [round(float(np.degrees(dth[i])), 2) for i in q],
            "pos_err_deciles": [round(float(pos[i]), 3) for i in q],
            "robot_rmse": float(pos.pow(2).mean().sqrt()),
            "accepted": c["accepted"], "rejected": c["rejected"], "first": c["missing"],
            "nis_mean_accepted": float(nis[acc].mean()), "nis_median_accepted": float(nis[acc].median()),
        })
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dataset_dir")
    p.add_argument("--time-fraction", default="0,1")
    p.add_argument("--config", default=None)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--out", default=None)
    p.add_argument("--threads", type=int, default=None, help="core budget (ssavlad's thread policy)")
    a = p.parse_args()
    apply_thread_policy(a.threads)
    cfg = load_config(MrclamConfig, a.config, overrides=a.set)
    frac = tuple(float(v) for v in a.time_fraction.split(","))
    ds = subset_dataset(load_mrclam(a.dataset_dir), None, frac)
    setup = prepare_mrclam(ds, cfg)
    names = [r.name for r in ds.robots if r.odometry is not None and r.ground_truth is not None]
    _, _, _, res, _ = run_slam_variant(setup, "ekf_slam")
    robots, rows = robot_summary(setup, res, names), first_sightings(setup, res)
    for r in robots:
        print(f"{r['robot']}: map raw {r['raw_mean']:.3f} (max {r['raw_max']:.3f}) "
              f"aligned {r['aligned_mean']:.3f} m "
              f"rot {r['align_rotation_deg']:+.2f} deg; robot RMSE {r['robot_rmse']:.3f} m; "
              f"acc/rej/first {r['accepted']}/{r['rejected']}/{r['first']}; "
              f"NIS mean {r['nis_mean_accepted']:.2f} median {r['nis_median_accepted']:.2f}"
              f"\n  heading err deciles (deg) {r['heading_err_deg_deciles']}"
              f"\n  pos err deciles (m) {r['pos_err_deciles']}")
    print("robot lm  t_first  n  range  r_err  b_err  pos_e  head_e(deg)  init_est init_true final")
    for w in rows:
        print(f"{names[w['robot']]} {w['landmark']:3d} {w['t_first']:7.1f} {w['n_sightings']:4d} "
              f"{w['range']:5.2f} "
              f"{w['range_err']:+6.2f} {w['bearing_err']:+6.3f} {w['pos_err_at_init']:6.3f} "
              f"{np.degrees(w['heading_err_at_init']):+7.2f} {w['init_err_est_pose']:8.3f} "
              f"{w['init_err_true_pose']:8.3f} {w['final_err']:6.3f}")
    if a.out:
        with open(a.out, "w") as f:
            json.dump({"robots": robots, "first_sightings": rows, "config": cfg.to_dict()}, f, indent=1)


if __name__ == "__main__":
    main()
