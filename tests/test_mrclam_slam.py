"""EKF-SLAM on MRCLAM (evaluation/mrclam_slam.py): map fusion and SE(2) alignment against plain
references (a loop, evo), the landmark report, and the JSON keys on real Dataset6 data (a slice)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from evo.core.geometry import umeyama_alignment

from ssavlad_torch.config import load_config
from ssavlad_torch.datasets.mrclam import load_mrclam
from ssavlad_torch.datasets.types import Odometry, PoseTrack, Sightings
from ssavlad_torch.evaluation.mrclam import (
    SLAM_VARIANTS,
    MrclamConfig,
    evaluate_mrclam,
    prepare_mrclam,
    run_variant,
)
from ssavlad_torch.evaluation.mrclam_slam import fuse_maps, landmark_report, rigid_align_2d
from ssavlad_torch.evaluation.sweep import _Timer

f64 = torch.float64


def _first_seconds(ds, seconds: float):
    """The dataset cut to its first ``seconds`` (every robot's logs), to keep the filter runs short."""
    t0 = min(r.odometry.t[0] for r in ds.robots)
    robots = []
    for r in ds.robots:
        od, gt, s = r.odometry, r.ground_truth, r.sightings
        a, b, c = od.t < t0 + seconds, gt.t < t0 + seconds, s.t < t0 + seconds
        robots.append(dataclasses.replace(
            r, odometry=Odometry(od.t[a], od.v[a], od.omega[a]),
            ground_truth=PoseTrack(gt.t[b], gt.x[b], gt.y[b], gt.theta[b]),
            sightings=Sightings(s.t[c], s.landmark[c], s.range[c], s.bearing[c])))
    return dataclasses.replace(ds, robots=robots)


@pytest.fixture(scope="module")
def slice6(mrclam_dir):
    return _first_seconds(load_mrclam(mrclam_dir), 25.0)


def test_fuse_maps_against_a_loop() -> None:
    gen = torch.Generator().manual_seed(0)
    B, L = 4, 5
    xy = torch.randn(B, L, 2, generator=gen, dtype=f64)
    A = torch.randn(B, L, 2, 2, generator=gen, dtype=f64)
    cov = A @ A.transpose(-1, -2) + 0.1 * torch.eye(2, dtype=f64)
    ini = torch.rand(B, L, generator=gen) > 0.3
    ini[:, 4] = False  # no map has landmark 4
    xy[~ini] = float("nan")
    m, P, ok = fuse_maps(xy, cov, ini)
    assert ok.tolist() == ini.any(0).tolist()
    for i in range(L):
        if not ini[:, i].any():
            assert bool(torch.isnan(m[i]).all() and torch.isnan(P[i]).all())
            continue
        info = sum(torch.linalg.inv(cov[b, i]) for b in range(B) if ini[b, i])
        vec = sum(torch.linalg.inv(cov[b, i]) @ xy[b, i] for b in range(B) if ini[b, i])
        torch.testing.assert_close(P[i], torch.linalg.inv(info))
        torch.testing.assert_close(m[i], torch.linalg.solve(info, vec))


def test_rigid_alignment_against_evo_umeyama() -> None:
    gen = torch.Generator().manual_seed(1)
    true = torch.randn(15, 2, generator=gen, dtype=f64) * 4
    a = 0.3
    Rot = torch.tensor([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]], dtype=f64)
    noise = 0.05 * torch.randn(15, 2, generator=gen, dtype=f64)
    est = (true - torch.tensor([1.0, -2.0], dtype=f64)) @ Rot + noise
    R_, t_ = rigid_align_2d(est, true)
    r_evo, t_evo, c = umeyama_alignment(est.numpy().T, true.numpy().T, with_scale=False)
    np.testing.assert_allclose(R_.numpy(), r_evo, atol=1e-12)
    np.testing.assert_allclose(t_.numpy(), t_evo, atol=1e-12)
    assert c == 1.0
    assert float((est @ R_.T + t_ - true).norm(dim=-1).max()) < 0.2


def test_landmark_report_by_hand() -> None:
    true = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0]])
    xy = torch.tensor([[[0.3, 0.4], [2.0, 0.0], [9.0, 9.0]],
                       [[0.0, 0.0], [2.0, 1.0], [0.0, 2.0]]], dtype=f64)
    ini = torch.tensor([[True, True, False], [True, True, True]])
    rep = landmark_report(xy, ini, true, np.array([6, 7, 8]), ["A", "B"])
    e = np.array([0.5, 0.0, 0.0, 1.0, 0.0])
    assert rep["n"] == 5 and rep["initialized"] == 5 and rep["landmarks"] == 6
    np.testing.assert_allclose([rep["mean"], rep["rmse"], rep["max"], rep["std"]],
                               [e.mean(), np.sqrt((e ** 2).mean()), 1.0, e.std(ddof=1)])
    assert rep["per_landmark"] == pytest.approx({"6": 0.25, "7": 0.5, "8": 0.0})
    assert rep["per_map"]["A"]["n"] == 2 and rep["per_map"]["B"]["mean"] == pytest.approx(1 / 3)
    np.testing.assert_allclose(rep["mean_offset"], [(0.3 + 0.0 + 0.0 + 0.0) / 5, (0.4 + 1.0) / 5])
    assert rep["aligned_se2"]["mean"] <= rep["mean"]  # the best rigid fit cannot be worse


def test_slam_variants_json_keys_and_landmark_errors_on_dataset6(slice6) -> None:
    """The JSON layout: variants/<slam variant>/overall/{rmse, mean, ...} as every variant, plus
    landmarks/{mean, rmse, max}; the numbers match the maps the runs return; fused keeps ekf_slam's
    trajectories; every map is in Vicon's frame (no alignment in the headline numbers)."""
    out = evaluate_mrclam(slice6, MrclamConfig(), variants=SLAM_VARIANTS)
    setup = prepare_mrclam(slice6, MrclamConfig())  # the runs again (the fused one reuses ekf_slam's)
    true = torch.as_tensor(slice6.landmarks.xy)
    for v in SLAM_VARIANTS:
        e = out["variants"][v]
        assert {"rmse", "mean", "median", "std", "max", "n"} <= set(e["overall"])
        lm = e["landmarks"]
        assert {"mean", "rmse", "max", "median", "std", "n", "per_landmark", "aligned_se2"} <= set(lm)
        assert set(lm["per_landmark"]) == {str(i) for i in slice6.landmarks.ids}
        assert lm["n"] > 0 and lm["max"] < 5.0, (v, lm)  # a 25 s slice: some landmarks seen once, far
        _, _, _, res, _ = run_variant(setup, v)
        err = (res.landmarks - true).norm(dim=-1)[res.landmark_initialized].numpy()
        np.testing.assert_allclose([lm["mean"], lm["max"]], [err.mean(), err.max()])
        assert e["filter"]["landmarks"]["accepted"] and sum(e["filter"]["landmarks"]["accepted"]) > 0
    assert set(out["variants"]["ekf_slam"]["landmarks"]["per_map"]) == set(out["robots"])
    assert out["variants"]["ekf_slam_fused"]["overall"] == out["variants"]["ekf_slam"]["overall"]
    assert out["variants"]["ekf_slam_shared"]["landmarks"]["landmarks"] == len(true)


@pytest.mark.slow
def test_real_data_dataset6_slam_maps(mrclam_dir) -> None:
    """The full Dataset6 run (minutes; docs/results.md, "Per-robot EKF-SLAM") with the commands as
    given (``configs/mrclam_odometry_uncalibrated.yaml``; the floors were written for them): the
    shared map and the fused per-robot maps reach the issue's goal (mean landmark error <= 0.30
    m, unaligned; measured 0.074 and 0.215 m), the per-robot maps are within the issue's online
    target (<= 0.55 m; 0.378 m with first-estimates Jacobians, 1.227 m without) but worse than
    fused, and the shared map helps the robots too. With the default odometry calibration (stage
    6) the per-robot and fused maps miss these floors (0.780 and 0.434 m: Robot1 loses its heading),
    as docs/results.md reports; the shared map keeps them (0.068 m)."""
    uncalibrated = Path(__file__).parents[1] / "configs" / "mrclam_odometry_uncalibrated.yaml"
    cfg = load_config(MrclamConfig, uncalibrated)
    out = evaluate_mrclam(mrclam_dir, cfg, variants=SLAM_VARIANTS)
    v = out["variants"]
    lm = {name: v[name]["landmarks"] for name in SLAM_VARIANTS}
    assert lm["ekf_slam_shared"]["n"] == 15 and lm["ekf_slam_fused"]["n"] == 15
    assert lm["ekf_slam_shared"]["mean"] <= 0.30 and lm["ekf_slam_fused"]["mean"] <= 0.30, lm
    assert lm["ekf_slam_fused"]["mean"] < lm["ekf_slam"]["mean"] <= 0.55, lm
    assert v["ekf_slam_shared"]["overall"]["rmse"] < v["ekf_slam"]["overall"]["rmse"]


def test_sweep_rows_carry_the_feature_error_of_slam_variants(monkeypatch, mrclam_dir) -> None:
    """The sweep's MRCLAM unit writes ``feat_*`` rows (Table 1's feature error) for SLAM variants
    only, from their ``landmarks`` entry."""
    from ssavlad_torch.evaluation import kind_mrclam
    from ssavlad_torch.evaluation.sweep_config import DatasetSpec

    lm = {"mean": 0.2, "rmse": 0.25, "median": 0.18, "std": 0.05, "max": 0.4, "n": 15}
    fake = {"variants": {"ekf_range_bearing": {"overall": {"rmse": 0.2, "n": 10}},
                         "ekf_slam_shared": {"overall": {"rmse": 0.3, "n": 10}, "landmarks": lm}}}
    monkeypatch.setattr(kind_mrclam, "evaluate_mrclam", lambda *a, **k: fake)

    class Cfg:
        seeds = [0]

    spec = DatasetSpec(name="Dataset6", kind="mrclam", path=str(mrclam_dir))
    runner = kind_mrclam.MrclamRunner.__new__(kind_mrclam.MrclamRunner)
    runner.spec, runner.cfg, runner.timer, runner.progress = spec, Cfg(), _Timer(), False
    runner.mrclam, runner.unit = MrclamConfig(), "unit"
    (_, (rows, _)), = list(runner.run(["unit"]))
    got = {(r.method, r.metric): r.value for r in rows}
    assert got[("EKF-SLAM, one shared map", "feat_mean")] == 0.2
    assert got[("EKF-SLAM, one shared map", "feat_std")] == 0.05
    assert not any(m.startswith("feat") for (meth, m) in got if meth.startswith("EKF range"))
    assert got[("EKF range-bearing (landmarks)", "pos_rmse")] == 0.2
