"""MRCLAM: the loader (real Dataset6 and malformed copies) and the real-data accuracy floors (issue 4)."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from ssavlad_torch.cli import main
from ssavlad_torch.config import load_config
from ssavlad_torch.datasets import DatasetFormatError
from ssavlad_torch.datasets.mrclam import load_mrclam
from ssavlad_torch.evaluation.metrics import error_stats, position_errors
from ssavlad_torch.evaluation.mrclam import MrclamConfig, prepare_mrclam, run_variant

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def dataset6(mrclam_dir: Path):
    return load_mrclam(mrclam_dir)


@pytest.fixture(scope="module")
def setup6(dataset6):
    return prepare_mrclam(dataset6, MrclamConfig())


def test_loader_dataset6(dataset6) -> None:
    assert [r.name for r in dataset6.robots] == [f"Robot{i}" for i in range(1, 6)]
    assert len(dataset6.landmarks) == 15 and dataset6.landmarks.ids.tolist() == list(range(6, 21))
    # Barcodes absent from Barcodes.dat (34, 43, 50) and sightings of robots are dropped and counted.
    assert dataset6.stats["dropped_unknown_barcodes"] == 6
    assert dataset6.stats["dropped_robot_sightings"] > 1000
    kept = sum(len(r.sightings) for r in dataset6.robots)
    raw = 0
    for i in range(1, 6):
        lines = (Path(dataset6.root) / f"Robot{i}_Measurement.dat").read_text().splitlines()
        raw += sum(1 for ln in lines if ln.strip() and not ln.startswith("#"))
    assert (kept + dataset6.stats["dropped_unknown_barcodes"]
            + dataset6.stats["dropped_robot_sightings"]) == raw
    for r in dataset6.robots:
        for track in (r.odometry, r.ground_truth, r.sightings):
            assert bool((np.diff(track.t) >= 0).all())
        assert r.sightings.landmark.min() >= 0 and r.sightings.landmark.max() < 15
        assert bool(np.isnan(r.sightings.rel_theta).all())
    # Robot1's ground truth ends ~128 s before its odometry (PROVENANCE.txt).
    r1 = dataset6.robots[0]
    assert 100 < r1.odometry.t[-1] - r1.ground_truth.t[-1] < 160
    # The first landmark (subject 6): its ground truth from the file; the barcode map is kept.
    np.testing.assert_allclose(dataset6.landmarks.xy[0], [0.58831396, -4.28264845])
    assert dataset6.meta["barcodes"][63] == 6


def _small_copy(src: Path, dst: Path) -> Path:
    """A two-robot copy with truncated logs, to test the loader's error handling fast."""
    dst.mkdir()
    for name in ("Barcodes.dat", "Landmark_Groundtruth.dat"):
        shutil.copy(src / name, dst / name)
    for i in (1, 2):
        for kind in ("Odometry", "Measurement", "Groundtruth"):
            lines = (src / f"Robot{i}_{kind}.dat").read_bytes().split(b"\n")[:300]
            (dst / f"Robot{i}_{kind}.dat").write_bytes(b"\n".join(lines) + b"\n")
    for f in dst.iterdir():
        f.chmod(0o644)
    return dst


def test_loader_errors_name_file_and_line(mrclam_dir: Path, tmp_path: Path) -> None:
    d = _small_copy(mrclam_dir, tmp_path / "small")
    ds = load_mrclam(d)
    assert len(ds.robots) == 2 and ds.stats["resorted_rows"] == 0
    # A malformed row: file and line named (CRLF and '#' headers are fine).
    p = d / "Robot2_Measurement.dat"
    lines = p.read_bytes().split(b"\r\n")
    lines[10] = b"1248444190.1 \t 14 \t abc \t 0.1"
    p.write_bytes(b"\r\n".join(lines))
    with pytest.raises(DatasetFormatError, match=r"Robot2_Measurement\.dat: line 11, column 3: not a number"):
        load_mrclam(d)
    lines[10] = b"1248444190.1 \t 14 \t 2.0"
    p.write_bytes(b"\r\n".join(lines))
    with pytest.raises(DatasetFormatError,
                       match=r"Robot2_Measurement\.dat: line 11: expected 4 columns, got 3"):
        load_mrclam(d)
    lines[10] = b"1248444190.1 \t 14.5 \t 2.0 \t 0.1"
    p.write_bytes(b"\r\n".join(lines))
    with pytest.raises(DatasetFormatError, match=r"Robot2_Measurement\.dat: .*expected an integer"):
        load_mrclam(d)
    (d / "Robot1_Groundtruth.dat").unlink()
    with pytest.raises(DatasetFormatError, match=r"Robot1_Groundtruth\.dat: file not found"):
        load_mrclam(d)
    with pytest.raises(DatasetFormatError, match="not a directory"):
        load_mrclam(tmp_path / "nowhere")


def test_loader_sorts_unsorted_rows_and_counts(mrclam_dir: Path, tmp_path: Path) -> None:
    d = _small_copy(mrclam_dir, tmp_path / "small")
    p = d / "Robot1_Odometry.dat"
    lines = p.read_bytes().split(b"\r\n")
    lines[20], lines[21] = lines[21], lines[20]
    p.write_bytes(b"\r\n".join(lines))
    ds = load_mrclam(d)
    assert ds.stats["resorted_rows"] == 2
    assert bool((np.diff(ds.robots[0].odometry.t) >= 0).all())


def test_printed_config_round_trips_and_errors_name_the_key(tmp_path: Path, capsys) -> None:
    """The defaults exist once (the dataclass); --print-config writes them, and they read back."""
    assert main(["mrclam", "--print-config", "--set", "centroid.window=3"]) == 0
    p = tmp_path / "m.yaml"
    p.write_text(capsys.readouterr().out)
    back = load_config(MrclamConfig, p)
    assert back == dataclasses.replace(MrclamConfig(),
                                       centroid=dataclasses.replace(MrclamConfig().centroid, window=3.0))
    with pytest.raises(ValueError, match="motion.k_z: unknown key"):
        load_config(MrclamConfig, data={"motion": {"k_z": 1.0}})
    with pytest.raises(ValueError, match="centroid.weighting: expected one of"):
        load_config(MrclamConfig, data={"centroid": {"weighting": "loud"}})


def _rmse(setup, variant: str) -> tuple[float, float]:
    xy, truth, valid, res, _ = run_variant(setup, variant)
    err, ok = position_errors(xy, truth, valid)
    return float(error_stats(err, ok, dim=None, ddof=1)["rmse"]), float(ok.double().mean())


def test_real_data_ekf_range_bearing_all_robots_one_batched_call(setup6) -> None:
    """Issue 4 floor: EKF with range-bearing landmark updates, all 5 robots of Dataset6 in one
    batched filter call, RMSE vs Vicon below dead reckoning and <= 0.22 m."""
    assert setup6.grid.batch_size == 5
    dr, _ = _rmse(setup6, "dead_reckoning")
    ekf, frac = _rmse(setup6, "ekf_range_bearing")
    assert frac > 0.9
    assert ekf < dr
    assert ekf <= 0.22, ekf
    assert dr > 2.0  # the odometry alone is poor (about 2.85 m)


def test_range_bearing_update_setting_reaches_the_stream(setup6) -> None:
    """``range_bearing.update`` (ekf.robust) is the landmark stream's update; the default is Eq. 13."""
    from ssavlad_torch.ekf import UpdateMethod
    from ssavlad_torch.evaluation.mrclam import _range_bearing_stream

    assert _range_bearing_stream(setup6).update is None
    cfg = load_config(MrclamConfig, overrides=["range_bearing.update=iekf-huber", "range_bearing.huber_k=2"])
    stream = _range_bearing_stream(dataclasses.replace(setup6, cfg=cfg))
    assert stream.update == UpdateMethod("iekf-huber", 2.0, 3)


def test_real_data_ekf_centroid(setup6) -> None:
    """Issue 4 floor: EKF with the landmark-centroid fix alone (landmarks as anchors) <= 2.0 m."""
    cen, _ = _rmse(setup6, "centroid")
    ekf_c, _ = _rmse(setup6, "ekf_centroid")
    assert ekf_c <= 2.0, ekf_c
    assert ekf_c < cen
    gated, _ = _rmse(setup6, "centroid_range_gated")
    assert gated < cen  # radio-like range gating: nearer anchors, a better centroid


def test_cli_writes_json(mrclam_dir: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "r.json"
    assert main(["mrclam", str(mrclam_dir), "--out", str(out), "--variants", "dead_reckoning,centroid"]) == 0
    res = json.loads(out.read_text())
    assert set(res["variants"]) == {"dead_reckoning", "centroid"}
    st = res["variants"]["centroid"]
    assert set(st["overall"]) == {"rmse", "mean", "median", "std", "p95", "max", "n"}
    assert (set(st["per_robot"]) == {f"Robot{i}" for i in range(1, 6)}
            and set(st["coverage"]) == set(st["per_robot"]))
    assert "dead_reckoning" in capsys.readouterr().out
    assert main(["mrclam", str(mrclam_dir), "--out", str(out), "--variants", "bogus"]) == 2
    assert "--variants: unknown ['bogus']" in capsys.readouterr().err


def test_metrics_against_numpy() -> None:
    gen = torch.Generator().manual_seed(0)
    est = torch.randn(3, 50, 2, generator=gen, dtype=torch.float64)
    tru = torch.randn(3, 50, 2, generator=gen, dtype=torch.float64)
    valid = torch.rand(3, 50, generator=gen) > 0.3
    tru[0, 3] = float("nan")
    err, ok = position_errors(est, tru, valid)
    assert not bool(ok[0, 3])
    per = error_stats(err, ok, dim=-1, ddof=1)
    for b in range(3):
        e = np.linalg.norm((est[b] - tru[b]).numpy(), axis=1)[ok[b].numpy()]
        np.testing.assert_allclose(
            [per["rmse"][b], per["mean"][b], per["median"][b], per["std"][b], per["p95"][b], per["max"][b]],
            [np.sqrt(np.mean(e**2)), e.mean(), np.median(e), e.std(ddof=1), np.quantile(e, 0.95), e.max()])
        assert int(per["n"][b]) == len(e)
    pooled = error_stats(err, ok, dim=None, ddof=1)
    e = err[ok].numpy()
    np.testing.assert_allclose(float(pooled["rmse"]), np.sqrt(np.mean(e**2)))
    empty = error_stats(torch.zeros(2, 4), torch.zeros(2, 4, dtype=torch.bool), ddof=1)
    assert bool(torch.isnan(empty["rmse"]).all()) and empty["n"].tolist() == [0, 0]
