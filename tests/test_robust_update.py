"""Robust and iterated measurement updates (ekf.robust): against plain per-item loops, Eq. 13, the
Huber objective, batched == per item, and a planted outlier in a simulated run."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ssavlad_torch.config import ConfigError, load_config
from ssavlad_torch.ekf import BatchedEKF, UpdateMethod, batch_first, robust
from ssavlad_torch.evaluation.mrclam import MrclamConfig, RangeBearingConfig
from ssavlad_torch.motion import DiffDrive
from ssavlad_torch.observation import RangeBearing

LANDMARKS = np.array([[2.0, 1.0], [-1.5, 2.5], [0.5, -2.0], [3.0, -1.0]])


def wrap(a: float) -> float:
    return math.pi - ((math.pi - a) % (2 * math.pi))


def rb_np(x: np.ndarray, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Range-bearing h (2,) and its Jacobian (2, 3), written out."""
    dx, dy = m[0] - x[0], m[1] - x[1]
    q = dx * dx + dy * dy
    r = math.sqrt(q)
    return (np.array([r, wrap(math.atan2(dy, dx) - x[2])]),
            np.array([[-dx / r, -dy / r, 0.0], [dy / q, -dx / q, -1.0]]))


def resid(z: np.ndarray, zhat: np.ndarray) -> np.ndarray:
    return np.array([z[0] - zhat[0], wrap(z[1] - zhat[1])])


def joseph(P, K, H, R):
    A = np.eye(len(P)) - K @ H
    return A @ P @ A.T + K @ R @ K.T


def gauss_newton_np(x0, P, z, R, m, iters):
    """The iterated EKF for one item: Gauss-Newton on the MAP cost (Bell and Cathey)."""
    xi = x0.copy()
    for _ in range(iters):
        zhat, H = rb_np(xi, m)
        K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
        d = x0 - xi
        d[2] = wrap(d[2])
        xi = x0 + K @ (resid(z, zhat) - H @ d)
        xi[2] = wrap(xi[2])
    return xi, joseph(P, K, H, R)


def huber_irls_np(x0, P, z, R, m, k, iters, relinearise=False):
    """Huber IRLS for one item, threshold k innovation stds, weights on the residual at each iterate."""
    zhat0, H0 = rb_np(x0, m)
    y0 = resid(z, zhat0)
    s = np.sqrt(np.diag(H0 @ P @ H0.T + R))
    xi = x0.copy()
    for _ in range(iters):
        if relinearise:
            zhat, H = rb_np(xi, m)
            d = x0 - xi
            d[2] = wrap(d[2])
            r, shift = resid(z, zhat), resid(z, zhat) - H @ d
        else:
            d = xi - x0
            d[2] = wrap(d[2])
            H, r, shift = H0, y0 - H0 @ d, y0
        w = np.array([min(1.0, k / abs(e)) if e != 0 else 1.0 for e in r / s])
        Rw = R / np.sqrt(np.outer(w, w))
        K = P @ H.T @ np.linalg.inv(H @ P @ H.T + Rw)
        xi = x0 + K @ shift
        xi[2] = wrap(xi[2])
    return xi, joseph(P, K, H, Rw)


def problem(B: int, seed: int = 0, outlier: float = 0.0):
    """B priors (heading errors of up to 0.3 rad, so the heading's nonlinearity matters), landmarks
    at 1-3 m, measurements of the true pose with noise, an ``outlier`` (rad) added to the bearings."""
    g = np.random.default_rng(seed)
    truth = np.c_[g.uniform(-0.5, 0.5, (B, 2)), g.uniform(-3, 3, B)]
    x0 = truth + np.c_[g.normal(0, 0.2, (B, 2)), g.uniform(-0.3, 0.3, B)]
    A = g.normal(0, 1, (B, 3, 3))
    P = 0.02 * A @ A.transpose(0, 2, 1) + np.diag([0.04, 0.04, 0.05])
    lm = g.integers(0, len(LANDMARKS), B)
    R = np.stack([np.diag([g.uniform(0.01, 0.05) ** 2, g.uniform(0.01, 0.03) ** 2]) for _ in range(B)])
    z = np.stack([rb_np(truth[b], LANDMARKS[lm[b]])[0] + g.normal(0, np.sqrt(np.diag(R[b])))
                  for b in range(B)])
    z[:, 1] += outlier
    return x0, P, z, R, lm


def t(a, dtype=torch.float64, device="cpu"):
    return torch.as_tensor(a, dtype=dtype, device=device)


def run_robust(x0, P, z, R, lm, method, a=None):
    model = RangeBearing(t(LANDMARKS))
    return robust.update(model, torch.as_tensor(lm), t(x0), t(P), t(z), t(R), a, method)


@pytest.mark.parametrize("iters", [1, 2, 5])
def test_iekf_equals_a_per_item_gauss_newton_loop(iters):
    x0, P, z, R, lm = problem(12)
    x, Pn = run_robust(x0, P, z, R, lm, UpdateMethod("iekf", iterations=iters))[:2]
    for b in range(len(x0)):
        xr, Pr = gauss_newton_np(x0[b], P[b], z[b], R[b], LANDMARKS[lm[b]], iters)
        np.testing.assert_allclose(x[b].numpy(), xr, rtol=0, atol=1e-9)
        np.testing.assert_allclose(Pn[b].numpy(), Pr, rtol=0, atol=1e-9)


def test_iekf_moves_and_lowers_the_map_cost():
    """More iterations move the estimate (the heading's nonlinearity) and lower the MAP cost."""
    x0, P, z, R, lm = problem(12, seed=1)
    model = RangeBearing(t(LANDMARKS))

    def cost(x):
        d = robust._state_diff(x, t(x0))
        r = model.residual(t(z), model.h(x, torch.as_tensor(lm)))
        return (0.5 * (d[:, None] @ torch.linalg.solve(t(P), d[:, :, None]))[:, 0, 0]
                + 0.5 * (r[:, None] @ torch.linalg.solve(t(R), r[:, :, None]))[:, 0, 0])

    x1 = run_robust(x0, P, z, R, lm, UpdateMethod("iekf", iterations=1))[0]
    x5 = run_robust(x0, P, z, R, lm, UpdateMethod("iekf", iterations=5))[0]
    assert float((x5 - x1).abs().max()) > 1e-3
    assert bool((cost(x5) <= cost(x1) + 1e-12).all()) and float((cost(x1) - cost(x5)).max()) > 1e-3


@pytest.mark.parametrize("layout", ["batch_first", "batch_last"])
def test_one_iteration_is_the_standard_update(layout):
    x0, P, z, R, lm = problem(9, seed=2)
    model = RangeBearing(t(LANDMARKS))
    ref = batch_first.update(model, torch.as_tensor(lm), t(x0), t(P), t(z), t(R), None)
    got = run_robust(x0, P, z, R, lm, UpdateMethod("iekf", iterations=1))
    for r_, g_ in zip(ref, got):
        torch.testing.assert_close(g_, r_, rtol=0, atol=1e-12)
    # through the filter, with a missing component, either layout, against Eq. 13
    mask = torch.ones(9, 2, dtype=torch.bool)
    mask[3, 1] = False
    outs = []
    for method in (None, UpdateMethod("iekf", iterations=1)):
        ekf = BatchedEKF(t(x0), t(P), layout=layout)
        d = ekf.update(t(z), model, t(R), mask, gate=0.999, landmark=torch.as_tensor(lm), diagnostics=True,
                       method=method)
        outs.append((ekf.x.clone(), ekf.P.clone(), d.nis, d.accepted))
    for r_, g_ in zip(*outs):
        torch.testing.assert_close(g_, r_, rtol=0, atol=1e-12, equal_nan=True)


@pytest.mark.parametrize("kind", ["huber", "iekf-huber"])
@pytest.mark.parametrize("iters", [1, 3])
def test_huber_equals_a_hand_written_irls_loop(kind, iters):
    x0, P, z, R, lm = problem(12, seed=3, outlier=0.0)
    z[::2, 1] += 0.8  # every second bearing an outlier of several innovation stds
    got = run_robust(x0, P, z, R, lm, UpdateMethod(kind, huber_k=1.345, iterations=iters))
    downweighted = 0
    for b in range(len(x0)):
        xr, Pr = huber_irls_np(x0[b], P[b], z[b], R[b], LANDMARKS[lm[b]], 1.345, iters,
                               relinearise=kind == "iekf-huber")
        np.testing.assert_allclose(got[0][b].numpy(), xr, rtol=0, atol=1e-9)
        np.testing.assert_allclose(got[1][b].numpy(), Pr, rtol=0, atol=1e-9)
        zh, H = rb_np(x0[b], LANDMARKS[lm[b]])
        downweighted += int((np.abs(resid(z[b], zh)) / np.sqrt(np.diag(H @ P[b] @ H.T + R[b])) > 1.345).any())
    assert downweighted >= 4  # the test exercises the weights, not just Eq. 13


def test_huber_fixed_point_minimises_the_huber_cost():
    """Converged IRLS (linearised h) is a stationary point of
    J = |x - x0|_P^2 / 2 + sum c_j rho(r_j / s_j)."""
    x0, P, z, R, lm = problem(8, seed=4)
    P = P / 100.0  # a confident prior: the outliers stay outliers after the update
    z[::2, 1] += 0.5
    model = RangeBearing(t(LANDMARKS))
    lmt = torch.as_tensor(lm)
    x = run_robust(x0, P, z, R, lm, UpdateMethod("huber", iterations=150))[0]
    H, y = model.jacobian(t(x0), lmt), model.residual(t(z), model.h(t(x0), lmt))
    s = torch.diagonal(H @ t(P) @ H.mT + t(R), dim1=1, dim2=2).sqrt()
    c = s**2 / torch.diagonal(t(R), dim1=1, dim2=2)
    xv = x.clone().requires_grad_(True)
    e = (y - (H @ (xv - t(x0))[:, :, None])[:, :, 0]) / s
    k = 1.345
    rho = torch.where(e.abs() <= k, 0.5 * e**2, k * e.abs() - 0.5 * k * k)
    d = xv - t(x0)
    J = 0.5 * (d[:, None] @ torch.linalg.solve(t(P), d[:, :, None])).sum() + (c * rho).sum()
    (grad,) = torch.autograd.grad(J, xv)
    assert float(grad.abs().max()) < 1e-6  # (the terms are of order 1e2: P is small)
    assert float((e.abs() > k).sum()) >= 4


@pytest.mark.parametrize("kind", ["huber", "iekf", "iekf-huber"])
@pytest.mark.parametrize("layout", ["batch_first", "batch_last"])
def test_batched_equals_per_item(kind, layout, device):
    x0, P, z, R, lm = problem(7, seed=5, outlier=0.05)
    model = RangeBearing(t(LANDMARKS, device=device))
    mask = torch.ones(7, 2, dtype=torch.bool)
    mask[2, 0] = False  # a missing range
    method = UpdateMethod(kind, iterations=3)

    def run(idx):
        ekf = BatchedEKF(t(x0[idx], device=device), t(P[idx], device=device), layout=layout)
        d = ekf.update(t(z[idx], device=device), model, t(R[idx], device=device), mask[idx].to(device),
                       gate=0.999, landmark=torch.as_tensor(lm[idx], device=device), diagnostics=True,
                       method=method)
        return ekf.x.cpu(), ekf.P.cpu(), d.accepted.cpu()

    xa, Pa, acc = run(np.arange(7))
    for b in range(7):
        xb, Pb, accb = run(np.array([b]))
        torch.testing.assert_close(xa[b:b + 1], xb, rtol=0, atol=1e-12)
        torch.testing.assert_close(Pa[b:b + 1], Pb, rtol=0, atol=1e-12)
        assert acc[b] == accb[0]


def test_float32_matches_float64():
    x0, P, z, R, lm = problem(6, seed=6, outlier=0.05)
    m = UpdateMethod("iekf-huber")
    x64 = run_robust(x0, P, z, R, lm, m)[0]
    model = RangeBearing(t(LANDMARKS, torch.float32))
    x32 = robust.update(model, torch.as_tensor(lm), t(x0, torch.float32), t(P, torch.float32),
                        t(z, torch.float32), t(R, torch.float32), None, m)[0]
    assert x32.dtype == torch.float32
    torch.testing.assert_close(x32.double(), x64, rtol=0, atol=1e-4)


def _simulated_run(method: UpdateMethod | None, outlier_step: int | None) -> torch.Tensor:
    """A robot on a circle among 4 landmarks, 4 trajectories (different noise draws), one sighting a
    step; at ``outlier_step`` every trajectory's bearing is off by 0.15 rad (about 10 innovation
    stds: a misread barcode); no gate, so the estimator alone deals with it."""
    g = torch.Generator().manual_seed(7)
    B, T, wb = 4, 50, 0.3
    motion = DiffDrive(wb, k_x=1e-4, k_y=1e-4, k_s_theta=1e-4, k_theta_theta=1e-4)
    u = torch.tensor([0.05, 0.06], dtype=torch.float64).expand(B, 2)
    truth = torch.zeros(B, 3, dtype=torch.float64)
    ekf = BatchedEKF(truth.clone(), 0.01 * torch.eye(3, dtype=torch.float64), validate=False)
    model = RangeBearing(t(LANDMARKS))
    R = torch.diag(t([0.02**2, 0.01**2]))
    out = []
    for k in range(T):
        truth = motion.f(truth, u)
        ekf.predict(motion, u + 0.002 * torch.randn(B, 2, generator=g, dtype=torch.float64))
        lm = torch.full((B,), k % 4)
        noise = torch.randn(B, 2, generator=g, dtype=torch.float64) * torch.tensor([0.02, 0.01])
        z = model.h(truth, lm) + noise
        if k == outlier_step:
            z[:, 1] += 0.15
        ekf.update(z, model, R, landmark=lm, method=method)
        out.append(ekf.x.clone())
    return torch.stack(out, 1)


@pytest.mark.parametrize("kind", ["huber", "iekf-huber"])
def test_planted_outlier_moves_the_estimate_less(kind):
    method = UpdateMethod(kind)
    shift = {}
    for name, m in (("standard", None), (kind, method)):
        clean, dirty = _simulated_run(m, None), _simulated_run(m, 25)
        shift[name] = float((dirty - clean)[:, 25:, :2].norm(dim=-1).max())
    assert shift["standard"] > 0.01  # the outlier matters to Eq. 13
    assert shift[kind] < 0.5 * shift["standard"]


def test_config_and_method_errors():
    assert RangeBearingConfig().method() is None  # the default is Eq. 13
    assert RangeBearingConfig(update="iekf", update_iterations=2).method() == UpdateMethod("iekf", 1.345, 2)
    with pytest.raises(ConfigError, match="update"):
        load_config(MrclamConfig, overrides=["range_bearing.update=hubr"])
    for bad in ("range_bearing.huber_k=-1", "range_bearing.update_iterations=0"):  # read, not run
        with pytest.raises(ConfigError, match=bad.split(".")[1].split("=")[0]):
            load_config(MrclamConfig, overrides=[bad])
    with pytest.raises(ValueError, match="huber_k"):
        UpdateMethod("huber", huber_k=0.0)
    with pytest.raises(ValueError, match="update_iterations"):
        UpdateMethod("iekf", iterations=0)
    with pytest.raises(ValueError, match="update"):
        UpdateMethod("robust")


def test_stream_update_reaches_the_filter():
    """``Stream.update`` is what run_filter's updates use: one IEKF iteration is Eq. 13 (to rounding),
    and Huber gives another run, the same as a hand loop of ``BatchedEKF.update(method=)``."""
    from ssavlad_torch.datasets.types import Odometry
    from ssavlad_torch.fusion import Stream, make_grid, run_filter

    WB, dt = 0.26, 0.1
    ts = np.arange(0.0, 3.0 + 1e-9, 0.01)
    od = [Odometry(t=ts, v=np.full(len(ts), 0.3), omega=np.full(len(ts), w)) for w in (0.2, -0.3)]
    grid = make_grid(od, dt=dt, wheel_base=WB)
    motion = DiffDrive(WB, k_x=1e-3, k_y=1e-3, k_s_theta=1e-3, k_theta_theta=1e-3)
    g = np.random.default_rng(8)
    st = [np.arange(0.25, 3.0, 0.5) for _ in range(2)]  # one sighting between grid steps
    zs = [np.c_[g.uniform(1, 3, len(s)), g.uniform(-1, 1, len(s))] for s in st]
    lms = [g.integers(0, len(LANDMARKS), len(s)) for s in st]
    R = np.diag([0.05**2, 0.02**2])
    x0 = torch.zeros(2, 3, dtype=torch.float64)
    P0 = 0.01 * torch.eye(3, dtype=torch.float64)
    model = RangeBearing(t(LANDMARKS))

    def run(method):
        s = Stream.from_lists("landmarks", st, zs, R, model, landmark=lms)  # random z: no gate
        s.update = method
        return run_filter(grid, motion, x0, P0, [s], record_cov=False).x

    torch.testing.assert_close(run(UpdateMethod("iekf", iterations=1)), run(None), rtol=0, atol=1e-12)
    huber = run(UpdateMethod("huber"))
    assert float((huber - run(None)).abs().max()) > 1e-4
    ekf = BatchedEKF(x0, P0)  # the hand loop: predict each step, update at the step after a sighting
    xs = [ekf.x.clone()]
    for k in range(1, grid.num_steps):
        ekf.predict(motion, grid.u[:, k])
        for b in range(2):
            hit = np.nonzero((st[b] > grid.t[b, k - 1].item()) & (st[b] <= grid.t[b, k].item()))[0]
            for e in hit:
                zb = torch.full((2, 2), float("nan"), dtype=torch.float64)
                zb[b] = t(zs[b][e])
                lmb = torch.zeros(2, dtype=torch.long)
                lmb[b] = int(lms[b][e])
                ekf.update(zb, model, t(R), landmark=lmb, method=UpdateMethod("huber"))
        xs.append(ekf.x.clone())
    torch.testing.assert_close(huber, torch.stack(xs, 1), rtol=0, atol=1e-9)


def test_slam_mode_one_iteration_is_the_standard_update():
    """In EKF-SLAM mode (landmark columns in the state) the update is the same code on n = 3 + 2 L."""
    x0, P, z, R, lm = problem(5, seed=9)
    model = RangeBearing()
    outs = []
    for method in (None, UpdateMethod("iekf", iterations=1), UpdateMethod("iekf-huber")):
        ekf = BatchedEKF(t(x0), t(P), num_landmarks=len(LANDMARKS))
        first = ekf.update(t(z), model, t(R), landmark=torch.as_tensor(lm), diagnostics=True)  # initialise
        assert bool(first.initialized.all())
        d = ekf.update(t(z) + 0.01, model, t(R), landmark=torch.as_tensor(lm), diagnostics=True,
                       method=method)
        assert bool(d.accepted.all())
        outs.append((ekf.x.clone(), ekf.P.clone()))
    for r_, g_ in zip(outs[0], outs[1]):
        torch.testing.assert_close(g_, r_, rtol=0, atol=1e-12)
    assert float((outs[2][0] - outs[0][0]).abs().max()) > 1e-6
