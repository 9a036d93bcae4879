"""The issue's reference figures (measured with plain numpy) reproduced by the library on the real
recordings: ble_flat Eq. 7 / weighted centroid over the whole traversal, uwb_labyrinth dead
reckoning and per-epoch multilateration over the whole run."""

from __future__ import annotations

import torch

from ssavlad_torch.datasets import load_ble_flat, load_librsf
from ssavlad_torch.evaluation.kind_radio import uwb_segment
from ssavlad_torch.evaluation.radio_uwb import dead_reckoning_uwb, per_epoch_multilateration
from ssavlad_torch.wsn.rss_centroid import centroid, weighted_centroid
from ssavlad_torch.wsn.rss_window import window_rss
from tests.conftest import shared_data_dir


def test_ble_flat_reference_centroids():
    ds = load_ble_flat(shared_data_dir() / "ble_flat" / "calibration_df.csv")
    r = ds.robots[0]
    b, gt = r.beacons, torch.as_tensor(r.ground_truth.xy)
    axy = torch.as_tensor(ds.anchors.xy)
    # one slot per fix: a window shorter than the 1/3 s slot spacing
    m, _ = window_rss(torch.as_tensor(b.t), torch.as_tensor(b.anchor), torch.as_tensor(b.rssi),
                      torch.as_tensor(r.ground_truth.t), 0.1, len(axy))
    xy, ok = centroid(axy, torch.isfinite(m))
    assert ok.all()
    assert round(float((xy - gt).norm(dim=-1).mean()), 2) == 2.91
    wxy, _ = weighted_centroid(axy, m, torch.isfinite(m), k=3, power=0.5)
    assert round(float((wxy - gt).norm(dim=-1).mean()), 2) == 2.10


def test_uwb_reference_dead_reckoning_and_multilateration():
    ds = load_librsf(shared_data_dir() / "uwb_labyrinth" / "Indoor_UWB_Input.txt")
    seg = uwb_segment(ds, "all", 0.5)
    axy = torch.as_tensor(ds.anchors.xy)
    e = (dead_reckoning_uwb(seg) - seg.gt).norm(dim=-1)[seg.gt_ok]
    assert 1.8 < float(torch.sqrt((e**2).mean())) < 1.95
    xy, _, ok = per_epoch_multilateration(seg, axy, 0.1)
    e = (xy - seg.gt).norm(dim=-1)[ok & seg.gt_ok]
    assert round(float(torch.sqrt((e**2).mean())), 2) == 0.21


def test_uwb_ekf_bank_batched_equals_per_hypothesis():
    from ssavlad_torch.evaluation.radio_uwb import ekf_bank

    ds = load_librsf(shared_data_dir() / "uwb_labyrinth" / "Indoor_UWB_Input.txt")
    seg = uwb_segment(ds, "head", 0.5)
    axy = torch.as_tensor(ds.anchors.xy)
    fit = {"bias": torch.zeros(4, dtype=torch.float64), "sigma": 0.1}
    heads = torch.tensor([-2.0, 0.3, 1.9], dtype=torch.float64)
    xy, ll = ekf_bank(seg, axy, fit, 100.0, heads, 0.4)
    for h in range(3):
        x1, l1 = ekf_bank(seg, axy, fit, 100.0, heads[h:h + 1], 0.4)
        assert torch.allclose(x1[:, 0], xy[:, h], atol=1e-12, equal_nan=True)
        assert torch.allclose(l1[:, 0], ll[:, h], atol=1e-10)
