"""The sensor's sighting noise for the per-robot EKF-SLAM (evaluation/mrclam_sightings.py, the config's
``slam.sigma_*``, ``ssavlad mrclam calibrate-sightings``; issue 13, stage 8)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from ssavlad_torch.cli import main
from ssavlad_torch.config import ConfigError, load_config
from ssavlad_torch.datasets.mrclam import load_mrclam
from ssavlad_torch.datasets.types import Dataset, PointSet, PoseTrack, RobotLog, Sightings
from ssavlad_torch.evaluation.mrclam import (
    MrclamConfig,
    RangeBearingConfig,
    SlamConfig,
    _range_bearing_stream,
    prepare_mrclam,
)
from ssavlad_torch.evaluation.mrclam_sightings import fit_sighting_noise, robust_std, sighting_residuals
from ssavlad_torch.evaluation.mrclam_tune import subset_dataset

TRUE = (0.02, 0.03, 0.008)  # the simulated sensor: range std 0.02 + 0.03 r m, bearing std 0.008 rad


def _world(seed: int = 0, n: int = 6000, outliers: float = 0.02) -> Dataset:
    """One robot on a circle sighting 6 landmarks with :data:`TRUE`'s noise, plus misread sightings
    (uniform bearing and range) in a share ``outliers``; Vicon at 100 Hz."""
    rng = np.random.default_rng(seed)
    lm = rng.uniform(-4, 4, size=(6, 2))
    tg = np.linspace(0, 600, 60001)
    gt = PoseTrack(tg, 2 * np.cos(tg / 30), 2 * np.sin(tg / 30), np.angle(np.exp(1j * (tg / 30 + np.pi / 2))))
    t = np.sort(rng.uniform(1, 599, n))
    k = rng.integers(0, 6, n)
    pose, _ = gt.interp(t)
    d = lm[k] - pose[:, :2]
    r = np.hypot(d[:, 0], d[:, 1])
    b = np.arctan2(d[:, 1], d[:, 0]) - pose[:, 2]
    z_r = r + rng.normal(0, 1, n) * (TRUE[0] + TRUE[1] * r)
    z_b = np.angle(np.exp(1j * (b + rng.normal(0, TRUE[2], n))))
    bad = rng.random(n) < outliers
    z_r[bad], z_b[bad] = rng.uniform(0.5, 8, bad.sum()), rng.uniform(-np.pi, np.pi, bad.sum())
    robot = RobotLog(name="Robot1", ground_truth=gt, sightings=Sightings(t, k, z_r, z_b))
    return Dataset(name="sim", root=Path("."), robots=[robot, RobotLog(name="Robot2")],
                   landmarks=PointSet(np.arange(6, 12), lm))


def test_fit_recovers_the_simulated_sensor_noise_despite_misread_sightings() -> None:
    fit = fit_sighting_noise(_world())
    np.testing.assert_allclose([fit.sigma_range + 3 * fit.sigma_range_per_m, fit.sigma_range_per_m,
                                fit.sigma_bearing], [TRUE[0] + 3 * TRUE[1], TRUE[1], TRUE[2]], rtol=0.1)
    assert fit.sightings == 6000 and fit.bin_count.sum() == 6000 and len(fit.bin_count) == 8
    assert np.all(np.diff(fit.bin_range) > 0)


def test_residuals_equal_a_plain_loop_over_sightings() -> None:
    ds = _world(n=50)
    res = sighting_residuals(ds)
    s, gt, lm = ds.robots[0].sightings, ds.robots[0].ground_truth, ds.landmarks.xy
    for i in range(len(s)):  # the reference, one sighting at a time
        x = np.interp(s.t[i], gt.t, gt.x)
        y = np.interp(s.t[i], gt.t, gt.y)
        th = gt.interp(s.t[i : i + 1])[0][0, 2]
        dx, dy = lm[s.landmark[i]] - (x, y)
        assert res.true_range[i] == pytest.approx(np.hypot(dx, dy), abs=1e-9)
        assert res.range_residual[i] == pytest.approx(s.range[i] - np.hypot(dx, dy), abs=1e-9)
        eb = (s.bearing[i] - np.arctan2(dy, dx) + th + np.pi) % (2 * np.pi) - np.pi
        assert res.bearing_residual[i] == pytest.approx(eb, abs=1e-9)
    assert res.without_truth == {"Robot1": 0}


def test_sightings_outside_the_ground_truth_are_counted_and_too_few_raise() -> None:
    ds = _world(n=100)
    r = ds.robots[0]
    cut = dataclasses.replace(r, ground_truth=PoseTrack(*(getattr(r.ground_truth, k)[:30001]
                                                          for k in ("t", "x", "y", "theta"))))
    res = sighting_residuals(dataclasses.replace(ds, robots=[cut]))
    assert res.without_truth["Robot1"] == int((r.sightings.t > 300).sum()) > 0
    assert len(res) == 100 - res.without_truth["Robot1"]
    with pytest.raises(ValueError, match=r"sim: 0 landmark sightings with ground truth \(0 without\)"):
        fit_sighting_noise(dataclasses.replace(ds, robots=[RobotLog(name="Robot9")]))
    assert robust_std(np.array([])) != robust_std(np.array([]))  # NaN for no residuals


def test_slam_noise_overrides_only_what_is_set() -> None:
    rb = RangeBearingConfig()
    assert SlamConfig().range_bearing(rb) == rb
    got = SlamConfig(sigma_range=0.0, sigma_range_per_m=0.04).range_bearing(rb)
    assert (got.sigma_range, got.sigma_range_per_m, got.sigma_bearing) == (0.0, 0.04, rb.sigma_bearing)
    with pytest.raises(ValueError, match="zero at every range"):
        SlamConfig(sigma_range=0.0).range_bearing(rb)


@pytest.mark.parametrize("key,value,why", [("sigma_range", -1.0, ">= 0"), ("sigma_bearing", 0.0, "> 0"),
                                           ("sigma_range_per_m", float("inf"), "finite")])
def test_bad_values_name_the_key(key: str, value: float, why: str) -> None:
    with pytest.raises(ConfigError, match=rf"slam\.{key}: expected .*{why}"):
        load_config(MrclamConfig, data={"slam": {key: value}})


@pytest.fixture(scope="module")
def part6(mrclam_dir: Path) -> Dataset:
    return subset_dataset(load_mrclam(mrclam_dir), ["Robot2", "Robot3"], (0.0, 0.1))


def test_cli_writes_a_config_whose_noise_reaches_the_per_robot_stream(part6: Dataset, mrclam_dir: Path,
                                                                       tmp_path: Path, capsys) -> None:
    out = tmp_path / "sightings.yaml"
    assert main(["mrclam", "calibrate-sightings", str(mrclam_dir), "--robots", "Robot2,Robot3",
                 "--time-fraction", "0,0.1", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    want = fit_sighting_noise(part6).rounded(4)
    assert f"slam.sigma_range {want[0]:.4g} m + slam.sigma_range_per_m {want[1]:.4g}" in printed
    cfg = load_config(MrclamConfig, out)
    assert (cfg.slam.sigma_range, cfg.slam.sigma_range_per_m, cfg.slam.sigma_bearing) == want
    assert dataclasses.replace(cfg, slam=SlamConfig()) == MrclamConfig()
    setup = prepare_mrclam(part6, cfg)
    per_robot = _range_bearing_stream(setup, cfg.slam.range_bearing(cfg.range_bearing))
    known_map = _range_bearing_stream(setup)
    v = per_robot.valid
    rng = setup.s_range[v]
    torch.testing.assert_close(per_robot.R[v][:, 0, 0], (want[0] + want[1] * rng) ** 2)
    torch.testing.assert_close(per_robot.R[v][:, 1, 1], torch.full_like(rng, want[2] ** 2))
    assert torch.equal(known_map.R[v][:, 0, 0], torch.full_like(rng, cfg.range_bearing.sigma_range ** 2))


def test_cli_fit_error_is_one_line(tmp_path: Path, capsys) -> None:
    (tmp_path / "Barcodes.dat").write_text("# subject barcode\n1 5\n6 72\n")
    (tmp_path / "Landmark_Groundtruth.dat").write_text("# s x y sx sy\n6 1.0 2.0 0.0 0.0\n")
    (tmp_path / "Robot1_Odometry.dat").write_text("# t v w\n0 0 0\n1 0 0\n")
    (tmp_path / "Robot1_Groundtruth.dat").write_text("# t x y th\n0 0 0 0\n1 0 0 0\n")
    (tmp_path / "Robot1_Measurement.dat").write_text("# t barcode r b\n0.5 72 2.2 0.1\n")
    code = main(["mrclam", "calibrate-sightings", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code != 0 and len(err) == 1, err
    assert "calibrate-sightings" in err[0], err
    assert "0 landmark sightings with ground truth (1 without)" in err[0], err


def test_zero_range_noise_is_one_config_error_naming_the_keys() -> None:
    keys = r"slam\.sigma_range / slam\.sigma_range_per_m"
    with pytest.raises(ConfigError, match=keys + r": .*zero at every range"):
        load_config(MrclamConfig, data={"slam": {"sigma_range": 0.0}})
    load_config(MrclamConfig, data={"slam": {"sigma_range": 0.0, "sigma_range_per_m": 0.03}})  # a line: fine


def test_cli_degenerate_fit_is_one_line(tmp_path: Path, capsys) -> None:
    (tmp_path / "Barcodes.dat").write_text("# subject barcode\n1 5\n6 72\n")
    (tmp_path / "Landmark_Groundtruth.dat").write_text("# s x y sx sy\n6 1.0 2.0 0.0 0.0\n")
    (tmp_path / "Robot1_Odometry.dat").write_text("# t v w\n0 0 0\n2 0 0\n")
    gt = "".join(f"{0.1 * i:.1f} 0 0 0\n" for i in range(21))
    (tmp_path / "Robot1_Groundtruth.dat").write_text("# t x y th\n" + gt)
    r, b = np.sqrt(5.0), np.arctan2(2.0, 1.0)
    exact = "".join(f"{0.05 * (i + 1):.2f} 72 {r:.12f} {b:.12f}\n" for i in range(30))
    (tmp_path / "Robot1_Measurement.dat").write_text("# t barcode r b\n" + exact)  # noise-free: every std 0
    code = main(["mrclam", "calibrate-sightings", str(tmp_path), "--out", str(tmp_path / "s.yaml")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code != 0 and len(err) == 1 and "the fitted noise is unusable" in err[0], err
    assert not (tmp_path / "s.yaml").exists()
