"""The batched RTS smoother (ssavlad_torch.ekf.smoother) against FilterPy's ``rts_smoother``."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from filterpy.kalman import KalmanFilter

from ssavlad_torch.ekf import BatchedEKF
from ssavlad_torch.ekf.smoother import motion_priors, rts_smooth, smooth_poses
from ssavlad_torch.motion import DiffDrive
from ssavlad_torch.observation import PositionFix

F64 = torch.float64


def _filterpy_run(F: np.ndarray, Q: np.ndarray, H: np.ndarray, R: np.ndarray, x0: np.ndarray, P0: np.ndarray,
                  zs: list) -> tuple[np.ndarray, ...]:
    """One trajectory through FilterPy: step 0 is the prior (x0, P0) updated by zs[0]; step k
    predicts with F[k], Q[k], then updates with zs[k] (None: no measurement). Returns the filtered
    and predicted means / covariances and FilterPy's smoothed ones."""
    n = len(x0)
    kf = KalmanFilter(dim_x=n, dim_z=H.shape[0])
    kf.x, kf.P, kf.H, kf.R = x0.copy(), P0.copy(), H, R
    xs, Ps, xp, Pp = [], [], [], []
    for k, z in enumerate(zs):
        if k > 0:
            kf.predict(F=F[k], Q=Q[k])
        xp.append(kf.x.copy())
        Pp.append(kf.P.copy())
        if z is not None:
            kf.update(z)
        xs.append(kf.x.copy())
        Ps.append(kf.P.copy())
    xs, Ps = np.array(xs), np.array(Ps)
    sx, sP, _, _ = kf.rts_smoother(xs, Ps, Fs=list(F), Qs=list(Q))
    return xs, Ps, np.array(xp), np.array(Pp), sx, sP


def test_rts_smooth_matches_filterpy_batched_with_ragged_lengths() -> None:
    """A linear run (random near-identity F_k, random SPD Q_k per step), three trajectories of
    different lengths in one call, against FilterPy per trajectory at 1e-9."""
    rng = np.random.default_rng(0)
    B, T, n = 3, 25, 3
    lengths = [25, 17, 9]
    H, R = rng.normal(size=(2, n)), np.diag([0.3, 0.2])
    bx = np.zeros((B, T, n))
    bP = np.tile(np.eye(n), (B, T, 1, 1))
    bxp, bPp, bF = bx.copy(), bP.copy(), bP.copy()
    want_x, want_P = [], []
    for b in range(B):
        F = np.eye(n) + 0.1 * rng.normal(size=(T, n, n))
        A = rng.normal(size=(T, n, n))
        Q = 0.05 * A @ A.transpose(0, 2, 1) + 0.01 * np.eye(n)
        zs = [rng.normal(size=2) if k % 3 != 1 else None for k in range(lengths[b])]
        xs, Ps, xp, Pp, sx, sP = _filterpy_run(F, Q, H, R, rng.normal(size=n), np.eye(n), zs)
        L = lengths[b]
        bx[b, :L], bP[b, :L], bxp[b, :L], bPp[b, :L], bF[b, :L] = xs, Ps, xp, Pp, F[:L]
        want_x.append(sx)
        want_P.append(sP)
    valid = torch.arange(T)[None, :] < torch.tensor(lengths)[:, None]
    t = lambda a: torch.from_numpy(a)  # noqa: E731
    sx, sP = rts_smooth(t(bx), t(bP), t(bxp), t(bPp), t(bF), valid, angle_dims=())
    for b, L in enumerate(lengths):
        np.testing.assert_allclose(sx[b, :L].numpy(), want_x[b], rtol=0, atol=1e-9)
        np.testing.assert_allclose(sP[b, :L].numpy(), want_P[b], rtol=0, atol=1e-9)
        # padding after a trajectory's end is left as given
        assert torch.equal(sx[b, L:], t(bx[b, L:]))
    # the last valid step is the filtered estimate; earlier ones are more certain
    assert torch.equal(sx[:, -1], t(bx[:, -1]))
    assert bool((torch.linalg.eigvalsh(t(bP)[0, :-1] - sP[0, :-1]) > -1e-12).all())


class _LinearMotion:
    """A linear time-varying motion model x' = A(u) x + b(u) with additive noise Q, in the
    interface BatchedEKF reads (``f``, ``jacobians``, ``noise``): the EKF on it is a Kalman filter."""

    def __init__(self, Q: torch.Tensor) -> None:
        self.Q = Q

    def _A(self, u: torch.Tensor) -> torch.Tensor:
        A = torch.eye(3, dtype=u.dtype).repeat(u.shape[0], 1, 1)
        A[:, 0, 2], A[:, 1, 2] = u[:, 0], u[:, 1]  # heading couples into position, as in DiffDrive
        return A

    def f(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return (self._A(u) @ x[:, :3, None])[..., 0] + torch.stack([u[:, 0], u[:, 1], 0 * u[:, 0]], 1)

    def jacobians(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, None]:
        return self._A(u), None

    def noise(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self.Q.expand(x.shape[0], 3, 3).clone()


def test_smooth_poses_of_a_batched_ekf_run_matches_filterpy() -> None:
    """The library's own filter on a linearised (linear) run, then smooth_poses (priors recomputed
    from the motion model): equal to FilterPy's filter + rts_smoother at 1e-9."""
    gen = torch.Generator().manual_seed(1)
    B, T = 4, 30
    Q = torch.diag(torch.tensor([0.02, 0.01, 0.005], dtype=F64))
    motion = _LinearMotion(Q)
    u = 0.2 * torch.randn(B, T, 2, generator=gen, dtype=F64)
    z = torch.randn(B, T, 2, generator=gen, dtype=F64)
    R = torch.diag(torch.tensor([0.1, 0.2], dtype=F64))
    P0 = 0.05 * torch.eye(3, dtype=F64)
    x0 = 0.1 * torch.randn(B, 3, generator=gen, dtype=F64)
    ekf = BatchedEKF(x0, P0, layout="batch_first")
    xs, Ps = [], []
    for k in range(T):
        if k:
            ekf.predict(motion, u[:, k])
        if k % 4 != 2:
            ekf.update(z[:, k], PositionFix(), R)
        xs.append(ekf.x.clone())
        Ps.append(ekf.P.clone())
    x, P = torch.stack(xs, 1), torch.stack(Ps, 1)
    sx, sP = smooth_poses(motion, x, P, u)
    H = np.array([[1.0, 0, 0], [0, 1, 0]])
    for b in range(B):
        # FilterPy's predict has no input term b(u): run it on the offset-free form x - c_k.
        A = motion._A(u[b]).numpy()
        zs = [z[b, k].numpy() if k % 4 != 2 else None for k in range(T)]
        c = np.zeros((T, 3))  # the deterministic part: c_k = A_k c_k-1 + b_k
        for k in range(1, T):
            c[k] = A[k] @ c[k - 1] + np.array([u[b, k, 0], u[b, k, 1], 0.0])
        zs_c = [None if zk is None else zk - c[k, :2] for k, zk in enumerate(zs)]
        fx, fP, _, _, rx, rP = _filterpy_run(A, np.repeat(Q.numpy()[None], T, 0), H, R.numpy(),
                                             x0[b].numpy(), P0.numpy(), zs_c)
        np.testing.assert_allclose(x[b].numpy(), fx + c, rtol=0, atol=1e-9)
        np.testing.assert_allclose(sx[b].numpy(), rx + c, rtol=0, atol=1e-9)
        np.testing.assert_allclose(sP[b].numpy(), rP, rtol=0, atol=1e-9)


def test_motion_priors_equal_the_filters_own_predictions() -> None:
    """DiffDrive: the recomputed x_k|k-1, P_k|k-1 equal what BatchedEKF.predict produced (1e-12),
    with a masked step (no prediction) in one trajectory."""
    gen = torch.Generator().manual_seed(2)
    B, T = 3, 12
    motion = DiffDrive(0.3, k_x=1e-3, k_y=2e-3, k_s_theta=1e-3, k_theta_theta=3e-3)
    u = 0.05 + 0.05 * torch.rand(B, T, 2, generator=gen, dtype=F64)
    valid = torch.ones(B, T, dtype=torch.bool)
    valid[1, 5] = False
    ekf = BatchedEKF(torch.zeros(B, 3, dtype=F64), 0.01 * torch.eye(3, dtype=F64), layout="batch_first")
    xs, Ps, xp, Pp = [ekf.x.clone()], [ekf.P.clone()], [ekf.x.clone()], [ekf.P.clone()]
    for k in range(1, T):
        ekf.predict(motion, u[:, k], valid[:, k])
        xp.append(ekf.x.clone())
        Pp.append(ekf.P.clone())
        ekf.update(torch.randn(B, 2, generator=gen, dtype=F64) * 0.1 + ekf.x[:, :2], PositionFix(),
                   0.05 * torch.eye(2, dtype=F64))
        xs.append(ekf.x.clone())
        Ps.append(ekf.P.clone())
    x_prior, P_prior, F = motion_priors(motion, torch.stack(xs, 1), torch.stack(Ps, 1), u, valid)
    torch.testing.assert_close(x_prior[:, 1:], torch.stack(xp, 1)[:, 1:], rtol=0, atol=1e-12)
    torch.testing.assert_close(P_prior[:, 1:], torch.stack(Pp, 1)[:, 1:], rtol=0, atol=1e-12)
    assert torch.equal(F[1, 5], torch.eye(3, dtype=F64))


def test_rts_smooth_rejects_bad_shapes_and_priors() -> None:
    x = torch.zeros(2, 4, 3, dtype=F64)
    P = torch.eye(3, dtype=F64).repeat(2, 4, 1, 1)
    with pytest.raises(ValueError, match="F"):
        rts_smooth(x, P, x, P, P[:, :3])
    bad = P.clone()
    bad[1, 2] = -torch.eye(3)
    with pytest.raises(ValueError, match=r"P_prior\[1, 2\]"):
        rts_smooth(x, P, x, bad, P)


def test_real_data_smoothed_beats_filtered_on_mrclam(mrclam_dir) -> None:
    """Dataset6, the first 10% of every robot's run (all 5 robots in one batched run): the RTS
    smoother's position RMSE is at most 0.8 x the filter's (issue 13's acceptance, on a slice to
    keep CI short; the whole dataset's figures are in docs/results.md)."""
    from ssavlad_torch.datasets.mrclam import load_mrclam
    from ssavlad_torch.evaluation.metrics import error_stats, position_errors
    from ssavlad_torch.evaluation.mrclam import MrclamConfig, prepare_mrclam, run_variant
    from ssavlad_torch.evaluation.mrclam_tune import subset_dataset

    setup = prepare_mrclam(subset_dataset(load_mrclam(mrclam_dir), None, (0.0, 0.1)), MrclamConfig())
    xy, truth, valid, res, _ = run_variant(setup, "ekf_range_bearing_smoothed")
    rmse = {}
    for name, est in (("smoothed", xy), ("filtered", res.x[..., :2])):
        err, ok = position_errors(est, truth, valid)
        rmse[name] = float(error_stats(err, ok, dim=None, ddof=1)["rmse"])
    assert rmse["smoothed"] <= 0.8 * rmse["filtered"], rmse
    assert res.P is not None and res.P.shape[:2] == res.x.shape[:2]
