"""The sweep's landmark sightings: Eq. 20 (LandmarkPose) where the data gives relative orientations,
range-bearing where not, and the sighting noise calibrated on the calibration traversal."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ssavlad_torch.datasets.types import Dataset, PointSet, PoseTrack, RobotLog, Sightings
from ssavlad_torch.ekf import BatchedEKF
from ssavlad_torch.evaluation.kind_world_landmarks import (
    calibrate_sighting_noise,
    landmark_model_kind,
    landmark_stream,
)
from ssavlad_torch.evaluation.sweep_config import LandmarkFilterSpec
from ssavlad_torch.observation import LandmarkPose, RangeBearing

LM_XY = np.array([[4.0, 1.0], [1.0, 5.0]])
LM_THETA = np.array([math.pi, -math.pi / 2])   # facing the origin's side of the room


def _sightings_from(pose: np.ndarray, lm: np.ndarray, rng, sr: float, sb: float, st: float) -> Sightings:
    d = LM_XY[lm] - pose[:, :2]
    r = np.hypot(d[:, 0], d[:, 1]) + rng.normal(0, sr, len(lm))
    b = np.arctan2(d[:, 1], d[:, 0]) - pose[:, 2] + rng.normal(0, sb, len(lm))
    th = LM_THETA[lm] - pose[:, 2] + rng.normal(0, st, len(lm))
    wrap = lambda a: (a + math.pi) % (2 * math.pi) - math.pi  # noqa: E731
    return Sightings(t=np.arange(len(lm)) * 0.1, landmark=lm, range=r, bearing=wrap(b), rel_theta=wrap(th))


def _cal_run(n: int, rng, sr=0.15, sb=0.03, st=0.05) -> RobotLog:
    t = np.arange(n) * 0.1
    pose = np.stack([1.0 + 0.5 * np.sin(t / 7), 1.5 + 0.3 * np.cos(t / 5), 0.3 * np.sin(t / 3)], 1)
    gt = PoseTrack(t=t, x=pose[:, 0], y=pose[:, 1], theta=pose[:, 2])
    sights = _sightings_from(pose, np.arange(n) % 2, rng, sr, sb, st)
    return RobotLog("cal0", ground_truth=gt, sightings=sights)


def _dataset(robots: list[RobotLog], theta=LM_THETA) -> Dataset:
    lms = PointSet(ids=[1, 2], xy=LM_XY, theta=theta)
    return Dataset(name="hand", root=None, robots=robots, landmarks=lms)


def test_calibration_recovers_the_sighting_noise() -> None:
    rng = np.random.default_rng(0)
    cal = _cal_run(4000, rng)
    got = calibrate_sighting_noise([cal], _dataset([cal]), LandmarkFilterSpec())
    for key, want in (("sigma_range", 0.15), ("sigma_bearing", 0.03), ("sigma_rel_theta", 0.05)):
        assert got[key] == pytest.approx(want, rel=0.05), key
        assert got[f"{key}_n"] == 4000
    fixed = calibrate_sighting_noise([cal], _dataset([cal]), LandmarkFilterSpec(sigma_range=0.2))
    assert fixed["sigma_range"] == 0.2 and fixed["sigma_range_source"] == "config"


def test_model_is_eq20_where_the_data_gives_orientations_else_range_bearing() -> None:
    rng = np.random.default_rng(1)
    cal = _cal_run(50, rng)
    assert landmark_model_kind(_dataset([cal]), LandmarkFilterSpec()) == "pose"
    no_theta = _dataset([cal], theta=np.full(2, np.nan))          # MRCLAM: cylinders, no orientation
    assert landmark_model_kind(no_theta, LandmarkFilterSpec()) == "range_bearing"
    with pytest.raises(ValueError, match=r"\(Eq. 20\) needs landmark orientations"):
        landmark_model_kind(no_theta, LandmarkFilterSpec(model="pose"))
    stream, info = landmark_stream([cal], [cal], no_theta, LandmarkFilterSpec())
    assert isinstance(stream.model, RangeBearing) and info["model"] == "range_bearing"


def test_eq20_update_in_the_sweep_equals_a_hand_built_one() -> None:
    """The sweep's landmark stream (z, R, model) through the filter's update equals Eq. 20's EKF
    update written out by hand: h and z from the paper's formula, H by finite differences of that
    plain h, K = P H^T (H P H^T + R)^-1, Joseph form."""
    rng = np.random.default_rng(2)
    cal = _cal_run(400, rng)
    x_r = np.array([1.0, 2.0, 0.4])
    query = RobotLog("query0", sightings=Sightings(
        t=np.array([0.0, 0.1]), landmark=np.array([0, 0]), range=np.array([3.1, 3.05]),
        bearing=np.array([-0.70, -0.72]), rel_theta=np.array([2.70, 2.78])))
    stream, info = landmark_stream([query], [cal], _dataset([cal, query]), LandmarkFilterSpec())
    assert isinstance(stream.model, LandmarkPose) and info["model"] == "pose"
    sr, sb, st = info["sigma_range"], info["sigma_bearing"], info["sigma_rel_theta"]
    # z and R of the second sighting, by hand
    r, b, rel = 3.05, -0.72, 2.78
    z = np.array([r * math.cos(b), r * math.sin(b), rel])
    J = np.array([[math.cos(b), -r * math.sin(b)], [math.sin(b), r * math.cos(b)]])
    R = np.zeros((3, 3))
    R[:2, :2] = J @ np.diag([sr**2, sb**2]) @ J.T
    R[2, 2] = st**2
    np.testing.assert_allclose(stream.z[0, 1].numpy(), z, rtol=0, atol=1e-12)
    np.testing.assert_allclose(stream.R[0, 1].numpy(), R, rtol=0, atol=1e-15)
    # the filter: the first sighting initialises landmark 0, the second updates
    P0 = torch.diag(torch.tensor([0.04, 0.04, 0.01], dtype=torch.float64))
    ekf = BatchedEKF(torch.from_numpy(x_r)[None], P0, num_landmarks=2)
    lm = torch.tensor([0])
    ekf.update(stream.z[:, 0], stream.model, stream.R[:, 0], landmark=lm)
    x, P = ekf.x[0].numpy().copy(), ekf.P[0].numpy().copy()
    ekf.update(stream.z[:, 1], stream.model, stream.R[:, 1], landmark=lm)

    def h(s: np.ndarray) -> np.ndarray:  # Eq. 20, from the paper
        dx, dy = s[3] - s[0], s[4] - s[1]
        c, sn = math.cos(s[2]), math.sin(s[2])
        return np.array([c * dx + sn * dy, -sn * dx + c * dy, LM_THETA[0] - s[2]])

    H = np.zeros((3, len(x)))
    for j in range(len(x)):
        e = np.zeros(len(x))
        e[j] = 1e-6
        H[:, j] = (h(x + e) - h(x - e)) / 2e-6
    nu = z - h(x)
    nu[2] = (nu[2] + math.pi) % (2 * math.pi) - math.pi
    K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
    I_KH = np.eye(len(x)) - K @ H
    np.testing.assert_allclose(ekf.x[0].numpy(), x + K @ nu, rtol=0, atol=1e-8)
    np.testing.assert_allclose(ekf.P[0].numpy(), I_KH @ P @ I_KH.T + K @ R @ K.T, rtol=0, atol=1e-9)
    # and the initialisation put the landmark where the first sighting says (by hand)
    r0, b0 = 3.1, -0.70
    want = x_r[:2] + r0 * np.array([math.cos(x_r[2] + b0), math.sin(x_r[2] + b0)])
    np.testing.assert_allclose(x[3:5], want, rtol=0, atol=1e-12)


def test_too_few_calibration_sightings_add_the_database_traversal_or_fail_naming_the_key() -> None:
    rng = np.random.default_rng(4)
    cal, db = _cal_run(5, rng), _cal_run(300, rng)
    db.name = "db"
    ds = _dataset([cal, db])
    got = calibrate_sighting_noise([cal], ds, LandmarkFilterSpec(), fallback=[db])
    assert got["sigma_range_n"] == 305 and "'db'" in got["sigma_range_source"]
    with pytest.raises(ValueError, match="filter.landmarks.sigma_range is null"):
        calibrate_sighting_noise([cal], ds, LandmarkFilterSpec())
