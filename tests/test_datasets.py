"""Dataset loaders: the on-disk format (round trip, hand-written example, clear errors), Corridor on
the shared real data, and image folders with a poses CSV."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from ssavlad_torch.datasets import (
    Beacons,
    Dataset,
    DatasetFormatError,
    Frames,
    Odometry,
    PointSet,
    PoseTrack,
    RobotLog,
    Sightings,
    load_corridor,
    load_dataset,
    load_image_folder,
    write_dataset,
)


def _png(path: Path, value: int = 128) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.full((12, 16), value, np.uint8))


def _assert_same(a: Dataset, b: Dataset) -> None:
    """Field-by-field equality (floats bit-exact, NaN == NaN; image paths by file content)."""
    assert a.name == b.name
    assert [r.name for r in a.robots] == [r.name for r in b.robots]
    for pa, pb in ((a.landmarks, b.landmarks), (a.anchors, b.anchors)):
        assert np.array_equal(pa.ids, pb.ids)
        assert np.array_equal(pa.xy, pb.xy) and np.array_equal(pa.theta, pb.theta, equal_nan=True)
    assert a.correspondences == b.correspondences
    for ra, rb in zip(a.robots, b.robots):
        for stream in ("odometry", "ground_truth", "sightings", "beacons", "frames"):
            sa, sb = getattr(ra, stream), getattr(rb, stream)
            assert (sa is None) == (sb is None), (ra.name, stream)
            if sa is None:
                continue
            for k, va in vars(sa).items():
                vb = getattr(sb, k)
                if k == "image":
                    assert [Path(p).read_bytes() for p in va] == [Path(p).read_bytes() for p in vb]
                elif isinstance(va, np.ndarray):
                    assert (va.dtype == vb.dtype
                            and np.array_equal(va, vb, equal_nan=va.dtype.kind == "f")), (stream, k)
                else:
                    assert va == vb, (stream, k)


@pytest.fixture
def sample(tmp_path) -> Dataset:
    src = tmp_path / "src"
    for i in range(3):
        _png(src / f"a{i}.png", 40 * i)
        _png(src / f"q{i}.png", 40 * i + 10)
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.uniform(0.01, 0.1, 20))
    nan = np.nan
    db = RobotLog(
        "db",
        odometry=Odometry(t, rng.normal(size=20), rng.normal(size=20)),
        ground_truth=PoseTrack(t, rng.normal(size=20), rng.normal(size=20), rng.uniform(-3, 3, 20)),
        sightings=Sightings(t[:4], [0, 1, 1, 0], [1.0, 2.0 / 3.0, 0.1, 5.0], [0.1, -0.2, 3.0, -3.1],
                            [nan, 0.5, -1.0, 1e-17]),
        beacons=Beacons(t[:5], [2, 0, 1, 2, 2], [-50.5, -71.25, -60.0, -44.0, -1e-3]),
        frames=Frames(t[:3], [str(src / f"a{i}.png") for i in range(3)], [0.0, 1.1, nan], [0.0, 0.2, nan],
                      [0.0, math.pi, nan], ["db"] * 3, frame=[5, 6, 7]),
    )
    q = RobotLog("query0", frames=Frames(t[3:6], [str(src / f"q{i}.png") for i in range(3)], [0.1] * 3,
                                         [0.2] * 3, [-0.3] * 3, ["query"] * 3))
    tr = RobotLog("train", frames=Frames([0.0], [str(src / "a0.png")], [1.0], [2.0], [3.0], ["train"]))
    empty = RobotLog("idle")
    return Dataset(
        name="sample", root=src, robots=[db, q, tr, empty],
        landmarks=PointSet([11, 12], [[1.0, 2.0], [3.0, 4.0]], [0.5, nan]),
        anchors=PointSet([3, 1, 2], [[0.0, 0.0], [1e-300, 5.0], [2.5, -1.0]]),
        correspondences=[[0, 1], [], [2]],
        meta={"units": {"length": "m"}, "wheel_base": 0.26, "camera": {"fx": 277.1}},
    )


# ---------------------------------------------------------------- format round trip


def test_format_round_trip(sample, tmp_path):
    out = tmp_path / "ds"
    write_dataset(sample, out)
    back = load_dataset(out)
    _assert_same(sample, back)
    assert back.meta == {**sample.meta, "format": "ssavlad-dataset/1", "name": "sample",
                         "robots": ["db", "query0", "train", "idle"]}
    # Images were copied into the dataset and are referenced relative to it.
    assert all(Path(p).is_relative_to(out) for r in back.robots if r.frames for p in r.frames.image)
    assert (out / "frames.csv").read_text().splitlines()[1].split(",")[3] == "images/db/a0.png"
    # Writing the loaded dataset again reproduces the files byte for byte.
    again = tmp_path / "again"
    write_dataset(back, again)
    for name in ("frames.csv", "odometry.csv", "ground_truth.csv", "sightings.csv", "beacons.csv",
                 "landmarks.csv", "anchors.csv", "correspondences.csv", "meta.json"):
        assert (out / name).read_bytes() == (again / name).read_bytes(), name


def test_write_is_atomic_no_temporaries_left(sample, tmp_path):
    out = tmp_path / "ds"
    write_dataset(sample, out)
    assert not [p for p in out.rglob(".*")]


HAND_WRITTEN = {
    "meta.json": ('{"name": "my_robot", "units": {"length": "m", "angle": "rad", "time": "s"}, '
                  '"wheel_base": 0.3}\n'),
    "frames.csv": (
        "frame,robot,timestamp,image,x,y,theta,traversal\n"
        "0,run1,0.0,images/f0.png,0.0,0.0,0.0,db\n"
        "1,run1,0.5,images/f1.png,0.25,0.0,0.0,db\n"
        "0,run2,0.0,images/g0.png,,,,query\n"
    ),
    "odometry.csv": ("robot,t,v,omega\n# a comment line\nrun1,0.0,0.5,0.0\nrun1,0.5,0.5,0.1\n\n"
                     "run2,0.0,0.4,0.0\n"),
    "ground_truth.csv": "robot,t,x,y,theta\nrun1,0.0,0.0,0.0,0.0\nrun1,0.5,0.25,0.0,0.0\n",
    "landmarks.csv": "id,x,y\n7,2.0,1.0\n9,2.0,-1.0\n",
    "sightings.csv": "robot,t,landmark,range,bearing\nrun1,0.5,9,2.0,-0.5\n",
    "anchors.csv": "id,x,y\n1,0.0,5.0\n2,5.0,5.0\n",
    "beacons.csv": "robot,t,anchor,rssi\nrun1,0.0,2,-61.5\nrun2,0.0,1,-55.0\n",
}


def _write_hand(root: Path, **override: str | None) -> Path:
    files = {**HAND_WRITTEN, **override}
    for name, text in files.items():
        if text is not None:
            (root / name).parent.mkdir(parents=True, exist_ok=True)
            (root / name).write_text(text)
    for img in ("f0", "f1", "g0"):
        _png(root / "images" / f"{img}.png")
    return root


def test_hand_written_dataset(tmp_path):
    ds = load_dataset(_write_hand(tmp_path))
    assert ds.name == "my_robot" and [r.name for r in ds.robots] == ["run1", "run2"]
    run1, run2 = ds.robots
    assert len(run1.frames) == 2 and run1.frames.traversal == ["db", "db"]
    assert np.isnan(run2.frames.x).all() and run2.frames.traversal == ["query"]
    assert run1.odometry.v.tolist() == [0.5, 0.5] and len(run2.odometry) == 1
    assert run2.ground_truth is None and run2.sightings is None
    assert run1.sightings.landmark.tolist() == [1]  # id 9 -> index 1
    assert np.isnan(run1.sightings.rel_theta).all() and np.isnan(ds.landmarks.theta).all()
    assert run1.beacons.anchor.tolist() == [1] and run2.beacons.anchor.tolist() == [0]
    assert ds.meta["wheel_base"] == 0.3 and ds.correspondences is None
    assert Path(run1.frames.image[1]) == tmp_path / "images" / "f1.png"


def test_angles_are_wrapped(tmp_path):
    ds = load_dataset(_write_hand(
        tmp_path, **{"ground_truth.csv": "robot,t,x,y,theta\nrun1,0.0,0,0,4.0\nrun1,1,0,0,-3.0\n"}))
    th = ds.robots[0].ground_truth.theta
    assert th[0] == pytest.approx(4.0 - 2 * math.pi) and th[1] == -3.0


# ---------------------------------------------------------------- clear errors


@pytest.mark.parametrize(
    "name, text, exc, message",
    [
        ("odometry.csv", "robot,t,v,omega\nrun1,0.0,0.5,0.0\nrun1,0.5,abc,0.1\n", DatasetFormatError,
         r"odometry\.csv: line 3, column 3 \('v'\): expected a number, got 'abc'"),
        ("odometry.csv", "robot,t,v,omega\nrun1,0.0,0.5\n", DatasetFormatError,
         r"odometry\.csv: line 2: expected 4 fields \(robot, t, v, omega\), got 3"),
        ("odometry.csv", "robot,t,v,omgea\nrun1,0.0,0.5,0.0\n", DatasetFormatError,
         r"odometry\.csv: line 1, column 4: unknown column 'omgea'"),
        ("odometry.csv", "robot,t,v\nrun1,0.0,0.5\n", DatasetFormatError,
         r"odometry\.csv: line 1: missing column\(s\) omega"),
        ("odometry.csv", "robot,t,v,omega\nrun1,1.0,0.5,0.0\nrun1,0.5,0.5,0.0\n", DatasetFormatError,
         r"odometry\.csv: line 3, column 2 \('t'\): time goes backwards for robot 'run1'"),
        ("odometry.csv", "robot,t,v,omega\nrun1,0.0,inf,0.0\n", DatasetFormatError,
         r"line 2, column 3 \('v'\): expected a finite number, got 'inf'"),
        ("odometry.csv", "", DatasetFormatError, r"odometry\.csv: empty file"),
        ("frames.csv",
         "frame,robot,timestamp,image,x,y,theta,traversal\n0,run1,0.0,images/f0.png,0,0,0,database\n",
         DatasetFormatError,
         r"frames\.csv: line 2, column 8 \('traversal'\): expected one of \['db', 'query', 'train', 'cal'\]"),
        ("frames.csv",
         "frame,robot,timestamp,image,x,y,theta,traversal\n0,run1,0.0,images/nope.png,0,0,0,db\n",
         FileNotFoundError, r"frames\.csv: line 2, column 4 \('image'\): image file not found: .*nope\.png"),
        ("frames.csv",
         "frame,robot,timestamp,image,x,y,theta,traversal\n0,r,0,images/f0.png,0,0,0,db\n"
         "0,r,1,images/f1.png,0,0,0,db\n",
         DatasetFormatError,
         r"frames\.csv: line 3, column 1 \('frame'\): duplicate frame 0 of robot 'r' \(first on line 2\)"),
        ("frames.csv", "frame,robot,timestamp,image,x,y,theta,traversal\n1.5,r,0,images/f0.png,0,0,0,db\n",
         DatasetFormatError, r"frames\.csv: line 2, column 1 \('frame'\): expected an integer, got '1\.5'"),
        ("sightings.csv", "robot,t,landmark,range,bearing\nrun1,0.5,8,2.0,-0.5\n", DatasetFormatError,
         r"sightings\.csv: line 2, column 3 \('landmark'\): unknown landmark id 8"),
        ("landmarks.csv", "id,x,y\n7,2.0,1.0\n7,2.0,-1.0\n", DatasetFormatError,
         r"landmarks\.csv: line 3, column 1 \('id'\): duplicate id 7 \(first on line 2\)"),
        ("landmarks.csv", None, FileNotFoundError, r"landmarks\.csv: file not found \(sightings\.csv refers"),
        ("meta.json", '{"name": "x",\n "units": }\n', DatasetFormatError,
         r"meta\.json: line 2, column 11: invalid JSON"),
        ("meta.json", '{"format": "other/9"}', DatasetFormatError, r"meta\.json: 'format' is 'other/9'"),
    ],
)
def test_bad_files_raise_clear_errors(tmp_path, name, text, exc, message):
    root = _write_hand(tmp_path / "ds", **{name: text})  # text None: the file is left out
    with pytest.raises(exc, match=message):
        load_dataset(root)


def test_missing_dataset_folder_and_empty_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"nowhere: dataset folder not found"):
        load_dataset(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"empty: no dataset files"):
        load_dataset(tmp_path / "empty")


# ---------------------------------------------------------------- Corridor (real data)


def test_corridor_counts(corridor_dir):
    ds = load_corridor(corridor_dir)
    db, query = ds.robot("db"), ds.robot("query")
    assert len(db.frames) == 111 and len(query.frames) == 111
    assert db.frames.traversal == ["db"] * 111 and query.frames.traversal == ["query"] * 111
    assert np.isnan(db.frames.pose).all()
    assert (Path(db.frames.image[0]).name == "0000000.jpg"
            and Path(query.frames.image[-1]).name == "0000110.jpg")
    assert all(Path(p).is_file() for p in db.frames.image + query.frames.image)
    c = ds.correspondences
    assert len(c) == 111 and c[0] == [0, 1, 2] and c[110] == [108, 109, 110]
    assert all(0 <= j < 111 for row in c for j in row) and sum(map(len, c)) == 3 + 4 + 5 * 107 + 4 + 3
    # Each query matches the ref frames around the same index (the traversals are aligned).
    assert all(i in row for i, row in enumerate(c))


def _corridor_copy(src: Path, dst: Path) -> Path:
    for sub in ("ref", "query"):
        (dst / sub).mkdir(parents=True)
        for p in sorted((src / sub).iterdir())[:4]:
            (dst / sub / p.name).symlink_to(p)
    return dst


def test_corridor_errors(corridor_dir, tmp_path):
    with pytest.raises(FileNotFoundError, match=r"nowhere: Corridor folder not found"):
        load_corridor(tmp_path / "nowhere")
    root = _corridor_copy(corridor_dir, tmp_path / "c")
    with pytest.raises(FileNotFoundError, match=r"ground_truth_new\.npy: file not found"):
        load_corridor(root)
    gt = np.empty((4, 2), dtype=object)
    for i in range(4):
        gt[i] = [i, [max(0, i - 1), i]]
    np.save(root / "ground_truth_new.npy", gt, allow_pickle=True)
    assert load_corridor(root).correspondences == [[0, 0], [0, 1], [1, 2], [2, 3]]
    gt[2, 1] = [1, 9]
    np.save(root / "ground_truth_new.npy", gt, allow_pickle=True)
    with pytest.raises(DatasetFormatError, match=r"row 2: ref index 9 is not an integer in \[0, 4\)"):
        load_corridor(root)
    gt[2] = [1, [1]]
    np.save(root / "ground_truth_new.npy", gt, allow_pickle=True)
    with pytest.raises(DatasetFormatError, match=r"row 2: query index 1 appears twice"):
        load_corridor(root)
    np.save(root / "ground_truth_new.npy", np.zeros((4, 3)))
    with pytest.raises(DatasetFormatError, match=r"expected an array of shape \(Q, 2\)"):
        load_corridor(root)
    (root / "ground_truth_new.npy").write_bytes(b"not numpy")
    with pytest.raises(DatasetFormatError, match=r"cannot read as \.npy"):
        load_corridor(root)
    shutil.rmtree(root / "query")
    with pytest.raises(FileNotFoundError, match=r"query: folder not found"):
        load_corridor(root)


def test_corridor_round_trips_through_the_format(corridor_dir, tmp_path):
    ds = load_corridor(corridor_dir)
    back = load_dataset(write_dataset(ds, tmp_path / "corridor"))
    _assert_same(ds, back)


# ---------------------------------------------------------------- image folder + poses CSV


def test_image_folder(tmp_path):
    for i in range(4):
        _png(tmp_path / f"img{i}.png", 50 * i)
    _png(tmp_path / "extra.png")
    (tmp_path / "poses.csv").write_text(
        "image,x,y,theta,t,traversal\n"
        "img0.png,0.0,0.0,0.0,0.0,db\n"
        "img1.png,1.0,0.0,0.5,1.0,db\n"
        "img2.png,0.5,0.1,,2.0,query\n"
        "img3.png,0.0,2.0,7.0,0.5,train\n"
    )
    ds = load_image_folder(tmp_path)
    assert [r.name for r in ds.robots] == ["db", "query", "train"]
    db = ds.robot("db")
    assert db.frames.x.tolist() == [0.0, 1.0] and db.frames.t.tolist() == [0.0, 1.0]
    assert np.isnan(ds.robot("query").frames.theta[0])
    assert ds.robot("train").frames.theta[0] == pytest.approx(7.0 - 2 * math.pi)
    assert ds.stats == {"images_without_pose": 1}
    # Minimal CSV: image, x, y, theta only -> one "db" robot, t = row index.
    (tmp_path / "p2.csv").write_text("image,x,y,theta\nimg1.png,1,2,0\nimg0.png,3,4,0\n")
    ds2 = load_image_folder(tmp_path, tmp_path / "p2.csv", name="mine")
    assert ds2.name == "mine" and ds2.robots[0].name == "db" and ds2.robots[0].frames.t.tolist() == [0.0, 1.0]


def test_image_folder_errors(tmp_path):
    _png(tmp_path / "img0.png")
    with pytest.raises(FileNotFoundError, match=r"poses\.csv: file not found"):
        load_image_folder(tmp_path)
    (tmp_path / "poses.csv").write_text("image,x,y,theta\nimg0.png,1,2,0\nimg9.png,1,2,0\n")
    with pytest.raises(FileNotFoundError,
                       match=r"poses\.csv: line 3, column 1 \('image'\): image file not found"):
        load_image_folder(tmp_path)
    unchecked = load_image_folder(tmp_path, check_images=False)  # the paths, resolved, not checked
    assert unchecked.robots[0].frames.image == [str(tmp_path / "img0.png"), str(tmp_path / "img9.png")]
    (tmp_path / "poses.csv").write_text("image,x,y,theta\nimg0.png,1,two,0\n")
    with pytest.raises(DatasetFormatError,
                       match=r"poses\.csv: line 2, column 3 \('y'\): expected a number or an empty field, "
                             r"got 'two'"):
        load_image_folder(tmp_path)
    with pytest.raises(FileNotFoundError, match=r"image folder not found"):
        load_image_folder(tmp_path / "nope")


def test_meta_json_is_sorted_plain_json(tmp_path, sample):
    # meta.json is plain JSON with sorted keys (diff-friendly, reproducible).
    write_dataset(sample, tmp_path / "d")
    text = (tmp_path / "d" / "meta.json").read_text()
    assert json.loads(text)["name"] == "sample"
    assert list(json.loads(text)) == sorted(json.loads(text))
