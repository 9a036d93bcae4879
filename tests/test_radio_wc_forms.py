"""The weighted centroid's weight forms (``power`` / ``offset`` / ``range``) against plain per-fix
loops, the per-anchor offset path loss against numpy's least squares with one dummy per anchor, bad
input, and the blocked CV choosing the ``offset`` form where the anchors' gains differ."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ssavlad_torch.evaluation.radio_ble import RadioConfig, Segment, train, weighted_centroid_fix
from ssavlad_torch.evaluation.radio_fit import cv_folds, select_setting
from ssavlad_torch.wsn.pathloss_fit import fit_path_loss
from ssavlad_torch.wsn.rss_centroid import range_weighted_centroid

D = torch.float64
AXY = torch.tensor([[0.5, 0.5], [9.5, 0.5], [9.5, 7.5], [0.5, 7.5], [5.0, 0.2], [5.0, 7.8]], dtype=D)


def _loop_centroid(axy: torch.Tensor, key: list[float], w: list[float], k: int) -> torch.Tensor | None:
    """The plain reference: the ``k`` anchors of largest finite key, weighted mean with weights w."""
    heard = sorted((a for a in range(len(key)) if math.isfinite(key[a])), key=lambda a: -key[a])[:k]
    if not heard:
        return None
    ww = [w[a] for a in heard]
    return sum(wi * axy[a] for wi, a in zip(ww, heard)) / sum(ww)


def test_range_weighted_centroid_against_loop_batched_and_bad_input():
    g = torch.Generator().manual_seed(5)
    rng = 0.3 + 8 * torch.rand(30, 6, generator=g, dtype=D)
    rng[torch.rand(30, 6, generator=g) < 0.3] = math.nan
    rng[4] = math.nan  # nothing heard: no fix
    for k, p in [(1, 1.0), (3, 2.0), (4, 0.5), (8, 3.0)]:
        xy, ok = range_weighted_centroid(AXY, rng, k=k, power=p)
        for q in range(30):
            r = rng[q].tolist()
            ref = _loop_centroid(AXY, [-v for v in r], [v**-p if math.isfinite(v) else 0.0 for v in r], k)
            if ref is None:
                assert not ok[q] and torch.isnan(xy[q]).all()
            else:
                assert ok[q] and torch.allclose(xy[q], ref, atol=1e-12)
            x1, o1 = range_weighted_centroid(AXY, rng[q:q + 1], k=k, power=p)  # one fix alone
            assert torch.equal(o1[0], ok[q]) and torch.allclose(x1[0], xy[q], atol=1e-12, equal_nan=True)
    bad = rng.clone()
    bad[7, 2] = 0.0
    with pytest.raises(ValueError, match="fix 7, anchor 2 has a non-positive range"):
        range_weighted_centroid(AXY, bad, k=3, power=1.0)
    nan_anchor = AXY.clone()
    nan_anchor[3, 0] = math.nan
    with pytest.raises(ValueError, match="anchor 3 has a non-finite position"):
        range_weighted_centroid(nan_anchor, rng, k=3, power=1.0)


def _simulate(gain_db: list[float], seconds: float = 400.0, seed: int = 0) -> Segment:
    """A robot on a smooth random path through the anchors' box; every anchor beacons at 3 Hz with
    ``rss = -40 + gain - 25 log10(d) + N(0, 2^2)`` (d the slant range, h = 2 m); fixes at 2 Hz."""
    g = torch.Generator().manual_seed(seed)
    tq = torch.arange(1.0, seconds, 0.5, dtype=D)
    ph = 2 * math.pi * torch.rand(4, generator=g, dtype=D)
    gt = torch.stack([5 + 4 * torch.sin(tq / 23 + ph[0]) * torch.cos(tq / 61 + ph[1]),
                      4 + 3 * torch.sin(tq / 17 + ph[2]) * torch.cos(tq / 47 + ph[3])], -1)
    tb = torch.arange(0.0, seconds, 1 / 3, dtype=D)
    t = tb.repeat_interleave(6)
    anchor = torch.arange(6).repeat(len(tb))
    pos = torch.stack([torch.as_tensor(np.interp(t.numpy(), tq.numpy(), gt[:, i].numpy())) for i in (0, 1)],
                      -1)
    d = torch.sqrt(((pos - AXY[anchor]) ** 2).sum(-1) + 4.0)
    noise = 2 * torch.randn(len(t), generator=g, dtype=D)
    rssi = -40 + torch.tensor(gain_db, dtype=D)[anchor] - 25 * torch.log10(d) + noise
    return Segment("sim", t, anchor, rssi, tq, gt, torch.ones(len(tq), dtype=torch.bool))


def test_offset_path_loss_against_dummy_least_squares():
    seg = _simulate([-8.0, 0.0, 8.0, 3.0, -5.0, 1.0], seconds=200.0)
    rss = seg.rss(2.0, 6)
    i = torch.nonzero(torch.isfinite(rss), as_tuple=True)
    d, r, a = (seg.gt[:, None] - AXY[None]).norm(dim=-1)[i], rss[i], i[1]
    fit = fit_path_loss(d, r, a, 6, per_anchor="offset", heights=[2.0])
    x = -10 * np.log10(np.sqrt(d.numpy() ** 2 + 4.0))
    X = np.concatenate([np.eye(6)[a.numpy()], x[:, None]], 1)  # one dummy per anchor + the slope
    sol, *_ = np.linalg.lstsq(X, r.numpy(), rcond=None)
    assert np.allclose(fit.p0.numpy(), sol[:6], atol=1e-8) and np.allclose(fit.n.numpy(), sol[6], atol=1e-10)
    assert fit.per_anchor == "offset" and fit.height == 2.0
    # the window mean of the simulated beacons: the gains come back to within 1 dB, the slope near 2.5
    gain = np.array([-8.0, 0.0, 8.0, 3.0, -5.0, 1.0])
    assert np.allclose(fit.p0.numpy() - fit.p0.numpy().mean(), gain - gain.mean(), atol=1.0)
    assert abs(float(fit.n[0]) - 2.5) < 0.2
    few = fit_path_loss(d, r, a, 6, per_anchor="offset", heights=[2.0], min_samples=10**6)
    glob = fit_path_loss(d, r, a, 6, per_anchor=False, heights=[2.0])
    assert torch.allclose(few.p0, glob.p0)  # too few samples everywhere: the global intercept
    rising = -60.0 + 0.01 * d  # RSS growing with distance: a slope <= 0, the global fit is kept
    up = fit_path_loss(d, rising, a, 6, per_anchor="offset", heights=[2.0])
    assert torch.equal(up.n, fit_path_loss(d, rising, a, 6, per_anchor=False, heights=[2.0]).n)


def test_weight_forms_against_loop_and_bad_input():
    seg = _simulate([-6.0, 0.0, 6.0, 2.0, -4.0, 0.0], seconds=60.0)
    cfg = RadioConfig(heights=[2.0])
    rss = seg.rss(2.0, 6)
    for form in ("power", "offset", "range"):
        st = {"form": form, "window": 2.0, "k": 3, "power": 0.5 if form != "range" else 2.0}
        tr = train("weighted-centroid", st, [seg], AXY, cfg)
        xy, ok = weighted_centroid_fix(st, tr, seg, AXY)
        assert ok.all()
        for q in range(0, len(seg.tq), 7):
            r = rss[q].tolist()
            if form == "range":
                dist = [max(10 ** ((float(tr.p0[a]) - r[a]) / (10 * float(tr.n[a]))), 0.1) for a in range(6)]
                ref = _loop_centroid(AXY, [-v for v in dist], [v**-2.0 for v in dist], 3)
            else:
                rn = [r[a] - (float(tr.p0[a]) if form == "offset" else 0.0) for a in range(6)]
                ref = _loop_centroid(AXY, rn, [(10 ** (v / 10)) ** 0.5 for v in rn], 3)
            assert torch.allclose(xy[q], ref, atol=1e-10), (form, q)
    with pytest.raises(ValueError, match="form: expected power, offset or range"):
        weighted_centroid_fix({"form": "mean", "window": 2.0, "k": 3, "power": 1.0}, None, seg, AXY)
    nan_rss = Segment("bad", seg.t, seg.anchor, seg.rssi.clone(), seg.tq, seg.gt, seg.gt_ok)
    nan_rss.rssi[11] = math.nan
    with pytest.raises(ValueError, match="beacon 11 has a non-finite RSS"):
        train("weighted-centroid", {"form": "offset", "window": 2.0}, [nan_rss], AXY, cfg)
    unknown = Segment("bad", seg.t, seg.anchor.clone(), seg.rssi, seg.tq, seg.gt, seg.gt_ok)
    unknown.anchor[5] = 9
    with pytest.raises(ValueError, match="beacon 5 names anchor 9"):
        weighted_centroid_fix({"form": "power", "window": 2.0, "k": 3, "power": 0.5}, None, unknown, AXY)


def test_blocked_cv_picks_offset_where_gains_differ():
    folds = cv_folds([_simulate([-9.0, 0.0, 9.0, 6.0, -9.0, 3.0], seconds=400.0, seed=1)], 4)
    grid = {"windows": [2.0], "wc_k": [3, 6], "wc_power": [0.5, 1.0, 2.0], "heights": [2.0]}
    st, sc, _ = select_setting("weighted-centroid", folds, AXY, None, RadioConfig(**grid), None)
    assert st["form"] == "offset"
    only_power = RadioConfig(**grid, wc_forms=["power"])
    _, sc_power, _ = select_setting("weighted-centroid", folds, AXY, None, only_power, None)
    assert sc < sc_power - 0.5  # measured 0.62 m against 2.21 m: the gains mislead P_mW^p


def test_hull_distance_against_brute_force():
    from scipy.spatial import ConvexHull, Delaunay

    from eval.ble_flat_wc import hull_distance

    rng = np.random.default_rng(4)
    v = rng.uniform(0, 8, (7, 2))
    p = rng.uniform(-3, 11, (100, 2))
    d = hull_distance(p, v)
    inside = Delaunay(v).find_simplex(p) >= 0
    hv = v[ConvexHull(v).vertices]
    s = np.linspace(0, 1, 2001)[:, None]
    edge = np.concatenate([a + s * (b - a) for a, b in zip(hv, np.roll(hv, -1, 0))])  # the boundary, densely
    brute = np.linalg.norm(p[:, None] - edge[None], axis=-1).min(-1)
    assert np.array_equal(d == 0, inside)
    assert np.allclose(d[~inside], brute[~inside], atol=5e-3)


def test_unknown_weight_form_in_a_config_names_the_key():
    from ssavlad_torch.config import ConfigError, from_dict
    from ssavlad_torch.evaluation.kind_radio import RadioSpec

    assert from_dict(RadioSpec, {"ble": {"wc_forms": ["range"]}}).ble.wc_forms == ["range"]
    with pytest.raises(ConfigError, match=r"ble\.wc_forms\.1: expected one of \['power', 'offset'"):
        from_dict(RadioSpec, {"ble": {"wc_forms": ["power", "powr"]}})
