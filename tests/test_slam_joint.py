"""Shared-map EKF-SLAM (ekf/slam_joint.py, fusion/joint_slam.py): the initialisation against the
inverse observation and autograd, the time and measurement updates against dense hand-built ones,
batched groups against one group at a time, and one robot against BatchedEKF's SLAM."""

from __future__ import annotations

import math

import pytest
import torch
from torch.autograd.functional import jacobian

from ssavlad_torch.datasets.types import Odometry
from ssavlad_torch.ekf.slam_joint import JointSLAM
from ssavlad_torch.fusion import Reacquire, Stream, make_grid, run_filter
from ssavlad_torch.fusion.joint_slam import run_joint_slam
from ssavlad_torch.motion import DiffDrive
from ssavlad_torch.observation import RangeBearing

f64 = torch.float64
MOTION = DiffDrive(0.26, k_x=1e-3, k_y=1e-3, k_s_theta=2e-3, k_theta_theta=1e-3)


def _random_spd(gen: torch.Generator, n: int, scale: float = 0.05) -> torch.Tensor:
    A = torch.randn(n, n, generator=gen, dtype=f64) * scale
    return A @ A.T + 1e-3 * torch.eye(n, dtype=f64)


def _filled(G: int, R: int, L: int, seed: int = 0) -> JointSLAM:
    """A joint filter whose state and covariance are random (every landmark initialised), so every
    cross term is exercised."""
    gen = torch.Generator().manual_seed(seed)
    s = JointSLAM(torch.zeros(G, R, 3, dtype=f64), 0.01 * torch.eye(3, dtype=f64), L)
    s.x = torch.randn(G, s.n, generator=gen, dtype=f64) * 2
    s.x[:, 2:3 * R:3] = torch.rand(G, R, generator=gen, dtype=f64) * 6 - 3
    s.P = torch.stack([_random_spd(gen, s.n) for _ in range(G)])
    s.initialized[:] = True
    return s


def test_initialisation_is_the_inverse_observation_with_its_jacobians_from_autograd() -> None:
    """A first sighting by robot r places the landmark at g(p_r, z); the new covariance is
    J P J^T + J_z R J_z^T with J, J_z the autograd Jacobians of the augmented state (x, g(p_r, z))."""
    G, R, L = 3, 3, 4
    s = _filled(G, R, L, seed=1)
    lm = torch.tensor([1, 3, 0])
    s.initialized[torch.arange(G), lm] = False
    s.x[torch.arange(G)[:, None], 3 * R + 2 * lm[:, None] + torch.arange(2)] = 0.0  # as never seen
    rows = 3 * R + 2 * lm[:, None] + torch.arange(2)
    for g in range(G):
        s.P[g, rows[g], :] = 0.0
        s.P[g, :, rows[g]] = 0.0
    robot = torch.tensor([2, 0, 1])
    z = torch.tensor([[2.5, 0.4], [1.2, -2.9], [4.0, 3.1]], dtype=f64)
    Rz = torch.stack([torch.diag(torch.tensor([0.04, 0.001], dtype=f64))] * G)
    x0, P0 = s.x.clone(), s.P.clone()
    d = s.sight(robot, lm, z, Rz, torch.tensor([True, True, False]))
    assert d["initialized"].tolist() == [True, True, False] and not d["active"].any()
    torch.testing.assert_close(s.x[2], x0[2])  # no sighting: untouched
    torch.testing.assert_close(s.P[2], P0[2])
    model = RangeBearing()
    for g in range(2):
        c = 3 * R + 2 * int(lm[g])
        r3 = slice(3 * int(robot[g]), 3 * int(robot[g]) + 3)

        def augmented(x: torch.Tensor, zz: torch.Tensor, c: int = c, r3: slice = r3) -> torch.Tensor:
            out = x.clone()
            out[c:c + 2] = model.inverse(x[None, r3], zz[None])[0]
            return out

        J = jacobian(lambda x: augmented(x, z[g]), x0[g])
        Jz = jacobian(lambda zz: augmented(x0[g], zz), z[g])
        torch.testing.assert_close(s.x[g], augmented(x0[g], z[g]))
        torch.testing.assert_close(s.P[g], J @ P0[g] @ J.T + Jz @ Rz[g] @ Jz.T)
        a = float(x0[g, r3][2] + z[g, 1])
        torch.testing.assert_close(s.x[g, c:c + 2], x0[g, r3][:2] + z[g, 0] * torch.tensor(
            [math.cos(a), math.sin(a)], dtype=f64))
    assert s.initialized[torch.arange(2), lm[:2]].all() and not s.initialized[2, lm[2]]


def test_update_equals_a_dense_ekf_update_with_autograd_h() -> None:
    G, R, L = 2, 3, 3
    s = _filled(G, R, L, seed=2)
    robot, lm = torch.tensor([1, 2]), torch.tensor([2, 0])
    z = torch.tensor([[2.0, 0.3], [1.0, -0.2]], dtype=f64)
    Rz = torch.stack([torch.diag(torch.tensor([0.09, 0.01], dtype=f64))] * G)
    x0, P0 = s.x.clone(), s.P.clone()
    d = s.sight(robot, lm, z, Rz, torch.tensor([True, True]))
    model = RangeBearing()
    for g in range(G):
        r3 = slice(3 * int(robot[g]), 3 * int(robot[g]) + 3)
        c = 3 * R + 2 * int(lm[g])

        def h(x: torch.Tensor, r3: slice = r3, c: int = c) -> torch.Tensor:
            view = torch.cat([x[r3], x[c:c + 2]])[None]
            return model.h(view, torch.zeros(1, dtype=torch.long))[0]

        H = jacobian(h, x0[g])
        y = z[g] - h(x0[g])
        y[1] = (y[1] + math.pi) % (2 * math.pi) - math.pi
        S = H @ P0[g] @ H.T + Rz[g]
        K = P0[g] @ H.T @ torch.linalg.inv(S)
        x = x0[g] + K @ y
        IKH = torch.eye(s.n, dtype=f64) - K @ H
        P = IKH @ P0[g] @ IKH.T + K @ Rz[g] @ K.T
        torch.testing.assert_close(d["nis"][g], y @ torch.linalg.inv(S) @ y)
        torch.testing.assert_close(s.x[g, :3 * R:3], x[:3 * R:3])
        torch.testing.assert_close(s.x[g, 3 * R:], x[3 * R:])
        wrapped = (x[2:3 * R:3] + math.pi) % (2 * math.pi) - math.pi
        torch.testing.assert_close(s.x[g, 2:3 * R:3], wrapped)
        torch.testing.assert_close(s.P[g], P)
    assert d["accepted"].all()
    # A gate the NIS exceeds rejects: the state stays.
    x1, P1 = s.x.clone(), s.P.clone()
    far = torch.tensor([[9.0, 3.0], [9.0, 3.0]], dtype=f64)
    d = s.sight(robot, lm, far, Rz, torch.tensor([True, True]), gate=0.999)
    assert d["active"].all() and not d["accepted"].any()
    torch.testing.assert_close(s.x, x1)
    torch.testing.assert_close(s.P, P1)


def test_predict_equals_block_diagonal_jacobians_of_each_robot() -> None:
    G, R, L = 2, 3, 2
    s = _filled(G, R, L, seed=3)
    x0, P0 = s.x.clone(), s.P.clone()
    gen = torch.Generator().manual_seed(4)
    u = torch.rand(G, R, 1, 2, generator=gen, dtype=f64) * 0.1
    mask = torch.tensor([[[True], [False], [True]], [[True], [True], [True]]])
    s.predict(MOTION, u, mask)
    for g in range(G):
        F = torch.eye(s.n, dtype=f64)
        Q = torch.zeros(s.n, s.n, dtype=f64)
        x = x0[g].clone()
        for r in range(R):
            if not mask[g, r, 0]:
                continue
            p = x0[g, 3 * r:3 * r + 3][None]
            F[3 * r:3 * r + 3, 3 * r:3 * r + 3] = MOTION.jacobians(p, u[g, r])[0][0]
            Q[3 * r:3 * r + 3, 3 * r:3 * r + 3] = MOTION.noise(p, u[g, r])[0]
            x[3 * r:3 * r + 3] = MOTION.f(p, u[g, r])[0]
        torch.testing.assert_close(s.x[g], x)
        torch.testing.assert_close(s.P[g], F @ P0[g] @ F.T + Q)


def _synthetic(B: int, T: int, seed: int):
    """B robots driving arcs among L = 6 landmarks; range-bearing sightings with noise."""
    gen = torch.Generator().manual_seed(seed)
    lm = torch.tensor([[3, 0], [0, 3], [-3, 0], [0, -3], [2, 2], [-2, -2]], dtype=f64)
    dt, n = 0.1, T
    t = torch.arange(n, dtype=f64) * dt
    ods, ts, zs, ls = [], [], [], []
    x0 = torch.zeros(B, 3, dtype=f64)
    x0[:, 0] = torch.arange(B, dtype=f64) * 0.3
    for b in range(B):
        v = torch.full((n,), 0.3, dtype=f64)
        w = torch.full((n,), 0.2 + 0.05 * b, dtype=f64)
        ods.append(Odometry(t=t.numpy(), v=v.numpy(), omega=w.numpy()))
    grid = make_grid(ods, dt=dt, wheel_base=0.26)
    truth = MOTION.pose_trajectory(x0, grid.u)
    k = torch.arange(2, grid.num_steps, 3)
    for b in range(B):
        idx = (k // 3 + b) % len(lm)
        zz = RangeBearing(lm).h(truth[b, k], idx)
        zz = zz + torch.randn(zz.shape, generator=gen, dtype=f64) * torch.tensor([0.05, 0.02], dtype=f64)
        ts.append(grid.t[b, k].tolist())
        zs.append(zz.tolist())
        ls.append(idx.tolist())
    R = torch.diag(torch.tensor([0.05 ** 2, 0.02 ** 2], dtype=f64))
    stream = Stream.from_lists("landmarks", ts, zs, R, model=RangeBearing(), landmark=ls, gate=0.999)
    return grid, x0, stream, lm


def test_groups_batched_equal_one_group_at_a_time() -> None:
    G, R = 3, 2
    grid, x0, stream, lm = _synthetic(G * R, 80, seed=5)
    P0 = 1e-4 * torch.eye(3, dtype=f64)
    re = Reacquire(after=2, var_xy=0.01, var_theta=0.01)
    res = run_joint_slam(grid, MOTION, x0, P0, stream, num_landmarks=len(lm), groups=G, reacquire=re)
    assert res.landmark_initialized.all()
    assert float((res.landmarks - lm).norm(dim=-1).max()) < 0.3
    for g in range(G):
        sl = list(range(g * R, (g + 1) * R))
        one = run_joint_slam(grid.take(sl), MOTION, x0[sl], P0, stream.take(sl), num_landmarks=len(lm),
                             reacquire=re)
        torch.testing.assert_close(res.x[sl], one.x)
        torch.testing.assert_close(res.filter.P[g], one.filter.P[0])
        torch.testing.assert_close(res.landmarks[g], one.landmarks[0])
        for key, val in one.counts["landmarks"].items():
            assert res.counts["landmarks"][key][sl].tolist() == val.tolist()


def test_one_robot_per_group_equals_batched_ekf_slam() -> None:
    """With R = 1 the joint filter is BatchedEKF's EKF-SLAM (run_filter), robot by robot."""
    grid, x0, stream, lm = _synthetic(3, 80, seed=6)
    P0 = 1e-4 * torch.eye(3, dtype=f64)
    re = Reacquire(after=2, var_xy=0.01, var_theta=0.01)
    a = run_filter(grid, MOTION, x0, P0, [stream], num_landmarks=len(lm), reacquire=re, record_cov=False)
    b = run_joint_slam(grid, MOTION, x0, P0, stream, num_landmarks=len(lm), groups=3, reacquire=re)
    torch.testing.assert_close(a.x, b.x)
    torch.testing.assert_close(a.landmarks, b.landmarks)
    torch.testing.assert_close(a.landmark_cov, b.landmark_cov)
    torch.testing.assert_close(a.filter.P, b.filter.P)
    assert a.counts["landmarks"]["accepted"].tolist() == b.counts["landmarks"]["accepted"].tolist()
    for i in range(3):  # batched equals robot by robot
        one = run_filter(grid.take([i]), MOTION, x0[i:i + 1], P0, [stream.take([i])], num_landmarks=len(lm),
                         reacquire=re, record_cov=False)
        torch.testing.assert_close(one.x[0], a.x[i])
        torch.testing.assert_close(one.landmarks[0], a.landmarks[i])


def test_bad_groups_and_shapes_are_named() -> None:
    grid, x0, stream, lm = _synthetic(3, 10, seed=7)
    with pytest.raises(ValueError, match="groups"):
        run_joint_slam(grid, MOTION, x0, 1e-4 * torch.eye(3, dtype=f64), stream, num_landmarks=6, groups=2)
    with pytest.raises(ValueError, match="x0"):
        JointSLAM(torch.zeros(3, 3, dtype=f64), torch.eye(3, dtype=f64), 2)
