"""DiffDrive's velocity-model (control-space, alpha) noise: against the velocity model written out
(Thrun's V M V^T, as the FilterPy reference of eval/mrclam_filterpy_ref.py computes it), autograd,
every filter path, the per-row tuner model, zero alphas bit for bit, and a whole filter run
against the FilterPy reference; plus the grid's odometry-stamp reading."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch.autograd.functional import jacobian

from eval.mrclam_filterpy_ref import run_robot, velocity_step
from ssavlad_torch.datasets.types import Odometry, Sightings
from ssavlad_torch.ekf import BatchedEKF
from ssavlad_torch.evaluation.mrclam_tune import RowwiseDiffDrive
from ssavlad_torch.fusion import Stream, make_grid, run_filter
from ssavlad_torch.motion import DiffDrive, travels_from_velocity
from ssavlad_torch.observation import RangeBearing

WB = 0.26
ALPHA = (0.4, 0.01, 1.0, 0.4)
F64 = torch.float64


def _velocities(n: int = 12, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 3, generator=g, dtype=F64)
    x[:, 2] = (torch.rand(n, generator=g, dtype=F64) * 2 - 1) * math.pi
    v = 0.3 * torch.randn(n, generator=g, dtype=F64)
    w = torch.randn(n, generator=g, dtype=F64)
    w[0] = 0.0                    # straight
    v[1] = 0.0                    # turn on the spot
    v[2], w[2] = 0.2, -2.5        # a sharp turn
    return x, v, w


@pytest.mark.parametrize("dt", [0.01, 0.05, 0.3])
def test_control_noise_is_the_velocity_models_V_M_VT(dt: float) -> None:
    """Q of DiffDrive(alpha) with Eq. 19 off is V M V^T with M = diag(a1 v^2 + a2 w^2,
    a3 v^2 + a4 w^2) and V = d f / d(v, w) of the velocity model (the reference's formulas), and
    the next pose is its arc; the parts of the noise add."""
    x, v, w = _velocities()
    u = travels_from_velocity(v, w, dt, WB)
    m = DiffDrive(WB, k_x=0, k_y=0, k_s_theta=0, k_theta_theta=0, alpha=ALPHA)
    Q, nxt = m.noise(x, u), m.f(x, u)
    a1, a2, a3, a4 = ALPHA
    for b in range(len(x)):
        ref, _, V = velocity_step(x[b].numpy(), float(v[b]), float(w[b]), dt)
        vb, wb = float(v[b]), float(w[b])
        M = np.diag([a1 * vb**2 + a2 * wb**2, a3 * vb**2 + a4 * wb**2])
        np.testing.assert_allclose(Q[b].numpy(), V @ M @ V.T, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(nxt[b, :2].numpy(), ref[:2], rtol=0, atol=1e-12)
        assert abs(math.remainder(float(nxt[b, 2]) - ref[2], 2 * math.pi)) < 1e-12
    kw = dict(k_x=1e-3, k_y=2e-3, k_s_theta=3e-3, k_theta_theta=4e-3, input_var=1e-6, input_var_per_m=1e-4)
    both = DiffDrive(WB, **kw, alpha=ALPHA).noise(x, u)
    torch.testing.assert_close(both, DiffDrive(WB, **kw).noise(x, u) + Q, rtol=1e-12, atol=1e-18)
    assert torch.equal(both, both.transpose(1, 2))


def test_control_jacobian_matches_autograd() -> None:
    """step_terms' G_c is the Jacobian of f with respect to (S, dtheta) (u = (S - b d/2, S + b d/2))."""
    x, v, w = _velocities()
    sd = torch.stack([v * 0.05, w * 0.05], 1)
    m = DiffDrive(WB, alpha=ALPHA)
    t = m.step_terms(x, travels_from_velocity(v, w, 0.05, WB))
    for b in range(len(x)):
        def f(q, b=b):
            u = torch.stack([q[0] - 0.5 * WB * q[1], q[0] + 0.5 * WB * q[1]])[None]
            return m.f(x[b:b + 1], u)[0]
        J = jacobian(f, sd[b])
        G = torch.tensor([[float(e if not torch.is_tensor(e) else e[b]) for e in row] for row in t.G_c],
                         dtype=F64)
        torch.testing.assert_close(G, J, rtol=1e-10, atol=1e-12)
    s, dth = sd.unbind(1)
    torch.testing.assert_close(torch.stack(t.control_var, 1),
                               torch.stack([0.4 * s**2 + 0.01 * dth**2, 1.0 * s**2 + 0.4 * dth**2], 1))


def test_bad_alpha_is_refused() -> None:
    for bad in ((1.0, 0.0, 0.0), (-1.0, 0, 0, 0), (float("nan"), 0, 0, 0)):
        with pytest.raises(ValueError, match="alpha"):
            DiffDrive(WB, alpha=bad)


def _filter_inputs(B: int = 4, T: int = 30, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    x0 = torch.randn(B, 3, generator=g, dtype=F64)
    u = travels_from_velocity(0.2 + 0.1 * torch.randn(B, T, generator=g, dtype=F64),
                              0.5 * torch.randn(B, T, generator=g, dtype=F64), 0.05, WB)
    return x0, u


@pytest.mark.parametrize("layout", ["batch_first", "batch_last"])
def test_alpha_noise_on_every_filter_path(layout: str) -> None:
    """The kernels (batch-last grids, batch-first matrices) predict P' = F P F^T + Q with the model's
    own Q; the batch equals each trajectory alone; propagate() equals the steps."""
    m = DiffDrive(WB, k_x=1e-4, k_y=1e-4, k_s_theta=1e-3, k_theta_theta=1e-3, alpha=ALPHA)
    x0, u = _filter_inputs()
    B, T = u.shape[:2]
    P0 = 0.01 * torch.eye(3, dtype=F64)
    ekf = BatchedEKF(x0, P0, layout=layout)
    x, P = x0.clone(), P0.expand(B, 3, 3).clone()
    singles = [BatchedEKF(x0[b:b + 1], P0, layout=layout) for b in range(B)]
    for k in range(T):
        F, _ = m.jacobians(x, u[:, k])
        P = F @ P @ F.transpose(1, 2) + m.noise(x, u[:, k])
        x = m.f(x, u[:, k])
        ekf.predict(m, u[:, k])
        for b, s in enumerate(singles):
            s.predict(m, u[b:b + 1, k])
    torch.testing.assert_close(ekf.P, P, rtol=0, atol=1e-12)
    torch.testing.assert_close(ekf.x[:, :2], x[:, :2], rtol=0, atol=1e-12)
    for b, s in enumerate(singles):
        torch.testing.assert_close(s.P[0], ekf.P[b], rtol=0, atol=1e-14)
    poses, Phi, Qc = m.propagate(x0, u)
    torch.testing.assert_close(Phi @ P0 @ Phi.transpose(1, 2) + Qc, P, rtol=0, atol=1e-12)
    torch.testing.assert_close(poses[:, -1, :2], x[:, :2], rtol=0, atol=1e-12)


def _grid_run(motion, B: int = 2):
    """run_filter on circles with range-bearing sightings: (x, P) of the run, step by step and composite."""
    ods = [Odometry(t=np.arange(0, 8, 0.01), v=np.full(800, 0.2 + 0.05 * b),
                    omega=np.full(800, 0.3 - 0.2 * b)) for b in range(B)]
    grid = make_grid(ods, dt=0.05, wheel_base=WB)
    rng = np.random.default_rng(0)
    lm = np.array([[2.0, 0.0], [0.0, 2.0]])
    ts = [np.sort(rng.uniform(0, 7.5, 12)) for _ in range(B)]
    zs = [np.stack([rng.uniform(0.5, 3, 12), rng.uniform(-1, 1, 12) * 0.3], 1) for _ in range(B)]
    ls = [rng.integers(0, 2, 12) for _ in range(B)]
    st = Stream.from_lists("lm", ts, zs, np.diag([0.3**2, 0.05**2]), RangeBearing(torch.as_tensor(lm)),
                           landmark=ls, gate=0.999)
    args = (grid, motion, torch.zeros(B, 3, dtype=F64), 1e-3 * torch.eye(3, dtype=F64), [st])
    return run_filter(*args, record_cov=True), run_filter(*args, record_cov=False)


def test_zero_alphas_are_bit_for_bit_and_the_composite_path_holds() -> None:
    """alpha = 0 runs the old code (the same bits, on the step-by-step and the composite path); with
    alphas, the composite prediction (propagate) equals the step-by-step filter."""
    kw = dict(k_x=1e-3, k_y=1e-3, k_s_theta=1e-2, k_theta_theta=1e-2)
    old, new = _grid_run(DiffDrive(WB, **kw)), _grid_run(DiffDrive(WB, **kw, alpha=(0.0, 0.0, 0.0, 0.0)))
    for a, b in zip(old, new):
        assert torch.equal(a.x, b.x) and torch.equal(a.filter.P, b.filter.P)
    step, comp = _grid_run(DiffDrive(WB, **kw, alpha=ALPHA))
    torch.testing.assert_close(comp.x, step.x, rtol=0, atol=1e-9)
    torch.testing.assert_close(comp.filter.P, step.filter.P, rtol=0, atol=1e-12)
    assert not torch.allclose(step.filter.P, old[0].filter.P)  # the alphas do something


def test_rowwise_alphas_equal_one_model_per_setting() -> None:
    """The tuner's per-row model: C alpha settings in one batch give each setting's own DiffDrive
    (Q to rounding); all-zero rows are the model without alphas, bit for bit."""
    x0, u = _filter_inputs(B=6)
    k = torch.full((6,), 1e-3, dtype=F64)
    settings = [(0.4, 0.01, 1.0, 0.4), (2.0, 0.0, 0.1, 3.0), (0.0, 0.0, 0.0, 0.5)]
    rows = [torch.tensor([s[i] for s in settings], dtype=F64).repeat_interleave(2) for i in range(4)]
    rw = RowwiseDiffDrive(WB, k, k, k, torch.zeros(6, dtype=F64), alpha=rows)
    Q = rw.noise(x0, u[:, 0])
    for c, s in enumerate(settings):
        ref = DiffDrive(WB, k_x=1e-3, k_y=1e-3, k_s_theta=1e-3, k_theta_theta=0.0, alpha=s)
        torch.testing.assert_close(Q[2 * c:2 * c + 2], ref.noise(x0[2 * c:2 * c + 2], u[2 * c:2 * c + 2, 0]),
                                   rtol=1e-12, atol=1e-18)
    zero = RowwiseDiffDrive(WB, k, k, k, torch.zeros(6, dtype=F64), alpha=[torch.zeros(6, dtype=F64)] * 4)
    plain = RowwiseDiffDrive(WB, k, k, k, torch.zeros(6, dtype=F64))
    assert torch.equal(zero.noise(x0, u[:, 0]), plain.noise(x0, u[:, 0]))


def test_library_filter_equals_the_filterpy_reference() -> None:
    """On a grid with the odometry's own period, sightings at message times, no gate and no
    re-acquisition, the library's EKF with alpha noise is the FilterPy velocity-model EKF
    (eval/mrclam_filterpy_ref.py) step for step."""
    dt, n = 0.02, 400
    rng = np.random.default_rng(4)
    t = dt * np.arange(n)
    od = Odometry(t=t, v=0.2 + 0.1 * np.sin(t), omega=0.6 * np.cos(0.7 * t))
    od.omega[50:80] = 0.0  # a straight stretch
    lm = np.array([[2.0, 1.0], [-1.0, 2.0], [1.0, -2.0]])
    idx = np.sort(rng.choice(np.arange(1, n), 60, replace=False))
    s = Sightings(t=t[idx], landmark=rng.integers(0, 3, 60), range=rng.uniform(1, 3, 60),
                  bearing=rng.uniform(-0.5, 0.5, 60))
    x0, P0 = np.array([0.1, -0.2, 0.3]), np.diag([0.01, 0.01, 0.003])
    grid = make_grid([od], dt=dt, wheel_base=WB)
    g = grid.t[0].numpy()
    alpha = (2.0, 0.05, 5.0, 2.0)
    ref, n_upd, _ = run_robot(od, s, lm, x0, P0, 0.0, g, alpha, 0.5, 0.05, math.inf, 1.0)
    st = Stream.from_lists("lm", [s.t], [np.stack([s.range, s.bearing], 1)], np.diag([0.5**2, 0.05**2]),
                           RangeBearing(torch.as_tensor(lm)), landmark=[s.landmark], gate=None)
    m = DiffDrive(WB, k_x=0, k_y=0, k_s_theta=0, k_theta_theta=0, alpha=alpha)
    res = run_filter(grid, m, torch.as_tensor(x0)[None], torch.as_tensor(P0), [st], record_cov=True)
    assert n_upd == 60
    np.testing.assert_allclose(res.x[0, :, :2].numpy(), ref, rtol=0, atol=1e-9)


def test_grid_end_stamp_reads_each_command_for_the_interval_before_it() -> None:
    """stamp='end': message i's (v, w) drives (t[i-1], t[i]]; across a gap the command after it."""
    od = Odometry(t=np.array([0.0, 0.1, 0.2, 1.2, 1.3]), v=np.array([1.0, 2.0, 3.0, 4.0, 5.0]),
                  omega=np.zeros(5))
    start = make_grid([od], dt=0.1, wheel_base=WB)
    end = make_grid([od], dt=0.1, wheel_base=WB, stamp="end")
    S = lambda g: (0.5 * g.u[0].sum(1)).numpy()  # noqa: E731
    np.testing.assert_allclose(S(start)[1:4], [0.1, 0.2, 0.3], atol=1e-12)
    np.testing.assert_allclose(S(end)[1:4], [0.2, 0.3, 0.4], atol=1e-12)
    np.testing.assert_allclose(S(end)[12:], [0.4, 0.5], atol=1e-12)  # the gap's last step, then message 4
    assert abs(S(end).sum() - (0.2 + 0.3 + 4.0 * 1.0 + 0.5)) < 1e-9
    with pytest.raises(ValueError, match="stamp"):
        make_grid([od], dt=0.1, wheel_base=WB, stamp="middle")


@pytest.mark.slow
def test_compiled_kernels_with_alphas_match_eager() -> None:
    """The torch.compile'd batch-last kernels predict with the alpha noise as the eager ones."""
    m = DiffDrive(WB, k_x=1e-4, k_y=1e-4, k_s_theta=1e-3, k_theta_theta=1e-3, alpha=ALPHA)
    x0, u = _filter_inputs(B=5, T=10, seed=2)
    P0 = 0.01 * torch.eye(3, dtype=F64)
    eager = BatchedEKF(x0, P0, layout="batch_last")
    comp = BatchedEKF(x0, P0, layout="batch_last", compile=True)
    for k in range(u.shape[1]):
        eager.predict(m, u[:, k])
        comp.predict(m, u[:, k])
    torch.testing.assert_close(comp.x, eager.x, rtol=0, atol=1e-10)
    torch.testing.assert_close(comp.P, eager.P, rtol=0, atol=1e-10)
