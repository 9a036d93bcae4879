"""The BLE methods added for issue 15's floors against plain references: the rss-posterior grid fix
(a loop over fixes and grid points), Huber multilateration (scipy's robust least squares), the
heading motion model (a numpy Kalman filter), the blocked CV folds and the floor-plan loader; batched
equals per fix / per filter."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ssavlad_torch.datasets import DatasetFormatError, load_ble_flat
from ssavlad_torch.datasets.ble_flat import read_layout
from ssavlad_torch.evaluation.kind_radio import ble_area, ble_segment
from ssavlad_torch.evaluation.radio_ble import RadioConfig, run_methods
from ssavlad_torch.evaluation.radio_fit import cv_folds, fit_methods
from ssavlad_torch.wsn.multilateration import multilaterate
from ssavlad_torch.wsn.pathloss_fit import PathLossFit
from ssavlad_torch.wsn.rss_grid import area_grid, rss_posterior
from ssavlad_torch.wsn.track_filter import kalman_track
from tests.conftest import shared_data_dir

D = torch.float64
FLAT = shared_data_dir() / "ble_flat"


def _pl(A: int) -> PathLossFit:
    return PathLossFit(p0=torch.linspace(-40, -45, A, dtype=D), n=torch.linspace(2.0, 3.0, A, dtype=D),
                       sigma=torch.linspace(3.0, 5.0, A, dtype=D), height=1.5, count=torch.ones(A, dtype=D),
                       per_anchor=True)


@pytest.mark.parametrize("huber", [None, 1.345])
def test_rss_posterior_against_loop(huber):
    g = torch.Generator().manual_seed(10)
    axy = 6 * torch.rand(4, 2, generator=g, dtype=D)
    grid = area_grid(0.75, anchor_xy=axy.numpy(), margin=0.5)
    pl = _pl(4)
    rss = -45 - 25 * torch.rand(9, 4, generator=g, dtype=D)
    rss[torch.rand(9, 4, generator=g) < 0.3] = math.nan
    rss[2] = math.nan  # no anchor heard: no fix
    xy, cov, ok = rss_posterior(grid, axy, rss, pl, huber=huber)
    assert ok.tolist() == torch.isfinite(rss).any(-1).tolist() and not ok[2] and torch.isnan(xy[2]).all()
    for q in range(9):
        if not ok[q]:
            continue
        nll = []
        for m in range(len(grid)):
            s = 0.0
            for a in range(4):
                if math.isfinite(rss[q, a]):
                    d = math.sqrt(float((grid[m] - axy[a]).square().sum()) + pl.height**2)
                    z = abs(float(rss[q, a]) - (float(pl.p0[a]) - 10 * float(pl.n[a]) * math.log10(d)))
                    z /= float(pl.sigma[a])
                    s += 0.5 * z * z if huber is None or z <= huber else huber * z - 0.5 * huber**2
            nll.append(s)
        w = np.exp(-(np.array(nll) - min(nll)))
        w /= w.sum()
        mu = w @ grid.numpy()
        e = grid.numpy() - mu
        assert np.allclose(xy[q].numpy(), mu, atol=1e-10)
        assert np.allclose(cov[q].numpy(), (w[:, None] * e).T @ e, atol=1e-10)
    one = torch.cat([rss_posterior(grid, axy, rss[q:q + 1], pl, huber=huber)[0] for q in range(9)])
    assert torch.allclose(one, xy, equal_nan=True)  # batched = per fix
    bad = axy.clone()
    bad[3, 0] = math.nan
    with pytest.raises(ValueError, match="anchor 3 has a non-finite position"):
        rss_posterior(grid, bad, rss, pl)
    with pytest.raises(ValueError, match="infinite RSS"):
        rss_posterior(grid, axy, torch.full((1, 4), -math.inf, dtype=D), pl)


def test_area_grid_inside_the_floor_plan():
    L = np.array([[0, 0], [4, 0], [4, 1], [1, 1], [1, 3], [0, 3]], float)  # an L shape
    g = area_grid(0.5, polygon=L).numpy()
    inside = ((g[:, 1] < 1) & (g[:, 0] < 4)) | ((g[:, 0] < 1) & (g[:, 1] < 3))
    assert inside.all() and len(g) == 8 * 2 + 2 * 4
    with pytest.raises(ValueError, match="polygon"):
        area_grid(0.5, polygon=np.array([[0.0, 0.0], [1.0, math.nan], [0.0, 1.0]]))


def test_huber_multilateration_against_scipy():
    scipy_opt = pytest.importorskip("scipy.optimize")
    axy = torch.tensor([[0, 0], [8, 0], [0, 8], [8, 8], [4, -2]], dtype=D)
    p = torch.tensor([[3.0, 2.0], [5.0, 6.0], [1.0, 4.0]], dtype=D)
    r = (p[:, None] - axy[None]).norm(dim=-1)
    xy, _, ok = multilaterate(axy, r, torch.full_like(r, 0.2), torch.full_like(p, 4.0), huber=1.345)
    assert ok.all() and torch.allclose(xy, p, atol=1e-8)  # consistent ranges: the exact point
    r_out = r.clone()
    r_out[:, 1] += 3.0  # one anchor behind a wall
    sd = torch.full_like(r, 0.2)
    xh, _, _ = multilaterate(axy, r_out, sd, torch.full_like(p, 4.0), huber=1.345, n_iter=100)
    xl, _, _ = multilaterate(axy, r_out, sd, torch.full_like(p, 4.0), n_iter=100)
    for q in range(3):
        f = lambda x: (np.linalg.norm(x - axy.numpy(), axis=1) - r_out[q].numpy()) / 0.2  # noqa: E731
        ref = scipy_opt.least_squares(f, np.array([4.0, 4.0]), loss="huber", f_scale=1.345,
                                      xtol=1e-12, ftol=1e-12, gtol=1e-12).x
        assert np.allclose(xh[q].numpy(), ref, atol=1e-5)
        one, _, _ = multilaterate(axy, r_out[q:q + 1], sd[q:q + 1], torch.full((1, 2), 4.0, dtype=D),
                                  huber=1.345, n_iter=100)
        assert torch.allclose(one[0], xh[q], atol=1e-10)  # batched = per fix
    assert ((xh - p).norm(dim=-1) < (xl - p).norm(dim=-1)).all()  # the outlier pulls less


def _heading_reference(t, z, R, valid, q, q_pos, v0, hd):
    """A plain numpy Kalman filter with the heading model, one filter, step by step."""
    x, P, started, out = np.zeros(3), np.eye(3), False, []
    H = np.hstack([np.eye(2), np.zeros((2, 1))])
    for k in range(len(t)):
        dt = t[k] - t[k - 1] if k else 0.0
        u = np.array([math.cos(hd[max(k - 1, 0)]), math.sin(hd[max(k - 1, 0)])])
        F = np.eye(3)
        F[:2, 2] = dt * u
        Q = q * np.block([[dt**3 / 3 * np.outer(u, u), dt**2 / 2 * u[:, None]],
                          [dt**2 / 2 * u[None], np.array([[dt]])]])
        Q[:2, :2] += q_pos * dt * np.eye(2)
        x, P = F @ x, F @ P @ F.T + Q
        if valid[k] and not started:
            x, P, started = np.r_[z[k], 0.0], np.zeros((3, 3)), True
            P[:2, :2], P[2, 2] = R[k], v0**2
        elif valid[k]:
            K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R[k])
            x, P = x + K @ (z[k] - H @ x), P - K @ H @ P
        out.append(x[:2].copy() if started else np.full(2, np.nan))
    return np.array(out)


def test_heading_model_against_reference_and_batched():
    g = torch.Generator().manual_seed(11)
    T = 50
    t = torch.cumsum(0.2 + 0.3 * torch.rand(T, generator=g, dtype=D), 0)
    hd = torch.cumsum(0.3 * torch.randn(T, generator=g, dtype=D), 0)
    z = torch.randn(3, T, 2, generator=g, dtype=D).cumsum(1)
    R = torch.eye(2, dtype=D).expand(3, T, 2, 2) * torch.tensor([0.5, 1.0, 2.0], dtype=D)[:, None, None, None]
    valid = torch.rand(3, T, generator=g) > 0.3
    valid[:, :2] = False
    q = torch.tensor([0.01, 0.1, 1.0], dtype=D)
    qp = torch.tensor([0.0, 0.01, 0.1], dtype=D)
    out, _ = kalman_track(t, z, R, valid, q, model="heading", heading=hd, q_pos=qp, v0=0.3)
    for b in range(3):
        ref = _heading_reference(t.numpy(), z[b].numpy(), R[b].numpy(), valid[b].numpy(), float(q[b]),
                                 float(qp[b]), 0.3, hd.numpy())
        assert np.allclose(out[b].numpy(), ref, atol=1e-9, equal_nan=True)
        one, _ = kalman_track(t, z[b:b + 1], R[b:b + 1], valid[b:b + 1], q[b:b + 1], model="heading",
                              heading=hd, q_pos=qp[b:b + 1], v0=0.3)
        assert torch.allclose(one[0], out[b], equal_nan=True)  # batched = per filter
    with pytest.raises(ValueError, match="needs heading"):
        kalman_track(t, z, R, valid, q, model="heading")


def test_layout_loader_and_garbled(tmp_path):
    lay = read_layout(FLAT / "layout.csv")
    assert lay.shape[1] == 2 and len(lay) >= 3 and lay.max() == pytest.approx(9.07)
    lines = (FLAT / "layout.csv").read_text().splitlines()
    lines[3] = "1.93,oops"
    (tmp_path / "layout.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetFormatError, match=r"layout.csv: line 4, column 2 \('y'\)"):
        read_layout(tmp_path / "layout.csv")


def test_cv_folds_and_a_small_fit_end_to_end():
    ds = load_ble_flat(FLAT / "calibration_df.csv")
    seg = ble_segment(ds, 0, "ble_flat", "head", 0.5, 2.0)
    folds = cv_folds([seg], 4)
    held = torch.cat([te.tq for _, te in folds])
    assert torch.equal(held, seg.tq)  # the blocks cover the run, in time order, disjoint
    for tr, te in folds:
        assert all(int(torch.isin(s.tq, te.tq).sum()) == 0 for s in tr)
    two = cv_folds([seg, seg.take(slice(0, 10))], 4)  # several runs: leave one run out
    assert len(two) == 2 and two[1][1].name.endswith("[0:10]")
    # a small grid on a short stretch: every method fitted, evaluated on a later stretch
    cfg = RadioConfig(windows=[2.0], thresholds=[-200.0], wc_k=[3], wc_power=[0.5], robust=[0.0, 1.345],
                      fp_k=[5], q=[1e-3], r_scale=[1.0], q_pos=[0.0], cv_folds=2, grid_step=0.5)
    cal, ev = seg.take(slice(0, 120)), seg.take(slice(300, 360))
    axy = torch.as_tensor(ds.anchors.xy)
    area = ble_area(ds, cfg)
    fit = fit_methods([cal], axy, cfg, area)
    assert fit["track"]["rss-posterior"]["model"] in ("rw", "cv", "heading")
    assert fit["settings"]["multilateration"]["robust"] in (0.0, 1.345)
    res = run_methods([ev], axy, fit, cfg, area)
    for m, r in res.items():
        assert r["err"].shape == (60,) and torch.isfinite(r["err"]).sum() >= 55, m
