"""MRCLAM recordings unlike Dataset6 (other datasets 1-9 of the format): the documented commands run
with counted fallbacks or stop with one line naming the culprit (built from Dataset6 in tmp_path)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
from mrclam_variants import barcodes, header_only, short_mrclam

from ssavlad_torch.cli import main
from ssavlad_torch.datasets.mrclam import load_mrclam

FAST = "dead_reckoning,ekf_range_bearing,centroid,ekf_slam,ekf_slam_shared,ekf_range_bearing_coop"


def _run(args: list[str], capsys) -> tuple[int, str, str]:
    rc = main(["--threads", "1", "mrclam", *args])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_lf_line_ends_and_trailing_blank_lines_read_as_crlf(mrclam_dir: Path, tmp_path: Path) -> None:
    d = short_mrclam(mrclam_dir, tmp_path / "crlf", robots=(1,), seconds=20)
    lf = short_mrclam(mrclam_dir, tmp_path / "lf", robots=(1,), seconds=20)
    for f in lf.iterdir():
        f.write_bytes(f.read_bytes().replace(b"\r\n", b"\n") + b"\n\n   \n")
    a, b = load_mrclam(d), load_mrclam(lf)
    assert a.stats == b.stats
    for ra, rb in zip(a.robots, b.robots):
        for k in ("odometry", "ground_truth", "sightings"):
            np.testing.assert_array_equal(getattr(ra, k).t, getattr(rb, k).t)
        np.testing.assert_array_equal(ra.sightings.range, rb.sightings.range)


def test_header_only_files_are_counted_and_the_robot_skipped(mrclam_dir: Path, tmp_path: Path,
                                                             capsys, caplog) -> None:
    d = short_mrclam(mrclam_dir, tmp_path / "v", robots=(1, 2, 3), seconds=30)
    header_only(d / "Robot2_Groundtruth.dat")   # a robot without ground truth
    header_only(d / "Robot3_Measurement.dat")   # a robot that sighted nothing
    (d / "Robot1_Measurement.dat").write_bytes(b"")  # an empty file: the same
    ds = load_mrclam(d)
    assert ds.robots[1].ground_truth is None and ds.stats["robots_without_ground_truth"] == 1
    assert len(ds.robots[2].sightings) == 0 and "robots_without_odometry" not in ds.stats
    out = tmp_path / "r.json"
    rc, text, err = _run([str(d), "--out", str(out), "--variants", FAST, "--no-progress"], capsys)
    assert rc == 0, err
    res = json.loads(out.read_text())
    assert res["robots"] == ["Robot1", "Robot3"]  # Robot2 skipped: no ground truth to start from
    assert res["loader_stats"]["robots_without_ground_truth"] == 1
    assert res["variants"]["centroid"]["overall"]["n"] == 0  # nothing sighted: no fix, no crash
    # The odometry calibration skips and names it; tuning runs on the others.
    cal = tmp_path / "cal.yaml"
    rc, text, err = _run(["calibrate-odometry", str(d), "--out", str(cal)], capsys)
    assert rc == 0 and "skipped (no ground truth window): Robot2" in cal.read_text()
    tune = ["tune", str(d), "--out", str(tmp_path / "t.yaml"), "--rounds", "1", "--candidates", "3",
            "--params", "sigma_bearing"]
    rc, _, err = _run(tune, capsys)  # Robot1 and Robot3 sighted nothing: no likelihood to fit
    assert rc == 2 and err.count("\n") == 1 and "no landmark sightings" in err
    header_only(d / "Robot1_Odometry.dat")  # a robot without odometry
    (d / "Robot2_Groundtruth.dat").write_bytes((mrclam_dir / "Robot2_Groundtruth.dat").read_bytes())
    shutil.copy(mrclam_dir / "Robot2_Measurement.dat", d / "Robot2_Measurement.dat")
    rc, _, err = _run(tune, capsys)
    assert rc == 0, err
    assert "robots_without_odometry" in caplog.text


def test_no_usable_robot_or_no_overlap_is_one_line_naming_it(mrclam_dir: Path, tmp_path: Path,
                                                            capsys) -> None:
    d = short_mrclam(mrclam_dir, tmp_path / "v", robots=(1, 2), seconds=20)
    gt = d / "Robot2_Groundtruth.dat"
    lines = gt.read_bytes().split(b"\r\n")  # Robot2's ground truth 100 s after its odometry
    gt.write_bytes(b"\r\n".join(ln if not ln.strip() or ln.startswith(b"#") else
                                b"%.3f " % (float(ln.split()[0]) + 100) + ln.split(None, 1)[1]
                                for ln in lines))
    for frac in ("0,1", "0,0.5"):
        rc, _, err = _run([str(d), "--out", str(tmp_path / "r.json"), "--variants", "dead_reckoning",
                           "--time-fraction", frac], capsys)
        assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err
        assert "the odometry and ground truth of Robot2 do not overlap in time" in err
    for i in (1, 2):
        header_only(d / f"Robot{i}_Groundtruth.dat")
    rc, _, err = _run([str(d), "--out", str(tmp_path / "r.json")], capsys)
    assert rc == 2 and err.count("\n") == 1 and "no robot has both odometry and ground truth" in err


def test_landmarks_never_sighted_and_fewer_robots(mrclam_dir: Path, tmp_path: Path, capsys) -> None:
    bc = barcodes(mrclam_dir)
    never = {bc[6], bc[7]}  # landmarks 6 and 7: SLAM never initialises them
    d = short_mrclam(mrclam_dir, tmp_path / "v", robots=(2, 4), seconds=30,  # a gap in the numbers
                     keep=lambda i, kind, ln: kind != "Measurement" or int(ln.split()[1]) not in never)
    out = tmp_path / "r.json"
    rc, _, err = _run([str(d), "--out", str(out), "--variants", FAST + ",ekf_slam_shared_coop"], capsys)
    assert rc == 0, err
    res = json.loads(out.read_text())
    assert res["robots"] == ["Robot2", "Robot4"]
    for v in ("ekf_slam", "ekf_slam_shared", "ekf_slam_shared_coop"):
        lm = res["variants"][v]["landmarks"]
        assert lm["initialized"] < lm["landmarks"]
        assert np.isnan(lm["per_landmark"]["6"]) and np.isnan(lm["per_landmark"]["7"])
        assert np.isfinite(res["variants"][v]["overall"]["rmse"])


def test_one_robot(mrclam_dir: Path, tmp_path: Path, capsys) -> None:
    d = short_mrclam(mrclam_dir, tmp_path / "v", robots=(3,), seconds=20)
    out = tmp_path / "r.json"
    rc, _, err = _run([str(d), "--out", str(out), "--variants", FAST + ",ekf_slam_shared_coop"], capsys)
    assert rc == 0, err
    res = json.loads(out.read_text())
    assert res["robots"] == ["Robot3"]
    assert all(np.isfinite(v["overall"]["rmse"]) for k, v in res["variants"].items() if k != "centroid")


def test_landmark_missing_from_ground_truth_is_not_a_robot(mrclam_dir: Path, tmp_path: Path) -> None:
    d = short_mrclam(mrclam_dir, tmp_path / "v", robots=(1, 2), seconds=30)
    full = load_mrclam(d)
    counts = np.bincount(np.concatenate([r.sightings.landmark for r in full.robots]), minlength=15)
    idx = int(np.argmax(counts))
    subj = int(full.landmarks.ids[idx])  # still in Barcodes.dat, no longer in the landmarks
    p = d / "Landmark_Groundtruth.dat"
    p.write_bytes(b"\n".join(ln for ln in p.read_bytes().split(b"\n")
                             if not ln.strip() or ln.startswith(b"#") or int(ln.split()[0]) != subj))
    ds = load_mrclam(d)
    assert sorted(ds.meta["robot_subjects"]) == [1, 2, 3, 4, 5] and len(ds.landmarks) == 14
    assert counts[idx] > 0 and ds.stats["dropped_unmapped_subjects"] == counts[idx]
    assert ds.stats["dropped_robot_sightings"] == full.stats["dropped_robot_sightings"]


def test_time_fraction_too_short_names_the_robot(mrclam_dir: Path, tmp_path: Path, capsys) -> None:
    d = short_mrclam(mrclam_dir, tmp_path / "v", robots=(1,), seconds=20)
    rc, _, err = _run([str(d), "--out", str(tmp_path / "r.json"), "--time-fraction", "0,0.0001"], capsys)
    assert rc == 2 and err.count("\n") == 1 and "Robot1: the fraction 0-0.0001" in err
