"""DiffDrive (Eqs. 14-19): geometry, Jacobians vs autograd, Eq. 19 noise, input-noise propagation,
and the per-step terms the EKF reads."""

from __future__ import annotations

import math

import pytest
import torch
from torch.autograd.functional import jacobian

from ssavlad_torch.motion import DiffDrive, StepTerms, process_noise, sinc_derivative, travels_from_velocity

B_WHEEL = 0.26


def _cases() -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(12, 3, generator=gen, dtype=torch.float64)
    x[:, 2] = (torch.rand(12, generator=gen, dtype=torch.float64) * 2 - 1) * math.pi
    u = 0.05 * torch.randn(12, 2, generator=gen, dtype=torch.float64)
    u[0, 1] = u[0, 0]                  # straight: dtheta = 0 exactly
    u[1, 1] = u[1, 0] + 1e-9           # nearly straight
    u[2] = torch.tensor([-0.1, 0.1])   # turn on the spot: S = 0
    u[3] = torch.tensor([0.0, 0.0])    # standstill
    u[4] = torch.tensor([0.3, -0.2])   # a large turn (|dtheta| ~ 1.9 rad)
    return x, u


def test_straight_turn_and_ccw_convention() -> None:
    m = DiffDrive(B_WHEEL)
    x = torch.tensor([[1.0, 2.0, math.pi / 2]], dtype=torch.float64)
    # Straight ahead along +y.
    torch.testing.assert_close(m.f(x, torch.tensor([[0.5, 0.5]], dtype=torch.float64)),
                               torch.tensor([[1.0, 2.5, math.pi / 2]], dtype=torch.float64))
    # Right wheel faster -> turn left (counter-clockwise): a quarter circle of radius r from heading 0.
    r, quarter = 1.0, math.pi / 2
    u = torch.tensor([[(r - B_WHEEL / 2) * quarter, (r + B_WHEEL / 2) * quarter]], dtype=torch.float64)
    out = m.f(torch.zeros(1, 3, dtype=torch.float64), u)
    torch.testing.assert_close(out, torch.tensor([[r, r, quarter]], dtype=torch.float64))
    # Spin in place: no translation.
    out = m.f(x, torch.tensor([[-0.3, 0.3]], dtype=torch.float64))
    torch.testing.assert_close(out[:, :2], x[:, :2])
    assert abs(float(out[0, 2]) - (math.pi / 2 + 0.6 / B_WHEEL - 2 * math.pi)) < 1e-12  # wrapped


def test_chord_is_stable_near_zero_turn() -> None:
    m = DiffDrive(B_WHEEL)
    x = torch.zeros(3, 3, dtype=torch.float64)
    u = torch.tensor([[1.0, 1.0], [1.0, 1.0 + 1e-12], [1.0, 1.0 + 1e-7]], dtype=torch.float64)
    out = m.f(x, u)
    assert bool(torch.isfinite(out).all())
    assert float(out[0, 0]) == 1.0 and float(out[0, 1]) == 0.0
    for b in (1, 2):  # against the textbook chord 2 (S / dtheta) sin(dtheta / 2)
        s, dth = float(u[b].mean()), float(u[b, 1] - u[b, 0]) / B_WHEEL
        d = 2 * (s / dth) * math.sin(dth / 2)
        assert abs(float(out[b, 0]) - d * math.cos(dth / 2)) < 1e-12
        assert abs(float(out[b, 1]) - d * math.sin(dth / 2)) < 1e-12
    # Derivative of sin(a)/a: autograd of the closed form where it does not cancel, the series
    # -a/3 + a^3/30 - a^5/840 where it would.
    big = torch.tensor([0.0999, 0.1, 0.5, 2.0, -3.0], dtype=torch.float64, requires_grad=True)
    ref_big = torch.autograd.grad((torch.sin(big) / big).sum(), big)[0]
    torch.testing.assert_close(sinc_derivative(big.detach()), ref_big, rtol=1e-12, atol=1e-15)
    small = torch.tensor([0.0, 1e-9, -1e-5, 1e-3], dtype=torch.float64)
    ref_small = -small / 3 + small**3 / 30 - small**5 / 840
    torch.testing.assert_close(sinc_derivative(small), ref_small, rtol=1e-14, atol=1e-300)


def test_jacobians_match_autograd() -> None:
    m = DiffDrive(B_WHEEL, input_var=1e-4, input_var_per_m=1e-3)
    x, u = _cases()
    F, G = m.jacobians(x, u)
    for b in range(x.shape[0]):
        Fa = jacobian(lambda xx: m.f(xx[None], u[b:b + 1])[0], x[b])
        Ga = jacobian(lambda uu: m.f(x[b:b + 1], uu[None])[0], u[b])
        if b == 0:  # off sinc's special case at exactly 0 (autograd of a where)
            Ga = jacobian(lambda uu: m.f(x[b:b + 1], uu[None])[0], u[b] + torch.tensor([0.0, 1e-9]))
        torch.testing.assert_close(F[b], Fa, rtol=1e-9, atol=1e-9)
        torch.testing.assert_close(G[b], Ga, rtol=1e-6, atol=1e-8)


def test_jacobian_wrt_state_ignores_extra_columns() -> None:
    m = DiffDrive(B_WHEEL)
    x, u = _cases()
    aug = torch.cat([x, torch.randn(x.shape[0], 4, dtype=torch.float64)], 1)
    torch.testing.assert_close(m.f(aug, u), m.f(x, u))


def test_noise_eq19_and_input_noise_propagation() -> None:
    k = dict(k_x=0.01, k_y=0.02, k_s_theta=0.03, k_theta_theta=0.04)
    x, u = _cases()
    Q = DiffDrive(B_WHEEL, **k).noise(x, u)
    s = 0.5 * (u[:, 0] + u[:, 1])
    dth = (u[:, 1] - u[:, 0]) / B_WHEEL
    want = torch.diag_embed(torch.stack([0.01 * (s * torch.cos(x[:, 2])).abs(),
                                         0.02 * (s * torch.sin(x[:, 2])).abs(),
                                         0.03 * s.abs() + 0.04 * dth.abs()], -1))
    torch.testing.assert_close(Q, want)
    m = DiffDrive(B_WHEEL, **k, input_var=1e-4, input_var_per_m=2e-3)
    G = m.jacobians(x, u)[1]
    Su = torch.diag_embed(1e-4 + 2e-3 * u.abs())
    torch.testing.assert_close(m.noise(x, u), want + G @ Su @ G.transpose(1, 2))


def test_input_noise_matches_monte_carlo() -> None:
    """G Sigma_u G^T is the first-order covariance of f under wheel-travel noise."""
    gen = torch.Generator().manual_seed(1)
    m = DiffDrive(B_WHEEL, k_x=0, k_y=0, k_s_theta=0, k_theta_theta=0, input_var=1e-6)
    x = torch.tensor([[0.0, 0.0, 0.4]], dtype=torch.float64)
    u = torch.tensor([[0.10, 0.12]], dtype=torch.float64)
    N = 200_000
    noisy = u + 1e-3 * torch.randn(N, 2, generator=gen, dtype=torch.float64)
    out = m.f(x.expand(N, 3), noisy)
    emp = torch.cov(out.T)
    torch.testing.assert_close(emp, m.noise(x, u)[0], rtol=0.03, atol=1e-10)


def test_travels_from_velocity_and_dead_reckoning() -> None:
    m = DiffDrive(B_WHEEL)
    u = travels_from_velocity(torch.tensor([0.2, 0.0]), torch.tensor([0.0, 1.0]), 0.5, B_WHEEL)
    torch.testing.assert_close(u, torch.tensor([[0.1, 0.1], [-0.065, 0.065]]))
    gen = torch.Generator().manual_seed(2)
    uu = 0.05 * torch.randn(3, 50, 2, generator=gen, dtype=torch.float64)
    x0 = torch.randn(3, 3, generator=gen, dtype=torch.float64)
    traj = m.pose_trajectory(x0, uu)
    x = x0
    for t in range(50):
        x = m.f(x, uu[:, t])
        torch.testing.assert_close(traj[:, t + 1], x, rtol=0, atol=1e-12)


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="wheel_base"):
        DiffDrive(0.0)
    with pytest.raises(ValueError, match="k_x"):
        DiffDrive(0.3, k_x=-1.0)
    with pytest.raises(ValueError, match="u: expected shape"):
        DiffDrive(0.3).f(torch.zeros(2, 3), torch.zeros(3, 2))


def test_propagate_equals_sequential_steps() -> None:
    """W steps at once (DiffDrive.propagate) == W one-step predictions, float64, with input noise,
    turns of both signs and masked steps."""
    g = torch.Generator().manual_seed(3)
    m = DiffDrive(0.3, k_x=2e-3, k_y=1e-3, k_s_theta=5e-4, k_theta_theta=2e-3, input_var=1e-6,
                  input_var_per_m=1e-4)
    B, W = 4, 9
    x0 = torch.randn(B, 5, generator=g, dtype=torch.float64)  # two extra state columns, ignored
    u = 0.05 * torch.randn(B, W, 2, generator=g, dtype=torch.float64) + 0.04
    mask = torch.rand(B, W, generator=g) > 0.3
    poses, Phi, Qc = m.propagate(x0, u, mask)
    A = torch.randn(B, 3, 3, generator=g, dtype=torch.float64)
    P0 = A @ A.transpose(1, 2)
    x, P, F_all = x0[:, :3].clone(), P0.clone(), torch.eye(3, dtype=torch.float64).repeat(B, 1, 1)
    for k in range(W):
        F, _ = m.jacobians(x, u[:, k])
        Q = m.noise(x, u[:, k])
        on = mask[:, k]
        x = torch.where(on[:, None], m.f(x, u[:, k]), x)
        P = torch.where(on[:, None, None], F @ P @ F.transpose(1, 2) + Q, P)
        F_all = torch.where(on[:, None, None], F @ F_all, F_all)
        dth = torch.remainder(poses[:, k, 2] - x[:, 2] + math.pi, 2 * math.pi) - math.pi
        assert torch.allclose(poses[:, k, :2], x[:, :2], atol=1e-12) and float(dth.abs().max()) < 1e-12
    assert torch.allclose(Phi, F_all, atol=1e-12)
    assert torch.allclose(Phi @ P0 @ Phi.transpose(1, 2) + Qc, P, atol=1e-12)


@pytest.mark.parametrize("input_noise", [False, True])
def test_step_terms_are_the_step_written_out(input_noise: bool) -> None:
    """step_terms: the next pose (Eqs. 14-18), F's entries off the identity, the Eq. 19 diagonal and,
    with input noise, G and var(S_i) = input_var + input_var_per_m |S_i|, against direct formulas."""
    iv, ivm = (1e-4, 2e-3) if input_noise else (0.0, 0.0)
    m = DiffDrive(B_WHEEL, k_x=0.01, k_y=0.02, k_s_theta=0.03, k_theta_theta=0.04, input_var=iv,
                  input_var_per_m=ivm)
    x, u = _cases()
    t = m.step_terms(x, u)
    assert isinstance(t, StepTerms)
    s = 0.5 * (u[:, 0] + u[:, 1])
    dth = (u[:, 1] - u[:, 0]) / B_WHEEL
    phi = x[:, 2] + 0.5 * dth
    d = s * torch.where(dth == 0, torch.ones_like(dth), torch.sin(0.5 * dth) / (0.5 * dth))
    torch.testing.assert_close(torch.stack(t.pose, 1), m.f(x, u), rtol=0, atol=0)
    torch.testing.assert_close(torch.stack(t.F_theta, 1),
                               torch.stack([-d * torch.sin(phi), d * torch.cos(phi)], 1))
    q_want = [0.01 * (s * torch.cos(x[:, 2])).abs(), 0.02 * (s * torch.sin(x[:, 2])).abs(),
              0.03 * s.abs() + 0.04 * dth.abs()]
    torch.testing.assert_close(torch.stack(t.q, 1), torch.stack(q_want, 1))
    if not input_noise:
        assert t.G is None and t.input_var is None
        t = m.step_terms(x, u, need_G=True)
        assert t.G is not None and t.input_var is None
    else:
        torch.testing.assert_close(torch.stack(t.input_var, 1), iv + ivm * u.abs())
    G = m.jacobians(x, u)[1]
    for r in range(3):
        for c in range(2):
            torch.testing.assert_close(torch.as_tensor(t.G[r][c], dtype=torch.float64).expand(12), G[:, r, c],
                                       rtol=0, atol=0)
    assert t.G[2] == (-1.0 / B_WHEEL, 1.0 / B_WHEEL)
    Q = process_noise(t)
    assert torch.equal(Q, Q.transpose(1, 2))
    assert torch.equal(Q, m.noise(x, u))
