"""The radio loaders (BLE flat, BLE tracks, libRSF) on the real shared files, plus garbled lines."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from ssavlad_torch.datasets import DatasetFormatError, load_ble_flat, load_ble_tracks, load_librsf
from tests.conftest import shared_data_dir

FLAT = shared_data_dir() / "ble_flat"
TRACKS = shared_data_dir() / "ble_tracks"
UWB = shared_data_dir() / "uwb_labyrinth"


def _copy_with(src: Path, dst: Path, line: int, new: str) -> Path:
    lines = src.read_text().splitlines()
    lines[line - 1] = new
    dst.write_text("\n".join(lines) + "\n")
    return dst


def test_ble_flat_real_file_columns_by_name():
    ds = load_ble_flat(FLAT / "calibration_df.csv")
    r = ds.robots[0]
    assert len(r.ground_truth) == 4104 and len(ds.anchors) == 6
    # first data row: x 4.2226..., heading 4.1961..., y 3.6435... (order x, heading, y)
    assert r.ground_truth.x[0] == pytest.approx(4.22260261974962)
    assert r.ground_truth.y[0] == pytest.approx(3.6435246624067106)
    assert r.ground_truth.theta[0] == pytest.approx(4.1961192396396045 - 2 * np.pi)
    assert r.ground_truth.t[0] == pytest.approx(1.627997452227e9)
    assert len(r.beacons) + ds.stats["empty_rssi_cells"] == 4104 * 6
    first = r.beacons.t == r.ground_truth.t[0]
    assert np.allclose(r.beacons.rssi[first], [-54.0, -56.49533053638751, -54.0, -49.554895325546866,
                                               -64.0, -64.37137961520602])


def test_ble_flat_garbled(tmp_path):
    shutil.copy(FLAT / "anchors.csv", tmp_path / "anchors.csv")
    _copy_with(FLAT / "calibration_df.csv", tmp_path / "run.csv", 5, "3,1.6e18,4.2,abc,3.6,-52,,,,,")
    with pytest.raises(DatasetFormatError, match=r"run.csv: line 5, column 4 \('heading'\)"):
        load_ble_flat(tmp_path / "run.csv")
    _copy_with(FLAT / "calibration_df.csv", tmp_path / "run.csv", 3, "1,1.6e18,4.2,1.0,3.6,-52,inf,,,,")
    with pytest.raises(DatasetFormatError, match=r"line 3, column 7 \('rssi_2'\): expected a finite"):
        load_ble_flat(tmp_path / "run.csv")
    _copy_with(FLAT / "anchors.csv", tmp_path / "anchors.csv", 3, "2,nan,6.75,2.62")
    with pytest.raises(DatasetFormatError, match=r"anchors.csv: line 3, column 2 \('x'\): anchor position"):
        load_ble_flat(FLAT / "calibration_df.csv", tmp_path / "anchors.csv")
    _copy_with(FLAT / "anchors.csv", tmp_path / "anchors.csv", 7, "7,8.66,6.59,2.0")  # drops anchor 6
    with pytest.raises(DatasetFormatError, match=r"column 11 \('rssi_6'\): anchor id 6 is not in the"):
        load_ble_flat(FLAT / "calibration_df.csv", tmp_path / "anchors.csv")


def test_ble_tracks_real_files():
    files = sorted((TRACKS / "trk").glob("*.mbd"))
    assert len(files) == 5
    ds = load_ble_tracks(files)
    assert len(ds.anchors) == 12 and [len(r.beacons) for r in ds.robots][1] == 1365
    assert ds.anchors.xy[0].tolist() == [7.00, 7.09]
    r = ds.robot("straight_01")
    assert r.beacons.rssi[0] == -87 and r.ground_truth.x[0] == 18.031
    assert ds.stats["other_beacon_packets"] >= 1  # straight_05's +42 dBm packet
    assert all(np.all(np.diff(r.beacons.t) >= 0) for r in ds.robots)


def test_ble_tracks_garbled(tmp_path):
    (tmp_path / "cnf").mkdir()
    (tmp_path / "trk").mkdir()
    shutil.copy(TRACKS / "cnf" / "tetam.dev", tmp_path / "cnf" / "tetam.dev")
    src = TRACKS / "trk" / "straight_01_all_sensors.mbd"
    line2 = src.read_text().splitlines()[1].split(",")
    bad = _copy_with(src, tmp_path / "trk" / "a.mbd", 2, ",".join([line2[0], "deadbeef0000"] + line2[2:]))
    with pytest.raises(DatasetFormatError, match=r"a.mbd: line 2, column 2 \('receiver'\): receiver "):
        load_ble_tracks([bad])
    bad = _copy_with(src, bad, 2, ",".join(line2[:3] + ["nan"] + line2[4:]))
    with pytest.raises(DatasetFormatError, match=r"line 2, column 4 \('rssi'\): expected a finite"):
        load_ble_tracks([bad])
    dev = tmp_path / "cnf" / "tetam.dev"
    dev.write_text(dev.read_text().replace("[7.00, 7.09, 1.22]", "[7.00, NaN, 1.22]"))
    with pytest.raises(DatasetFormatError, match=r"tetam.dev: line 1.*position is not finite"):
        load_ble_tracks([src], dev)


def test_librsf_real_file():
    ds = load_librsf(UWB / "Indoor_UWB_Input.txt")
    r = ds.robots[0]
    assert len(r.odometry) == 233 and len(r.sightings) == 233 and len(r.ground_truth) == 233
    assert ds.meta["wheel_base"] == 0.0785
    assert ds.anchors.ids.tolist() == [105, 107, 108, 109]
    assert ds.anchors.xy[2].tolist() == [2.385, 2.36]
    assert r.sightings.range[0] == pytest.approx(2.95522014829822) and r.sightings.landmark[0] == 0


def test_librsf_garbled(tmp_path):
    src = UWB / "Indoor_UWB_Input.txt"
    shutil.copy(UWB / "Indoor_UWB_GT.txt", tmp_path / "X_GT.txt")
    bad = _copy_with(src, tmp_path / "X_Input.txt", 3, "range3 0.2 1.0 0.01 0 0 105 0")
    with pytest.raises(DatasetFormatError, match=r"X_Input.txt: line 3, column 1 \('type'\): unknown"):
        load_librsf(bad)
    bad = _copy_with(src, bad, 3, "range2 0.38 x 0.01 2.385 2.36 108 0")
    with pytest.raises(DatasetFormatError, match=r"line 3, column 3 \('range2\[2\]'\)"):
        load_librsf(bad)
    bad = _copy_with(src, bad, 5, "range2 0.64 2.98 0.01 -0.02 nan 105 0")
    with pytest.raises(DatasetFormatError, match=r"line 5, column 6 .*finite"):
        load_librsf(bad)
    bad = _copy_with(src, bad, 5, "range2 0.64 2.98 0.01 -0.02 0.5 105 0")
    with pytest.raises(DatasetFormatError, match=r"line 5, column 5 \('anchor_x'\): anchor 105 position"):
        load_librsf(bad)
