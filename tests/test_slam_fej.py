"""First-estimates Jacobians for EKF-SLAM (ekf/first_estimates.py; FEJ-EKF): the batched filter
against a plain per-trajectory numpy FEJ-EKF-SLAM written from the equations, composite windows
against step-by-step prediction, and on MRCLAM Robot2 the property the fix is for (no spurious
heading information) and its effect on the map."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from ssavlad_torch.datasets.mrclam import load_mrclam
from ssavlad_torch.datasets.types import Odometry
from ssavlad_torch.ekf import BatchedEKF
from ssavlad_torch.evaluation.mrclam import MrclamConfig, SlamConfig, _range_bearing_stream, prepare_mrclam
from ssavlad_torch.evaluation.mrclam_slam import run_slam_variant
from ssavlad_torch.evaluation.mrclam_tune import subset_dataset
from ssavlad_torch.fusion import Stream, make_grid, run_filter
from ssavlad_torch.motion import DiffDrive
from ssavlad_torch.observation import RangeBearing

f64 = torch.float64
MOTION = DiffDrive(0.26, alpha=(0.5, 0.02, 0.8, 0.5))
LANDMARKS = np.array([[3.0, 1.0], [1.0, 4.0], [-2.0, 2.5]])
R_Z = np.diag([0.05**2, 0.02**2])


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


def _simulate(T: int, B: int, seed: int):
    """Wheel travels (B, T, 2) of a robot driving an arc, and per step a sighting of landmark
    ``(k // 4) % 3`` (range-bearing from the true pose, plus noise) on 2 steps of 3."""
    gen = np.random.default_rng(seed)
    u = np.stack([np.full(T, 0.05), np.full(T, 0.06)], -1)[None].repeat(B, 0)
    u = u + gen.normal(0, 0.003, (B, T, 2))
    # the true poses (B, T, 3) after each step
    true = MOTION.pose_trajectory(torch.zeros(B, 3, dtype=f64), torch.as_tensor(u)).numpy()[:, 1:]
    z = np.full((B, T, 2), np.nan)
    lm = (np.arange(T) // 4) % 3
    for k in range(T):
        if k % 3 == 2:
            continue
        d = LANDMARKS[lm[k]] - true[:, k, :2]
        z[:, k, 0] = np.hypot(d[:, 0], d[:, 1]) + gen.normal(0, 0.05, B)
        z[:, k, 1] = np.arctan2(d[:, 1], d[:, 0]) - true[:, k, 2] + gen.normal(0, 0.02, B)
    return u, z, lm


def _reference(u: np.ndarray, z: np.ndarray, lm: np.ndarray, P0: np.ndarray):
    """A plain FEJ-EKF-SLAM of one trajectory (Huang et al. 2008), written from the equations:
    ``Phi = [[1, 0, -(y' - y_prior)], [0, 1, x' - x_prior], [0, 0, 1]]`` with ``x_prior`` the previous
    step's prior pose; ``H`` at the step's prior pose and the landmark's first estimate; the
    inverse observation for a first sighting; Joseph-form updates. Motion mean and process noise
    from the model (not what is tested)."""
    L = len(LANDMARKS)
    n = 3 + 2 * L
    x, P = np.zeros(n), np.zeros((n, n))
    P[:3, :3] = P0
    prior = x[:3].copy()
    first, seen = np.zeros((L, 2)), np.zeros(L, bool)
    for k in range(u.shape[0]):
        xt, ut = torch.as_tensor(x[None, :3]), torch.as_tensor(u[None, k])
        new = MOTION.f(xt, ut)[0].numpy()
        Q = MOTION.noise(xt, ut)[0].numpy()
        Phi = np.eye(n)
        Phi[0, 2], Phi[1, 2] = -(new[1] - prior[1]), new[0] - prior[0]
        P = Phi @ P @ Phi.T
        P[:3, :3] += Q
        x[:3] = new
        prior = new.copy()
        if np.isnan(z[k, 0]):
            continue
        i, (r, b) = lm[k], z[k]
        c = slice(3 + 2 * i, 5 + 2 * i)
        if not seen[i]:
            a = x[2] + b
            x[c] = x[:2] + r * np.array([np.cos(a), np.sin(a)])
            Gx = np.array([[1, 0, -r * np.sin(a)], [0, 1, r * np.cos(a)]])
            Gz = np.array([[np.cos(a), -r * np.sin(a)], [np.sin(a), r * np.cos(a)]])
            rows = Gx @ P[:3, :]
            P[c, :], P[:, c] = rows, rows.T
            P[c, c] = Gx @ P[:3, :3] @ Gx.T + Gz @ R_Z @ Gz.T
            first[i], seen[i] = x[c], True
            continue
        d = x[c] - x[:2]
        zhat = np.array([np.hypot(*d), np.arctan2(d[1], d[0]) - x[2]])
        dl = first[i] - prior[:2]  # the first-estimates linearisation point
        q = dl @ dl
        H = np.zeros((2, n))
        H[:, :3] = [[-dl[0] / np.sqrt(q), -dl[1] / np.sqrt(q), 0], [dl[1] / q, -dl[0] / q, -1]]
        H[:, c] = -H[:, :2]
        y = np.array([r - zhat[0], _wrap(b - zhat[1])])
        S = H @ P @ H.T + R_Z
        K = P @ H.T @ np.linalg.inv(S)
        x = x + K @ y
        x[2] = _wrap(x[2])
        A = np.eye(n) - K @ H
        P = A @ P @ A.T + K @ R_Z @ K.T
    return x, P


def test_fej_filter_equals_a_plain_fej_ekf_slam_per_trajectory() -> None:
    """Batched FEJ-EKF-SLAM (B = 3, one step at a time) == the numpy loop of each trajectory; and
    it differs from the plain EKF-SLAM (the linearisation points matter on this run)."""
    B, T = 3, 60
    u, z, lm = _simulate(T, B, seed=0)
    P0 = np.diag([0.01, 0.01, 0.05])

    def run(fej: bool) -> BatchedEKF:
        ekf = BatchedEKF(torch.zeros(B, 3, dtype=f64), torch.as_tensor(P0), num_landmarks=3,
                         first_estimates=fej)
        for k in range(T):
            ekf.predict(MOTION, torch.as_tensor(u[:, k]))
            ekf.update(torch.as_tensor(z[:, k]), RangeBearing(), torch.as_tensor(R_Z),
                       landmark=torch.full((B,), int(lm[k])))
        return ekf

    ekf = run(True)
    for b in range(B):
        x_ref, P_ref = _reference(u[b], z[b], lm, P0)
        np.testing.assert_allclose(ekf.x[b].numpy(), x_ref, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ekf.P[b].numpy(), P_ref, rtol=0, atol=1e-9)
    assert (run(False).x - ekf.x).abs().max() > 1e-4


def test_fej_composite_windows_equal_step_by_step() -> None:
    """run_filter's composite predictions over steps without sightings (record_cov=False) give the
    same FEJ run as predicting one step at a time (record_cov=True): the windows' shifts add; also
    for a trajectory that ends early (masked steps)."""
    B, T = 2, 90
    u, z, lm = _simulate(T, B, seed=1)
    z[:, 20:50] = np.nan  # a long stretch without sightings: one composite window
    t = np.arange(T + 1) * 0.1
    ends = (T + 1, 71)  # the second trajectory ends after 70 steps
    odo = [Odometry(t[:e], np.r_[0.0, u[b].mean(1) / 0.1][:e],
                    np.r_[0.0, (u[b, :, 1] - u[b, :, 0]) / 0.26 / 0.1][:e]) for b, e in enumerate(ends)]
    grid = make_grid(odo, dt=0.1, wheel_base=0.26, t_start=[0.0] * B)
    has = ~np.isnan(z[..., 0])
    st = torch.as_tensor(np.where(has, t[None, :T] + 0.1, np.nan))
    stream = Stream(name="lm", t=st, z=torch.as_tensor(z), R=torch.as_tensor(R_Z), valid=torch.as_tensor(has),
                    model=RangeBearing(), landmark=torch.as_tensor(np.broadcast_to(lm, (B, T)).copy()))
    x0, P0 = torch.zeros(B, 3, dtype=f64), torch.diag(torch.tensor([0.01, 0.01, 0.05], dtype=f64))
    runs = [run_filter(grid, MOTION, x0, P0, [stream], num_landmarks=3, record_cov=rc, first_estimates=True)
            for rc in (True, False)]
    torch.testing.assert_close(runs[0].filter.x, runs[1].filter.x, rtol=0, atol=1e-10)
    torch.testing.assert_close(runs[0].filter.P, runs[1].filter.P, rtol=0, atol=1e-10)
    assert runs[0].landmark_initialized.all() and not bool(grid.valid[1, -1])


def test_first_estimates_need_slam_mode() -> None:
    with pytest.raises(ValueError, match="first_estimates"):
        BatchedEKF(torch.zeros(2, 3, dtype=f64), torch.eye(3, dtype=f64), first_estimates=True)


def test_robust_updates_are_refused_with_first_estimates() -> None:
    """A robust or iterated update relinearises at the estimate, which FEJ forbids: a clear error on
    a SLAM re-sighting (the first sighting only initialises), and the standard update still runs."""
    from ssavlad_torch.ekf.robust import UpdateMethod

    ekf = BatchedEKF(torch.zeros(1, 3, dtype=f64), torch.eye(3, dtype=f64) * 0.01, num_landmarks=1,
                     first_estimates=True)
    z, R, lm = torch.tensor([[2.0, 0.3]], dtype=f64), torch.as_tensor(R_Z), torch.tensor([0])
    ekf.update(z, RangeBearing(), R, landmark=lm)  # initialises landmark 0
    with pytest.raises(ValueError, match="first_estimates"):
        ekf.update(z, RangeBearing(), R, landmark=lm, method=UpdateMethod("huber"))
    ekf.update(z, RangeBearing(), R, landmark=lm)
    assert bool(ekf.initialized.all()) and torch.isfinite(ekf.x).all()


def test_fej_gains_no_heading_information() -> None:
    """A robot whose heading is uncertain (prior std 0.5 rad, truly 0.45 rad off) maps and re-sights
    6 landmarks for 200 steps. No sighting says anything about the absolute heading, so its
    variance cannot fall below the prior's: the FEJ filter's does not; the plain EKF-SLAM's falls
    to 0.03 rad (spurious information, the failure of docs/results.md "Per-robot EKF-SLAM")."""
    gen = np.random.default_rng(0)
    lms, T = gen.uniform(-4, 6, (6, 2)), 200
    u = torch.as_tensor(np.stack([np.full(T, 0.05), np.full(T, 0.058)], -1)[None])
    true = MOTION.pose_trajectory(torch.tensor([[0.0, 0.0, 0.45]], dtype=f64), u).numpy()[0, -T:]
    d = lms[None] - true[:, None, :2]  # (T, 6, 2)
    z = np.stack([np.hypot(d[..., 0], d[..., 1]) + gen.normal(0, 0.05, (T, 6)),
                  np.arctan2(d[..., 1], d[..., 0]) - true[:, 2:] + gen.normal(0, 0.02, (T, 6))], -1)
    lowest = {}
    for fej in (False, True):
        P0 = torch.diag(torch.tensor([0.01, 0.01, 0.25], dtype=f64))
        ekf = BatchedEKF(torch.zeros(1, 3, dtype=f64), P0, num_landmarks=6, first_estimates=fej)
        var = []
        for k in range(T):
            ekf.predict(MOTION, u[:, k])
            for i in range(6):
                ekf.update(torch.as_tensor(z[k, i][None]), RangeBearing(), torch.as_tensor(R_Z),
                           landmark=torch.tensor([i]))
                var.append(float(ekf.P[0, 2, 2]))
        lowest[fej] = min(var)
    assert lowest[True] >= 0.25 * (1 - 1e-9) and lowest[False] < 0.01, lowest


def _robot2(mrclam_dir, jacobians: str, frac: float = 0.2):
    """Robot2 of Dataset6, its first 20 % (about 180 s): 47 s without sightings drift its heading by
    26 degrees, then it maps 8 new landmarks, then it re-sights its first ones (docs/results.md,
    "Per-robot EKF-SLAM"). Returns the setup, the ekf_slam result and the 15 landmark errors."""
    ds = subset_dataset(load_mrclam(mrclam_dir), ["Robot2"], (0.0, frac))
    setup = prepare_mrclam(ds, MrclamConfig(slam=SlamConfig(jacobians=jacobians)))
    res = run_slam_variant(setup, "ekf_slam")[3]
    err = (res.landmarks[0] - torch.as_tensor(ds.landmarks.xy)).norm(dim=-1)[res.landmark_initialized[0]]
    return setup, res, err


def test_real_data_fej_map_of_robot2(mrclam_dir) -> None:
    """That run's map with FEJ: the loop closures correct the drifted frame, mean error below 0.5 m
    (0.28 m measured). The plain EKF-SLAM locks the drift into the map: 2.32 m on the same run
    (the slow test below checks both)."""
    err = _robot2(mrclam_dir, "first_estimates")[2]
    assert err.numel() == 15 and float(err.mean()) < 0.5, float(err.mean())


@pytest.mark.slow
def test_real_data_fej_against_plain_ekf_slam_robot2(mrclam_dir) -> None:
    """The same run with both linearisations: the plain EKF-SLAM's map is above 2 m mean and its
    heading variance falls below the initial prior's (2.0 against 2.9 degrees, its heading error then
    40-45 degrees); FEJ's map is below 0.5 m and its heading variance never falls below the prior's."""
    for jac in ("current", "first_estimates"):
        setup, _, err = _robot2(mrclam_dir, jac)
        fej = jac == "first_estimates"
        assert (float(err.mean()) < 0.5) if fej else (float(err.mean()) > 2.0), (jac, float(err.mean()))
        stream = dataclasses.replace(_range_bearing_stream(setup), model=RangeBearing())
        res = run_filter(setup.grid, setup.motion, setup.x0, setup.P0, [stream], num_landmarks=15,
                         record_cov=True, first_estimates=fej)
        var = res.P[0, setup.grid.valid[0], 2, 2]
        assert bool((var >= setup.P0[2, 2] * (1 - 1e-9)).all()) is fej, (jac, float(var.min().sqrt()))
