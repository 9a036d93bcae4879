"""WSN: path loss and reception, connectivity (threshold + window), centroid (Eq. 7) and weights."""

from __future__ import annotations

import math

import pytest
import torch

from ssavlad_torch.wsn import (
    CentroidLocalizer,
    PathLoss,
    events_from_rssi,
    fix_covariance,
    simulate_beacons,
)

ANCHORS = torch.tensor([[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [0.0, 3.0]], dtype=torch.float64)


def test_path_loss_formula_and_reception_falls_with_distance() -> None:
    pl = PathLoss(p0_dbm=-40.0, exponent=2.5, shadowing_db=3.0, sensitivity_dbm=-70.0, packet_loss=0.1)
    d = torch.tensor([0.5, 1.0, 2.0, 10.0, 100.0], dtype=torch.float64)
    torch.testing.assert_close(pl.mean_rssi(d), -40.0 - 25.0 * torch.log10(d.clamp_min(1.0)))
    p = pl.reception_probability(torch.linspace(1, 30, 60, dtype=torch.float64))
    assert bool((p[1:] <= p[:-1]).all())
    far = pl.reception_probability(torch.linspace(8, 30, 40, dtype=torch.float64))
    assert bool((far[1:] < far[:-1]).all()) and float(far[-1]) < 0.02
    # Hand value: at the connection range the margin is 0 -> half of the non-lost beacons arrive.
    r = pl.connection_range()
    assert abs(r - 10 ** (30 / 25)) < 1e-9
    assert abs(float(pl.reception_probability(torch.tensor(r))) - 0.9 * 0.5) < 1e-6
    margin = -40.0 - 25.0 * math.log10(12.0) + 70.0
    want = 0.9 * 0.5 * (1 + math.erf(margin / 3.0 / math.sqrt(2)))
    assert abs(float(pl.reception_probability(torch.tensor(12.0, dtype=torch.float64))) - want) < 1e-12
    # Defaults: a connection range of a few metres.
    assert 5.0 <= PathLoss().connection_range() <= 8.0


def test_simulated_reception_matches_probability_and_is_seeded() -> None:
    pl = PathLoss()
    anchors = torch.tensor([[0.0, 0.0]], dtype=torch.float64)
    dists = torch.tensor([2.0, 5.0, 7.0, 9.0, 12.0], dtype=torch.float64)
    T = 20000
    robot = torch.stack([dists[:, None].expand(5, T), torch.zeros(5, T, dtype=torch.float64)], -1)
    rssi = simulate_beacons(anchors, robot, pl, generator=torch.Generator().manual_seed(0))
    assert rssi.shape == (5, T, 1)
    rate = (~torch.isnan(rssi[..., 0])).double().mean(1)
    torch.testing.assert_close(rate, pl.reception_probability(dists), rtol=0, atol=0.015)
    got = rssi[~torch.isnan(rssi)]
    assert float(got.min()) >= pl.sensitivity_dbm
    again = simulate_beacons(anchors, robot, pl, generator=torch.Generator().manual_seed(0))
    assert torch.equal(torch.isnan(rssi), torch.isnan(again))
    # Wall attenuation lowers reception.
    walls = torch.full((5, T, 1), 10.0, dtype=torch.float64)
    rssi_w = simulate_beacons(anchors, robot, pl, generator=torch.Generator().manual_seed(0),
                              extra_loss_db=walls)
    rate_w = (~torch.isnan(rssi_w[..., 0])).double().mean(1)
    torch.testing.assert_close(rate_w, pl.reception_probability(dists, 10.0), rtol=0, atol=0.015)


def test_centroid_equals_hand_computation() -> None:
    # Robot 0: anchors 0, 1, 2 heard; robot 1: anchors 1, 2 heard (plus padding).
    times = torch.tensor([[0.1, 0.2, 0.3, 0.4], [0.1, 0.2, float("nan"), 0.0]], dtype=torch.float64)
    anchor = torch.tensor([[0, 1, 2, 2], [1, 2, 0, 3]])
    valid = torch.tensor([[True, True, True, True], [True, True, True, False]])
    loc = CentroidLocalizer(ANCHORS, window=1.0, threshold=1, min_anchors=2)
    fix = loc.localize(times, anchor, torch.tensor([[0.5], [0.5]], dtype=torch.float64), valid=valid)
    torch.testing.assert_close(fix.xy[0, 0], torch.tensor([8.0 / 3.0, 1.0], dtype=torch.float64))
    torch.testing.assert_close(fix.xy[1, 0], torch.tensor([4.0, 1.5], dtype=torch.float64))
    assert fix.connected[0, 0].tolist() == [True, True, True, False]
    assert fix.connected[1, 0].tolist() == [False, True, True, False]
    # Count weighting: anchor 2 was heard twice by robot 0.
    loc_c = CentroidLocalizer(ANCHORS, window=1.0, threshold=1, min_anchors=2, weighting="count")
    fix_c = loc_c.localize(times, anchor, torch.tensor([[0.5], [0.5]], dtype=torch.float64), valid=valid)
    torch.testing.assert_close(fix_c.xy[0, 0],
                               torch.tensor([(0 + 4 + 8) / 4.0, 6.0 / 4.0], dtype=torch.float64))


def test_rssi_weighting() -> None:
    times = torch.tensor([[0.0, 0.0, 0.1]], dtype=torch.float64)
    anchor = torch.tensor([[0, 1, 1]])
    rssi = torch.tensor([[-50.0, -80.0, -60.0]], dtype=torch.float64)
    loc = CentroidLocalizer(ANCHORS, window=1.0, threshold=1, min_anchors=1, weighting="rssi",
                            rssi_scale_db=30.0)
    fix = loc.localize(times, anchor, torch.tensor([[0.5]], dtype=torch.float64), rssi=rssi)
    w0, w1 = 10 ** (-50 / 30), 10 ** (-70 / 30)  # anchor 1: mean of -80 and -60 dBm
    torch.testing.assert_close(fix.xy[0, 0], torch.tensor([4.0 * w1 / (w0 + w1), 0.0], dtype=torch.float64))


def test_connectivity_follows_threshold_and_window() -> None:
    # Anchor 0 beacons at 0.0, 0.5, 1.0, 1.5; anchor 1 once at 0.2.
    times = torch.tensor([[0.0, 0.5, 1.0, 1.5, 0.2]], dtype=torch.float64)
    anchor = torch.tensor([[0, 0, 0, 0, 1]])
    q = torch.tensor([[0.0, 0.4, 0.6, 1.05, 1.2, 1.6, 2.0, 2.6, 3.0]], dtype=torch.float64)
    loc = CentroidLocalizer(ANCHORS, window=1.0, threshold=2, min_anchors=1)
    fix = loc.localize(times, anchor, q)
    # Window (q - 1, q]: counts for anchor 0 are 1, 1, 2, 3, 2, 2, 1 (1.5 only), 0, 0.
    assert fix.connected[0, :, 0].tolist() == [False, False, True, True, True, True, False, False, False]
    assert not bool(fix.connected[0, :, 1].any())  # one beacon < threshold
    assert fix.valid[0].tolist() == fix.connected[0, :, 0].tolist()
    assert bool(torch.isnan(fix.xy[0, ~fix.valid[0]]).all())
    # Brute-force reference over random events.
    gen = torch.Generator().manual_seed(3)
    R, E, T = 3, 60, 25
    times = 10 * torch.rand(R, E, generator=gen, dtype=torch.float64)
    anchor = torch.randint(0, 4, (R, E), generator=gen)
    valid = torch.rand(R, E, generator=gen) > 0.2
    q = 10 * torch.rand(R, T, generator=gen, dtype=torch.float64)
    fix = CentroidLocalizer(ANCHORS, window=2.0, threshold=3, min_anchors=2).localize(times, anchor, q,
                                                                                      valid=valid)
    inwin = ((times[:, None, :] > q[:, :, None] - 2.0) & (times[:, None, :] <= q[:, :, None])
             & valid[:, None, :])
    counts = (inwin[..., None] & (anchor[:, None, :, None] == torch.arange(4))).sum(2)
    conn = counts >= 3
    assert torch.equal(fix.connected, conn)
    ok = conn.sum(-1) >= 2
    assert torch.equal(fix.valid, ok)
    want = (conn.double() @ ANCHORS) / conn.sum(-1, keepdim=True).clamp_min(1)
    torch.testing.assert_close(fix.xy[ok], want[ok])


def test_range_gate_for_sighting_logs() -> None:
    times = torch.tensor([[0.0, 0.1, 0.2]], dtype=torch.float64)
    anchor = torch.tensor([[0, 1, 2]])
    ranges = torch.tensor([[1.0, 6.0, 2.5]], dtype=torch.float64)
    loc = CentroidLocalizer(ANCHORS, window=1.0, threshold=1, min_anchors=1, max_range=3.0)
    fix = loc.localize(times, anchor, torch.tensor([[0.5]], dtype=torch.float64), ranges=ranges)
    assert fix.connected[0, 0].tolist() == [True, False, True, False]
    with pytest.raises(ValueError, match="ranges"):
        loc.localize(times, anchor, torch.tensor([[0.5]], dtype=torch.float64))


def test_simulation_to_fixes_end_to_end_and_covariance() -> None:
    gen = torch.Generator().manual_seed(4)
    grid = torch.stack(torch.meshgrid(torch.arange(0, 13.0, 4.0), torch.arange(0, 9.0, 4.0), indexing="ij"),
                       -1)
    anchors = grid.reshape(-1, 2).double()
    R, T = 4, 400
    t = torch.arange(T, dtype=torch.float64) * 0.25  # 4 Hz beacons
    robot = torch.stack([6 + 4 * torch.cos(0.05 * t), 4 + 3 * torch.sin(0.05 * t)], -1).expand(R, T, 2)
    rssi = simulate_beacons(anchors, robot, PathLoss(), generator=gen)
    times, anchor, rs, valid = events_from_rssi(t.expand(R, T), rssi)
    assert times.shape == (R, T * anchors.shape[0])
    loc = CentroidLocalizer(anchors, window=2.0, threshold=2, min_anchors=1)
    fix = loc.localize(times, anchor, t.expand(R, T), valid=valid)
    ok = fix.valid[:, 8:]
    assert float(ok.double().mean()) > 0.95
    err = (fix.xy[:, 8:] - robot[:, 8:]).norm(dim=-1)[ok]
    assert float(err.mean()) < 3.0
    cov, bias, n = fix_covariance(fix.xy, robot, fix.valid)
    assert n == int(fix.valid.sum()) and cov.shape == (2, 2)
    assert bool((torch.linalg.eigvalsh(cov) > 0).all())
    e = (fix.xy - robot)[fix.valid]
    torch.testing.assert_close(cov, torch.cov(e.T))
    torch.testing.assert_close(bias, e.mean(0))


def test_bad_inputs() -> None:
    with pytest.raises(ValueError, match="weighting"):
        CentroidLocalizer(ANCHORS, weighting="median")
    with pytest.raises(ValueError, match="packet_loss"):
        PathLoss(packet_loss=1.0)
    loc = CentroidLocalizer(ANCHORS, window=1.0, threshold=1)
    with pytest.raises(ValueError, match="anchor"):
        loc.localize(torch.zeros(1, 2), torch.tensor([[0, 9]]), torch.zeros(1, 1))
    with pytest.raises(ValueError, match="rssi"):
        CentroidLocalizer(ANCHORS, weighting="rssi").localize(torch.zeros(1, 2),
                                                              torch.zeros(1, 2, dtype=torch.long),
                                                              torch.zeros(1, 1))


def test_correlation_time_of_an_ar1_sequence() -> None:
    from ssavlad_torch.wsn import correlation_time

    g = torch.Generator().manual_seed(0)
    for rho in (0.0, 0.5, 0.8):
        n = 40000
        w = torch.randn(n, 2, generator=g, dtype=torch.float64)
        e = torch.zeros(n, 2, dtype=torch.float64)
        for i in range(1, n):  # AR(1): tau = (1 + rho) / (1 - rho)
            e[i] = rho * e[i - 1] + w[i]
        expect = (1 + rho) / (1 - rho)
        assert correlation_time(e, cutoff=0.01, max_lag=200) == pytest.approx(expect, rel=0.1, abs=0.05)
