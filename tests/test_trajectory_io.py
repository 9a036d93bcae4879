"""TUM / KITTI export: exact round trips, and evo reads the files with the library's own error."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from evo.core import metrics
from evo.core.trajectory import PosePath3D
from evo.tools import file_interface

from ssavlad_torch.evaluation.metrics import error_stats, position_errors
from ssavlad_torch.geometry import wrap_angle_np
from ssavlad_torch.trajectory_io import read_kitti, read_tum, write_kitti, write_tum


def _poses(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.05, 0.5, n))
    p = np.stack([rng.normal(0, 10, n), rng.normal(0, 10, n), rng.uniform(-np.pi, np.pi, n)], 1)
    return t, p


def _evo_ape(ref: PosePath3D, est: PosePath3D) -> dict[str, float]:
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    return ape.get_all_statistics()


def test_round_trip_is_exact(tmp_path) -> None:
    t, p = _poses(50, 0)
    write_tum(tmp_path / "a.tum", t, p)
    write_kitti(tmp_path / "a.kitti", p)
    t2, p2 = read_tum(tmp_path / "a.tum")
    assert np.array_equal(t2, t) and np.array_equal(p2[:, :2], p[:, :2])
    assert np.abs(wrap_angle_np(p2[:, 2] - p[:, 2])).max() < 1e-12
    p3 = read_kitti(tmp_path / "a.kitti")
    assert np.array_equal(p3[:, :2], p[:, :2]) and np.abs(wrap_angle_np(p3[:, 2] - p[:, 2])).max() < 1e-12


def test_evo_reads_tum_and_its_ape_is_ours(tmp_path) -> None:
    t, gt = _poses(80, 1)
    est = gt + np.random.default_rng(2).normal(0, [0.3, 0.2, 0.05], gt.shape)
    write_tum(tmp_path / "gt.tum", t, gt)
    write_tum(tmp_path / "est.tum", t, est)
    ref, e = (file_interface.read_tum_trajectory_file(str(tmp_path / n)) for n in ("gt.tum", "est.tum"))
    assert np.array_equal(ref.timestamps, t)
    assert np.allclose(ref.positions_xyz, np.c_[gt[:, :2], np.zeros(len(t))], atol=0, rtol=0)
    yaw = np.array([np.arctan2(R[1, 0], R[0, 0]) for R in (T[:3, :3] for T in ref.poses_se3)])
    assert np.abs(wrap_angle_np(yaw - gt[:, 2])).max() < 1e-12
    evo = _evo_ape(ref, e)
    err, ok = position_errors(torch.from_numpy(est[:, :2]), torch.from_numpy(gt[:, :2]))
    ours = error_stats(err, ok, dim=None, ddof=0)
    for k in ("rmse", "mean", "median", "max"):
        assert abs(evo[k] - float(ours[k])) < 1e-9, k
    assert abs(evo["std"] - float(ours["std"])) < 1e-9  # evo's std is the population std (ddof 0)


def test_evo_reads_kitti_and_its_ape_is_ours(tmp_path) -> None:
    _, gt = _poses(40, 3)
    est = gt.copy()
    est[:, :2] += 0.5
    write_kitti(tmp_path / "gt.kitti", gt)
    write_kitti(tmp_path / "est.kitti", est)
    ref, e = (file_interface.read_kitti_poses_file(str(tmp_path / n)) for n in ("gt.kitti", "est.kitti"))
    evo = _evo_ape(ref, e)
    assert abs(evo["rmse"] - np.sqrt(0.5)) < 1e-9 and abs(evo["max"] - np.sqrt(0.5)) < 1e-9
    err, ok = position_errors(torch.from_numpy(est[:, :2]), torch.from_numpy(gt[:, :2]))
    assert abs(evo["rmse"] - float(error_stats(err, ok, dim=None, ddof=0)["rmse"])) < 1e-9


def test_bad_poses_are_refused_naming_the_index(tmp_path) -> None:
    t, p = _poses(5, 4)
    p[3, 1] = np.nan
    with pytest.raises(ValueError, match=r"poses\[3\]: not finite"):
        write_tum(tmp_path / "x.tum", t, p)
    with pytest.raises(ValueError, match=r"poses\[3\]"):
        write_kitti(tmp_path / "x.kitti", p)
    with pytest.raises(ValueError, match="expected shape"):
        write_kitti(tmp_path / "x.kitti", p[:, :2])
    assert not (tmp_path / "x.tum").exists() and not (tmp_path / "x.kitti").exists()
