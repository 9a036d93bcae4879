"""Radio models against plain references: path-loss fit, windowed RSS, Eq. 7 / weighted centroid,
multilateration, fingerprint kNN, the Kalman tracker, the range-only Jacobian; batched = per fix."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ssavlad_torch.wsn.fingerprint import build_radio_map, fingerprint_knn
from ssavlad_torch.wsn.multilateration import multilaterate
from ssavlad_torch.wsn.pathloss_fit import fit_path_loss
from ssavlad_torch.wsn.range_model import RangeOnly
from ssavlad_torch.wsn.rss_centroid import centroid, connected, weighted_centroid
from ssavlad_torch.wsn.rss_window import window_rss
from ssavlad_torch.wsn.track_filter import kalman_track

D = torch.float64


def test_path_loss_fit_recovers_known_parameters():
    g = torch.Generator().manual_seed(0)
    A, N = 4, 20000
    p0 = torch.tensor([-40.0, -45.0, -50.0, -38.0], dtype=D)
    n = torch.tensor([2.0, 2.5, 3.0, 1.8], dtype=D)
    a = torch.randint(0, A, (N,), generator=g)
    d = 0.5 + 15 * torch.rand(N, generator=g, dtype=D)
    h = 1.5
    noise = 2.0 * torch.randn(N, generator=g, dtype=D)
    rss = p0[a] - 10 * n[a] * torch.log10(torch.sqrt(d**2 + h**2)) + noise
    fit = fit_path_loss(d, rss, a, A, heights=[0.0, 0.5, 1.0, 1.5, 2.0])
    assert fit.height == 1.5
    assert torch.allclose(fit.p0, p0, atol=0.5) and torch.allclose(fit.n, n, atol=0.05)
    assert torch.allclose(fit.sigma, torch.full((A,), 2.0, dtype=D), atol=0.1)
    # per anchor = numpy's polyfit per anchor (the plain reference)
    x = -10 * np.log10(np.sqrt(d.numpy() ** 2 + h**2))
    for k in range(A):
        b_ref, a_ref = np.polyfit(x[a.numpy() == k], rss.numpy()[a.numpy() == k], 1)
        assert fit.p0[k].item() == pytest.approx(a_ref, abs=1e-8) and fit.n[k].item() == pytest.approx(b_ref)
    glob = fit_path_loss(d, rss, a, A, per_anchor=False, heights=[1.5])
    b_ref, a_ref = np.polyfit(x, rss.numpy(), 1)
    assert torch.allclose(glob.p0, torch.full((A,), a_ref, dtype=D))
    assert glob.n[0].item() == pytest.approx(b_ref)
    # the inversion gives back the distances of noise-free RSS
    r, _ = fit.ranges(fit.mean_rss(torch.tensor([[3.0, 5.0, 7.0, 9.0]], dtype=D)))
    assert torch.allclose(r, torch.tensor([[3.0, 5.0, 7.0, 9.0]], dtype=D))
    with pytest.raises(ValueError, match="rss: sample 3 is not finite"):
        fit_path_loss(d[:5], torch.tensor([-50, -60, -70, math.inf, -60], dtype=D), a[:5], A)


def test_window_rss_against_loop():
    g = torch.Generator().manual_seed(1)
    t = torch.sort(10 * torch.rand(300, generator=g, dtype=D)).values
    a = torch.randint(0, 5, (300,), generator=g)
    r = -60 - 20 * torch.rand(300, generator=g, dtype=D)
    tq = torch.linspace(-1, 11, 50, dtype=D)
    m, c = window_rss(t, a, r, tq, 1.5, 5)
    for q in range(50):
        for k in range(5):
            sel = (t > tq[q] - 1.5) & (t <= tq[q]) & (a == k)
            assert c[q, k] == sel.sum()
            if sel.any():
                assert m[q, k].item() == pytest.approx(r[sel].mean().item())
            else:
                assert torch.isnan(m[q, k])
    with pytest.raises(ValueError, match="beacon 2 has a non-finite RSS"):
        window_rss(t[:3], a[:3], torch.tensor([-1.0, -2.0, math.nan], dtype=D), tq, 1.0, 5)
    with pytest.raises(ValueError, match="beacon 0 names anchor 7"):
        window_rss(t[:1], torch.tensor([7]), r[:1], tq, 1.0, 5)


def test_centroids_against_loop_and_bad_input():
    g = torch.Generator().manual_seed(2)
    axy = 10 * torch.rand(6, 2, generator=g, dtype=D)
    rss = -50 - 40 * torch.rand(40, 6, generator=g, dtype=D)
    rss[torch.rand(40, 6, generator=g) < 0.3] = math.nan
    rss[5] = math.nan  # a fix with no anchor heard: no fix
    conn = connected(rss, -75.0)
    xy, ok = centroid(axy, conn)
    wxy, wok = weighted_centroid(axy, rss, connected(rss, -1e9), k=3, power=0.5)
    assert not ok[5] and not wok[5] and torch.isnan(xy[5]).all()
    for q in range(40):
        c = [i for i in range(6) if math.isfinite(rss[q, i]) and rss[q, i] >= -75.0]
        if c:
            assert torch.allclose(xy[q], axy[c].mean(0))
        heard = sorted((i for i in range(6) if math.isfinite(rss[q, i])), key=lambda i: -rss[q, i])[:3]
        if heard:
            w = torch.tensor([10 ** (rss[q, i] / 10) for i in heard], dtype=D) ** 0.5
            assert torch.allclose(wxy[q], (w[:, None] * axy[heard]).sum(0) / w.sum())
    bad = axy.clone()
    bad[2, 1] = math.nan
    with pytest.raises(ValueError, match="anchor 2 has a non-finite position"):
        centroid(bad, conn)
    with pytest.raises(ValueError, match="anchor 2 has a non-finite position"):
        multilaterate(bad, rss, torch.ones_like(rss), xy)


def test_multilateration_closed_form_and_batched():
    # closed form: anchors at (0,0), (L,0), (0,L); x = (r0^2 - r1^2 + L^2) / 2L, y likewise
    L = 6.0
    axy = torch.tensor([[0.0, 0.0], [L, 0.0], [0.0, L]], dtype=D)
    g = torch.Generator().manual_seed(3)
    p = 1 + 4 * torch.rand(30, 2, generator=g, dtype=D)
    r = (p[:, None] - axy[None]).norm(dim=-1)
    xy, cov, ok = multilaterate(axy, r, torch.full_like(r, 0.1), torch.full_like(p, 3.0))
    x_cf = (r[:, 0] ** 2 - r[:, 1] ** 2 + L**2) / (2 * L)
    y_cf = (r[:, 0] ** 2 - r[:, 2] ** 2 + L**2) / (2 * L)
    assert ok.all() and torch.allclose(xy, torch.stack([x_cf, y_cf], -1), atol=1e-9)
    # noisy ranges, 5 anchors, some missing: batched = one fix at a time; too few anchors: no fix
    axy5 = torch.tensor([[0, 0], [8, 0], [0, 8], [8, 8], [4, -2]], dtype=D)
    rn = (p[:, None] - axy5[None]).norm(dim=-1) + 0.2 * torch.randn(30, 5, generator=g, dtype=D)
    rn[torch.rand(30, 5, generator=g) < 0.2] = math.nan
    rn[0, :3] = math.nan
    sd = 0.1 + 0.05 * rn.nan_to_num(1.0)
    x0 = torch.full_like(p, 4.0)
    xb, cb, vb = multilaterate(axy5, rn, sd, x0)
    for q in range(30):
        x1, c1, v1 = multilaterate(axy5, rn[q:q + 1], sd[q:q + 1], x0[q:q + 1])
        assert bool(v1[0]) == bool(vb[q])
        if vb[q]:
            assert torch.allclose(x1[0], xb[q], atol=1e-10) and torch.allclose(c1[0], cb[q], atol=1e-10)
    assert not vb[0]
    scipy_opt = pytest.importorskip("scipy.optimize")
    q = int(torch.nonzero(vb)[1])
    m = torch.isfinite(rn[q])
    ref = scipy_opt.least_squares(
        lambda x: (np.linalg.norm(x - axy5[m].numpy(), axis=1) - rn[q, m].numpy()) / sd[q, m].numpy(),
        x0[q].numpy()).x
    assert np.allclose(xb[q].numpy(), ref, atol=1e-6)


def test_fingerprint_against_brute_force():
    g = torch.Generator().manual_seed(4)
    rss = -50 - 40 * torch.rand(200, 5, generator=g, dtype=D)
    rss[torch.rand(200, 5, generator=g) < 0.2] = math.nan
    xy = 10 * torch.rand(200, 2, generator=g, dtype=D)
    rmap = build_radio_map(rss, xy)
    qr = -50 - 40 * torch.rand(25, 5, generator=g, dtype=D)
    qr[3] = math.nan
    out, cov, ok = fingerprint_knn(rmap, qr, 7, chunk=4)
    assert not ok[3]
    F = np.nan_to_num(rss.numpy(), nan=rmap.floor).clip(rmap.floor)
    for q in range(25):
        if q == 3:
            continue
        v = np.nan_to_num(qr[q].numpy(), nan=rmap.floor).clip(rmap.floor)
        dist = [math.sqrt(sum((v[j] - F[i, j]) ** 2 for j in range(5))) for i in range(200)]
        nn = np.argsort(dist)[:7]
        assert np.allclose(out[q].numpy(), xy.numpy()[nn].mean(0))
        e = xy.numpy()[nn] - xy.numpy()[nn].mean(0)
        assert np.allclose(cov[q].numpy(), e.T @ e / 7)


def test_range_only_jacobian_against_autograd():
    g = torch.Generator().manual_seed(5)
    axy = 5 * torch.rand(4, 2, generator=g, dtype=D)
    model = RangeOnly(axy)
    x = 5 * torch.rand(8, 3, generator=g, dtype=D)
    lm = torch.randint(0, 4, (8,), generator=g)
    H = model.jacobian(x, lm)
    for b in range(8):
        J = torch.autograd.functional.jacobian(lambda s: model.h(s[None], lm[b:b + 1])[0], x[b])
        assert torch.allclose(H[b], J, atol=1e-12)
    with pytest.raises(ValueError, match="anchor 1 has a non-finite position"):
        RangeOnly(torch.tensor([[0.0, 0.0], [math.nan, 1.0]]))


def _kf_reference(t, z, R, valid, q, v0):
    """A plain numpy constant-velocity Kalman filter, one filter, step by step."""
    x, P, started, out = np.zeros(4), np.eye(4), False, []
    H = np.hstack([np.eye(2), np.zeros((2, 2))])
    for k in range(len(t)):
        dt = t[k] - t[k - 1] if k else 0.0
        F = np.eye(4)
        F[0, 2] = F[1, 3] = dt
        Q = q * np.block([[dt**3 / 3 * np.eye(2), dt**2 / 2 * np.eye(2)],
                          [dt**2 / 2 * np.eye(2), dt * np.eye(2)]])
        x, P = F @ x, F @ P @ F.T + Q
        if valid[k] and not started:
            x = np.r_[z[k], 0, 0]
            P = np.zeros((4, 4))
            P[:2, :2], P[2:, 2:] = R[k], v0**2 * np.eye(2)
            started = True
        elif valid[k]:
            S = H @ P @ H.T + R[k]
            K = P @ H.T @ np.linalg.inv(S)
            x = x + K @ (z[k] - H @ x)
            P = P - K @ H @ P
        out.append(x[:2].copy() if started else np.full(2, np.nan))
    return np.array(out)


def test_kalman_track_against_reference_and_batched():
    g = torch.Generator().manual_seed(6)
    T = 60
    t = torch.cumsum(0.2 + 0.3 * torch.rand(T, generator=g, dtype=D), 0)
    z = torch.randn(3, T, 2, generator=g, dtype=D).cumsum(1)
    R = torch.eye(2, dtype=D).expand(3, T, 2, 2) * torch.tensor([0.5, 1.0, 2.0], dtype=D)[:, None, None, None]
    valid = torch.rand(3, T, generator=g) > 0.3
    valid[:, :2] = False
    q = torch.tensor([0.01, 0.1, 1.0], dtype=D)
    out, _ = kalman_track(t, z, R, valid, q, v0=0.5)
    for b in range(3):
        ref = _kf_reference(t.numpy(), z[b].numpy(), R[b].numpy(), valid[b].numpy(), float(q[b]), 0.5)
        assert np.allclose(out[b].numpy(), ref, atol=1e-9, equal_nan=True)
        one, _ = kalman_track(t, z[b:b + 1], R[b:b + 1], valid[b:b + 1], q[b:b + 1], v0=0.5)
        assert torch.allclose(one[0], out[b], equal_nan=True)
