"""BatchedEKF against FilterPy, a per-trajectory loop, and its own invariants (Eqs. 10-13); EKF-SLAM,
the known-map landmark update and the Gauss-Markov bias columns. The kernels of the storage layouts,
the compiled path and the per-event input: test_ekf_kernels.py."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from ekf_inputs import B_WHEEL, K, random_inputs, run_sequence, sequence_inputs
from filterpy.kalman import ExtendedKalmanFilter

from ssavlad_torch.ekf import BatchedEKF, chi2_quantile
from ssavlad_torch.motion import DiffDrive
from ssavlad_torch.observation import LandmarkPose, PoseFix, PositionFix, RangeBearing


# -- plain NumPy references -------------------------------------------------------------------------
def wrap(a: float) -> float:
    return math.pi - ((math.pi - a) % (2 * math.pi))


def diff_drive_np(x, u, b, k, input_var=0.0, input_var_per_m=0.0):
    """Eqs. 14-19 written out for one pose x (3,) and wheel travels u (2,): next pose, F, Q."""
    sl, sr = float(u[0]), float(u[1])
    s, dth, th = 0.5 * (sl + sr), (sr - sl) / b, float(x[2])
    phi, a = th + 0.5 * dth, 0.5 * dth
    sinc = math.sin(a) / a if a != 0 else 1.0
    dsinc = (a * math.cos(a) - math.sin(a)) / (a * a) if abs(a) > 1e-6 else -a / 3.0
    d = s * sinc
    nxt = np.array([x[0] + d * math.cos(phi), x[1] + d * math.sin(phi), wrap(th + dth)])
    F = np.array([[1.0, 0.0, -d * math.sin(phi)], [0.0, 1.0, d * math.cos(phi)], [0.0, 0.0, 1.0]])
    Q = np.diag([k[0] * abs(s * math.cos(th)), k[1] * abs(s * math.sin(th)), k[2] * abs(s) + k[3] * abs(dth)])
    G = np.zeros((3, 2))
    for j, dth_du in enumerate((-1.0 / b, 1.0 / b)):
        dd = 0.5 * sinc + dth_du * 0.5 * s * dsinc
        G[:, j] = [dd * math.cos(phi) - d * math.sin(phi) * 0.5 * dth_du,
                   dd * math.sin(phi) + d * math.cos(phi) * 0.5 * dth_du, dth_du]
    Su = np.diag([input_var + input_var_per_m * abs(sl), input_var + input_var_per_m * abs(sr)])
    return nxt, F, Q + G @ Su @ G.T


def range_bearing_np(x, m):
    dx, dy = m[0] - x[0], m[1] - x[1]
    q = dx * dx + dy * dy
    r = math.sqrt(q)
    return (np.array([[r], [wrap(math.atan2(dy, dx) - x[2])]]),
            np.array([[-dx / r, -dy / r, 0.0], [dy / q, -dx / q, -1.0]]))


class FilterPyDiffDrive(ExtendedKalmanFilter):
    """FilterPy's EKF (Joseph-form update) with the differential-drive prediction."""

    def __init__(self, x0, P0, iv, ivm):
        super().__init__(dim_x=3, dim_z=2)
        self.x, self.P, self.iv, self.ivm = np.asarray(x0, float).reshape(3, 1), np.array(P0, float), iv, ivm

    def predict_u(self, u):
        self._next, self.F, self.Q = diff_drive_np(self.x[:, 0], u, B_WHEEL, K, self.iv, self.ivm)
        self.predict()

    def predict_x(self, u=0):
        self.x = self._next.reshape(3, 1)

    def update_position(self, z, R):
        H = np.array([[1.0, 0, 0], [0, 1.0, 0]])
        self.update(np.asarray(z, float).reshape(2, 1), lambda x: H, lambda x: x[:2], R=R)

    def update_range_bearing(self, z, R, m):
        def resid(a, b):
            y = a - b
            y[1, 0] = wrap(y[1, 0])
            return y

        self.update(np.asarray(z, float).reshape(2, 1), lambda x: range_bearing_np(x[:, 0], m)[1],
                    lambda x: range_bearing_np(x[:, 0], m)[0], R=R, residual=resid)
        self.x[2, 0] = wrap(self.x[2, 0])


# -- tests ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("layout", ["batch_first", "batch_last"])
@pytest.mark.parametrize("input_noise", [False, True])
def test_matches_filterpy_500_steps(input_noise: bool, layout: str) -> None:
    gen = torch.Generator().manual_seed(1)
    T = 500
    iv, ivm = (1e-6, 1e-4) if input_noise else (0.0, 0.0)
    motion = DiffDrive(B_WHEEL, k_x=K[0], k_y=K[1], k_s_theta=K[2], k_theta_theta=K[3],
                       input_var=iv, input_var_per_m=ivm)
    landmarks = torch.tensor([[4.0, 1.0], [-2.0, 3.0], [1.0, -4.0]], dtype=torch.float64)
    x0 = torch.tensor([[0.1, -0.2, 0.3]], dtype=torch.float64)
    P0 = torch.diag(torch.tensor([0.05, 0.04, 0.02], dtype=torch.float64))
    u = random_inputs(gen, 1, T)[0]
    z_pos = 0.3 * torch.randn(T, 2, generator=gen, dtype=torch.float64)
    R_pos = np.array([[0.09, 0.01], [0.01, 0.04]])
    R_rb = np.diag([0.01, 0.003])
    ekf = BatchedEKF(x0, P0, layout=layout)
    ref = FilterPyDiffDrive(x0[0].numpy(), P0.numpy(), iv, ivm)
    pos, rb = PositionFix(), RangeBearing(landmarks)
    worst_x = worst_P = 0.0
    for t in range(T):
        ekf.predict(motion, u[t:t + 1])
        ref.predict_u(u[t].numpy())
        if t % 3 == 0:
            z = (torch.as_tensor(ref.x[:2, 0]) + z_pos[t]).reshape(1, 2)
            ekf.update(z, pos, torch.as_tensor(R_pos))
            ref.update_position(z[0].numpy(), R_pos)
        if t % 2 == 0:
            i = t % 3
            h, _ = range_bearing_np(ref.x[:, 0], landmarks[i].numpy())
            z = torch.as_tensor(h[:, 0]).reshape(1, 2) + torch.tensor([[0.05, 0.02]], dtype=torch.float64)
            ekf.update(z, rb, torch.as_tensor(R_rb), landmark=torch.tensor([i]))
            ref.update_range_bearing(z[0].numpy(), R_rb, landmarks[i].numpy())
        worst_x = max(worst_x, float(np.abs(ekf.x[0].numpy() - ref.x[:, 0]).max()))
        worst_P = max(worst_P, float(np.abs(ekf.P[0].numpy() - ref.P).max()))
    assert worst_x <= 1e-9 and worst_P <= 1e-9, (worst_x, worst_P)

@pytest.mark.parametrize("layout", ["batch_first", "batch_last"])
def test_batched_equals_per_trajectory_loop(layout: str) -> None:
    B, T = 7, 40
    u, z, mask, landmarks, lm_idx, x0 = sequence_inputs(B, T)
    motion = DiffDrive(B_WHEEL, k_x=K[0], k_y=K[1], k_s_theta=K[2], k_theta_theta=K[3], input_var_per_m=1e-4)
    P0 = 0.05 * torch.eye(3, dtype=torch.float64)
    batched = BatchedEKF(x0, P0, layout=layout)
    xb = run_sequence(batched, motion, u, z, mask, landmarks, lm_idx)
    for b in range(B):
        single = BatchedEKF(x0[b:b + 1], P0, layout=layout)
        xs = run_sequence(single, motion, u[b:b + 1], z[b:b + 1], mask[b:b + 1], landmarks, lm_idx[b:b + 1])
        for t in range(T):
            torch.testing.assert_close(xb[t][b], xs[t][0], rtol=0, atol=1e-12)
        torch.testing.assert_close(batched.P[b], single.P[0], rtol=0, atol=1e-12)

@pytest.mark.parametrize("layout", ["batch_first", "batch_last"])
def test_covariance_stays_spd_over_1e5_steps(layout: str) -> None:
    """1e5 steps with intermittent updates: 250 trajectories x 400 steps, all of one batched run."""
    B, T = 250, 400
    gen = torch.Generator().manual_seed(4)
    motion = DiffDrive(B_WHEEL, k_x=1e-3, k_y=1e-3, k_s_theta=1e-3, k_theta_theta=1e-3, input_var=1e-8)
    ekf = BatchedEKF(torch.zeros(B, 3), torch.diag(torch.tensor([1e-2, 1e-2, 1e-3])), layout=layout)
    u = random_inputs(gen, B, T)
    landmarks = 4.0 * torch.randn(5, 2, generator=gen, dtype=torch.float64)
    R_pos = torch.diag(torch.tensor([1e-4, 1e-6], dtype=torch.float64))  # anisotropic, very precise
    rb = RangeBearing(landmarks)
    min_eig, max_asym = float("inf"), 0.0
    for t in range(T):
        ekf.predict(motion, u[:, t])
        if t % 5 == 0:
            mask = torch.rand(B, generator=gen) < 0.7
            fix = ekf.x[:, :2] + 0.01 * torch.randn(B, 2, generator=gen, dtype=torch.float64)
            ekf.update(fix, PositionFix(), R_pos, mask)
        if t % 3 == 1:
            idx = torch.randint(0, 5, (B,), generator=gen)
            zhat = rb.h(ekf.x, idx)
            ekf.update(zhat + 0.01 * torch.randn(B, 2, generator=gen, dtype=torch.float64), rb,
                       torch.diag(torch.tensor([1e-3, 1e-4], dtype=torch.float64)), landmark=idx)
        if t % 50 == 0 or t == T - 1:
            P = ekf.P
            max_asym = max(max_asym, float((P - P.transpose(1, 2)).abs().max()))
            min_eig = min(min_eig, float(torch.linalg.eigvalsh(P).min()))
    assert max_asym == 0.0
    assert min_eig > 0.0
    assert bool(torch.isfinite(ekf.x).all())


def test_gate_rejects_10_sigma_outliers_and_keeps_inliers() -> None:
    B = 400
    gen = torch.Generator().manual_seed(5)
    P0 = torch.diag(torch.tensor([0.04, 0.04, 0.01], dtype=torch.float64))
    ekf = BatchedEKF(torch.zeros(B, 3), P0)
    R = 0.05 * torch.eye(2, dtype=torch.float64)
    sigma = math.sqrt(0.04 + 0.05)  # per-axis innovation std
    z = sigma * torch.randn(B, 2, generator=gen, dtype=torch.float64)
    outlier = torch.arange(B) % 4 == 0
    direction = torch.randn(B, 2, generator=gen, dtype=torch.float64)
    direction = direction / direction.norm(dim=1, keepdim=True)
    z = torch.where(outlier[:, None], 10.0 * sigma * direction, z)
    x_before, P_before = ekf.x.clone(), ekf.P.clone()
    d = ekf.update(z, PositionFix(), R, gate=0.999, diagnostics=True)
    assert not bool(d.accepted[outlier].any())
    assert float(d.accepted[~outlier].float().mean()) > 0.99
    assert torch.equal(ekf.x[outlier], x_before[outlier]) and torch.equal(ekf.P[outlier], P_before[outlier])
    assert not torch.equal(ekf.x[~outlier & d.accepted], x_before[~outlier & d.accepted])


@pytest.mark.parametrize("layout", ["batch_first", "batch_last"])
def test_masked_and_nan_leave_state_untouched_and_partial_is_reduced_update(layout: str) -> None:
    B = 6
    gen = torch.Generator().manual_seed(6)
    P0 = torch.eye(3, dtype=torch.float64) * 0.1 + 0.02
    x0 = torch.randn(B, 3, generator=gen, dtype=torch.float64)
    ekf = BatchedEKF(x0, P0, layout=layout)
    z = torch.randn(B, 3, generator=gen, dtype=torch.float64)
    z[1] = float("nan")               # all missing
    z[2, 2] = float("nan")            # heading missing: a position-only update
    mask = torch.ones(B, 3, dtype=torch.bool)
    mask[3] = False                   # masked out
    mask[4, 0] = False                # x masked: a (y, theta) update
    R = torch.diag(torch.tensor([0.2, 0.3, 0.05], dtype=torch.float64)) + 0.01
    x_before, P_before = ekf.x.clone(), ekf.P.clone()
    d = ekf.update(z, PoseFix(), R, mask, diagnostics=True)
    for b in (1, 3):
        assert torch.equal(ekf.x[b], x_before[b]) and torch.equal(ekf.P[b], P_before[b])
    assert d.accepted.tolist() == [True, False, True, False, True, True]
    assert d.dof.tolist() == [3, 0, 2, 0, 2, 3]
    assert ekf.nan_components.tolist() == [0, 3, 1, 0, 0, 0]
    # The partial ones equal the reduced-dimension update.
    for b, keep in ((2, [0, 1]), (4, [1, 2])):
        Pb, xb = P_before[b], x_before[b]
        H = torch.eye(3, dtype=torch.float64)[keep]
        Rr = R[keep][:, keep]
        S = H @ Pb @ H.T + Rr
        Kg = Pb @ H.T @ torch.linalg.inv(S)
        y = z[b, keep] - H @ xb
        if 2 in keep:
            y[-1] = math.pi - ((math.pi - y[-1]) % (2 * math.pi))
        A = torch.eye(3, dtype=torch.float64) - Kg @ H
        torch.testing.assert_close(ekf.x[b], xb + Kg @ y, rtol=0, atol=1e-12)
        torch.testing.assert_close(ekf.P[b], A @ Pb @ A.T + Kg @ Rr @ Kg.T, rtol=0, atol=1e-12)


@pytest.mark.parametrize("layout", ["batch_first", "batch_last"])
def test_diagnostics_nis_and_log_likelihood(layout: str) -> None:
    gen = torch.Generator().manual_seed(7)
    B = 3
    ekf = BatchedEKF(torch.zeros(B, 3), 0.1 * torch.eye(3), layout=layout)
    z = torch.randn(B, 2, generator=gen, dtype=torch.float64)
    R = torch.tensor([[0.2, 0.05], [0.05, 0.1]], dtype=torch.float64)
    S = ekf.P[:, :2, :2] + R
    d = ekf.update(z, PositionFix(), R, diagnostics=True)
    nis = torch.einsum("bi,bij,bj->b", z, torch.linalg.inv(S), z)
    ll = torch.distributions.MultivariateNormal(torch.zeros(2, dtype=torch.float64), S).log_prob(z)
    torch.testing.assert_close(d.S, S)
    torch.testing.assert_close(d.nis, nis)
    torch.testing.assert_close(d.log_likelihood, ll)
    torch.testing.assert_close(d.innovation, z)


def test_chi2_quantile_against_known_values() -> None:
    # Known quantiles (tables): chi2(0.999; 1) = 10.8276, (0.999; 2) = 13.8155, (0.95; 3) = 7.8147.
    assert abs(chi2_quantile(0.999, 1) - 10.827566) < 1e-5
    assert abs(chi2_quantile(0.999, 2) - 2 * math.log(1000)) < 1e-9  # exact for 2 dof
    assert abs(chi2_quantile(0.95, 3) - 7.814728) < 1e-5
    with pytest.raises(ValueError, match="gate"):
        chi2_quantile(1.5, 2)


def test_slam_initialises_on_first_sighting_and_estimates_landmarks() -> None:
    """EKF-SLAM, batched: each trajectory sees the landmarks in its own order; the first sighting
    initialises from the inverse observation with the right covariance, later ones refine."""
    gen = torch.Generator().manual_seed(8)
    L, B, T = 4, 3, 120
    truth = torch.tensor([[3.0, 0.0], [0.0, 3.0], [-3.0, 0.5], [0.5, -3.0]], dtype=torch.float64)
    motion = DiffDrive(B_WHEEL, k_x=1e-4, k_y=1e-4, k_s_theta=1e-4, k_theta_theta=1e-4)
    P0 = 1e-6 * torch.eye(3, dtype=torch.float64)
    ekf = BatchedEKF(torch.zeros(B, 3), P0, num_landmarks=L)
    known = RangeBearing(truth)
    slam = RangeBearing()
    R = torch.diag(torch.tensor([1e-3, 1e-4], dtype=torch.float64))
    u = torch.tensor([[0.01, 0.012]], dtype=torch.float64).expand(B, 2)
    first = ekf.P.clone()
    for t in range(T):
        ekf.predict(motion, u)
        idx = (torch.arange(B) + t) % L
        noise = torch.randn(B, 2, generator=gen, dtype=torch.float64) * R.diagonal().sqrt()
        z = known.h(ekf.x[:, :3].contiguous(), idx) + noise
        if t == 0:
            Gx, Gz = slam.inverse_jacobians(ekf.x[:, :3], z)
            Pbefore = ekf.P.clone()
        d = ekf.update(z, slam, R, landmark=idx, diagnostics=True)
        if t == 0:
            assert d.initialized.all() and not d.accepted.any()
            for b in range(B):
                c = 3 + 2 * int(idx[b])
                want = Gx[b] @ Pbefore[b, :3, :3] @ Gx[b].T + Gz[b] @ R @ Gz[b].T
                torch.testing.assert_close(ekf.P[b, c:c + 2, c:c + 2], want)
                torch.testing.assert_close(ekf.P[b, c:c + 2, :3], Gx[b] @ Pbefore[b, :3, :3])
    assert ekf.initialized.all()
    xy, cov = ekf.landmarks()
    err = (xy - truth).norm(dim=-1)
    assert float(err.max()) < 0.1
    assert bool((torch.linalg.eigvalsh(cov) > 0).all())
    assert bool(torch.isfinite(first).all())


def test_landmark_pose_update_known_map() -> None:
    poses = torch.tensor([[2.0, 1.0, 0.5], [-1.0, 2.0, -2.0]], dtype=torch.float64)
    model = LandmarkPose(poses)
    ekf = BatchedEKF(torch.tensor([[0.1, 0.1, 0.1], [0.0, 0.0, 0.0]]), 0.05 * torch.eye(3))
    true = torch.zeros(2, 3, dtype=torch.float64)
    idx = torch.tensor([0, 1])
    z = model.h(true, idx)
    for _ in range(20):
        ekf.update(z, model, 1e-4 * torch.eye(3, dtype=torch.float64), landmark=idx)
    torch.testing.assert_close(ekf.x, true, rtol=0, atol=5e-3)


def test_input_errors_name_the_argument() -> None:
    ekf = BatchedEKF(torch.zeros(2, 3), torch.eye(3))
    with pytest.raises(ValueError, match="z: expected shape"):
        ekf.update(torch.zeros(3, 2), PositionFix(), torch.eye(2))
    with pytest.raises(ValueError, match="mask"):
        ekf.update(torch.zeros(2, 2), PositionFix(), torch.eye(2), torch.ones(5, dtype=torch.bool))
    with pytest.raises(ValueError, match="landmark"):
        ekf.update(torch.zeros(2, 2), RangeBearing(torch.zeros(3, 2)), torch.eye(2),
                   landmark=torch.tensor([0, 7]))
    with pytest.raises(ValueError, match="P0"):
        BatchedEKF(torch.zeros(2, 3), torch.eye(2))
    with pytest.raises(ValueError, match="u: expected"):
        ekf.predict(DiffDrive(0.3), torch.zeros(2, 3, 1))


def test_device_and_dtype(device: torch.device) -> None:
    ekf = BatchedEKF(torch.zeros(4, 3), torch.eye(3), device=device, dtype=torch.float32)
    ekf.predict(DiffDrive(0.3), torch.full((4, 2), 0.01, device=device))
    ekf.update(torch.zeros(4, 2, device=device), PositionFix(), torch.eye(2, device=device), gate=0.99)
    assert ekf.x.device.type == device.type and ekf.x.dtype == torch.float32

def test_markov_step_is_the_gauss_markov_transition() -> None:
    """markov_step == F P F^T + Q with F = diag(1, .., phi, .., 1) written out, on a SLAM state with
    bias columns; it commutes with the motion's time update."""
    B, L = 4, 2
    gen = torch.Generator().manual_seed(7)
    bias_cov = torch.tensor([[0.2, 0.05], [0.05, 0.3]], dtype=torch.float64)
    ekf = BatchedEKF(torch.randn(B, 3, generator=gen, dtype=torch.float64), 1e-2 * torch.eye(3),
                     num_landmarks=L, bias_cov=bias_cov)
    n = 3 + 2 * L + 2
    assert ekf.state_dim == n and ekf.bias_start == n - 2
    A = torch.randn(B, n, n, generator=gen, dtype=torch.float64)
    ekf.P = A @ A.transpose(1, 2) + torch.eye(n, dtype=torch.float64)
    ekf.x = torch.randn(B, n, generator=gen, dtype=torch.float64)
    x0, P0 = ekf.x.clone(), ekf.P.clone()
    phi = torch.tensor([0.9, 0.5, 1.0, 0.0], dtype=torch.float64)
    q = torch.tensor([0.01, 0.2, 0.0, 1.0], dtype=torch.float64)
    ekf.markov_step(phi, q)
    for b in range(B):
        F = np.eye(n)
        F[n - 2, n - 2] = F[n - 1, n - 1] = float(phi[b])
        Q = np.zeros((n, n))
        Q[n - 2, n - 2] = Q[n - 1, n - 1] = float(q[b])
        np.testing.assert_allclose(ekf.P[b].numpy(), F @ P0[b].numpy() @ F.T + Q, rtol=0, atol=1e-12)
        np.testing.assert_allclose(ekf.x[b].numpy(), F @ x0[b].numpy(), rtol=0, atol=1e-12)
    motion = DiffDrive(B_WHEEL, k_x=K[0], k_y=K[1], k_s_theta=K[2], k_theta_theta=K[3])
    u = torch.tensor([[0.1, 0.12]] * B, dtype=torch.float64)
    one, two = (BatchedEKF(x0[:, :3], P0[0, :3, :3], num_landmarks=L, bias_cov=bias_cov) for _ in range(2))
    for f in (one, two):
        f.x, f.P = x0, P0
    one.predict(motion, u)
    one.markov_step(phi, q)
    two.markov_step(phi, q)
    two.predict(motion, u)
    torch.testing.assert_close(one.x, two.x, rtol=0, atol=1e-12)
    torch.testing.assert_close(one.P, two.P, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="no bias columns"):
        BatchedEKF(x0[:, :3], P0[0, :3, :3]).markov_step(phi, q)
    with pytest.raises(ValueError, match="bias columns within"):
        one.markov_step(phi, q, columns=slice(2, 4))
