"""The ``kind: radio`` sweep: the UWB config end to end on the real recording, the split rule, and
config errors."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from ssavlad_torch.config import ConfigError
from ssavlad_torch.datasets import load_ble_flat
from ssavlad_torch.evaluation.kind_radio import ble_segment
from ssavlad_torch.evaluation.sweep import run_sweep
from ssavlad_torch.evaluation.sweep_config import load_sweep_config, sweep_config_from_dict
from tests.conftest import REPO, shared_data_dir


def _rows(path: Path) -> dict[tuple[str, str], float]:
    with open(path) as f:
        return {(r["method"], r["metric"]): float(r["value"]) for r in csv.DictReader(f)}


def test_uwb_config_end_to_end(tmp_path):
    cfg = load_sweep_config(REPO / "configs" / "uwb_labyrinth.yaml")
    run_sweep(cfg, tmp_path, progress=False)
    rows = _rows(tmp_path / "results.csv")
    for m in ("dead-reckoning", "multilateration", "EKF-range"):
        for k in ("pos_mean", "pos_rmse", "pos_median", "pos_p95"):
            assert np.isfinite(rows[(m, k)])
    # the floor: the EKF beats per-epoch multilateration on the evaluation half, <= 0.2 m
    assert rows[("EKF-range", "pos_rmse")] < rows[("multilateration", "pos_rmse")]
    assert rows[("EKF-range", "pos_rmse")] <= 0.2
    assert rows[("dead-reckoning", "pos_rmse")] > 1.0
    assert (tmp_path / "cdf_uwb_labyrinth.png").is_file()
    assert (tmp_path / "trajectory_uwb_labyrinth.png").is_file()


def test_split_in_time_is_disjoint():
    ds = load_ble_flat(shared_data_dir() / "ble_flat" / "calibration_df.csv")
    head = ble_segment(ds, 0, "ble_flat", "head", 0.5, 2.0)
    tail = ble_segment(ds, 0, "ble_flat", "tail", 0.5, 2.0)
    assert len(head.tq) + len(tail.tq) == 4104 and len(head.tq) == 2052
    assert head.tq.max() < tail.tq.min() and head.t.max() < tail.t.min()
    assert head.t.max() <= head.tq.max() and tail.t.min() > head.tq.max()


def test_radio_entry_errors(tmp_path):
    base = {"name": "x", "seeds": [0]}
    with pytest.raises(ConfigError, match="kind 'radio' needs 'format', 'calibrate' and 'evaluate'"):
        sweep_config_from_dict({**base, "datasets": [{"name": "r", "kind": "radio", "format": "librsf",
                                                      "calibrate": ["a.txt"]}]})
    with pytest.raises(ConfigError, match=r"datasets.0.format"):
        sweep_config_from_dict({**base, "datasets": [{"name": "r", "kind": "radio", "format": "wifi",
                                                      "calibrate": ["a"], "evaluate": ["b"]}]})
    cfg = sweep_config_from_dict({**base, "datasets": [{"name": "r", "kind": "radio", "format": "librsf",
                                                        "calibrate": ["nope.txt"], "evaluate": ["b"]}]},
                                 base_dir=tmp_path)
    with pytest.raises(ConfigError, match=r"datasets.0.calibrate.0 \(r\): no such file"):
        run_sweep(cfg, tmp_path / "out", progress=False)


def test_evaluate_override_same_file_written_differently(tmp_path):
    # the same file named by another path still splits in time (head calibrates, tail evaluates)
    f = (shared_data_dir() / "uwb_labyrinth" / "Indoor_UWB_Input.txt").resolve()
    other = f.parent / ".." / "uwb_labyrinth" / f.name
    cfg = load_sweep_config(REPO / "configs" / "uwb_labyrinth.yaml",
                            overrides=[f"datasets.0.evaluate=[{other}]"])
    run_sweep(cfg, tmp_path, progress=False)
    rows = _rows(tmp_path / "results.csv")
    assert rows[("EKF-range", "pos_n")] < 120  # the tail only (233 epochs in all)
