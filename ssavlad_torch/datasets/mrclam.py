"""MRCLAM loader: the UTIAS MRCLAM datasets (Leung et al., IJRR 2011), any of Datasets 1-9, read
into a :class:`~ssavlad_torch.datasets.types.Dataset`.

A dataset folder holds ``Barcodes.dat``, ``Landmark_Groundtruth.dat`` and, per robot N,
``RobotN_Odometry.dat`` (t, v, omega), ``RobotN_Measurement.dat`` (t, barcode, range, bearing) and
``RobotN_Groundtruth.dat`` (t, x, y, theta). Files are whitespace separated with ``#`` header lines
and CRLF line endings.

The measurement files name what was seen by its *barcode*; ``Barcodes.dat`` maps barcodes to subjects
(1-5 robots, 6-20 landmarks). Sightings of other robots are not landmark sightings: they are kept
apart, in ``RobotLog.robot_sightings`` (:class:`~.types.RobotSightings`, the sighted robot by its
subject number; ``Dataset.meta["robot_subjects"]`` maps subject ``k`` to ``"Robotk"``), and counted
in ``Dataset.stats["dropped_robot_sightings"]`` (dropped from ``sightings``); a robot's sighting of
its own subject number cannot be a real one and is dropped and counted
(``dropped_self_sightings``). Barcodes absent from ``Barcodes.dat`` are dropped and counted
(``dropped_unknown_barcodes``); so are sightings of a subject numbered among the landmarks but
absent from ``Landmark_Groundtruth.dat`` (``dropped_unmapped_subjects``; robots are the subjects
numbered below the first landmark). Landmark indices in :class:`~.types.Sightings` are positions in
``Dataset.landmarks`` (ordered as in ``Landmark_Groundtruth.dat``); ``Dataset.landmarks.ids`` holds
the subject numbers. Rows are sorted by time where a file is not (counted as ``resorted_rows``).

Fallbacks for recordings unlike Dataset6 (each counted in ``Dataset.stats``, a key present only
when it happened, and logged with the file's name): an odometry or ground-truth file with fewer
than 2 data rows (header only, empty) leaves that stream ``None`` (``robots_without_odometry``,
``robots_without_ground_truth``); the experiments skip such a robot
(:func:`~ssavlad_torch.evaluation.mrclam.filter_robots`). An empty or header-only measurement file
is a robot that sighted nothing. LF or CRLF line ends, blank lines and trailing whitespace are all
accepted. A missing file is still an error naming it (a folder with a robot's file missing is
more likely a wrong folder than a recording).
"""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path

import numpy as np

from ._csv import DatasetFormatError
from .types import Dataset, Odometry, PointSet, PoseTrack, RobotLog, RobotSightings, Sightings

__all__ = ["load_mrclam", "MRCLAM_WHEEL_BASE"]

# iRobot Create (the MRCLAM robots) axle length, as in the Create drivers. The odometry is given as
# (v, omega), so the wheel base only enters the wheel-travel noise model.
MRCLAM_WHEEL_BASE = 0.26
logger = logging.getLogger(__name__)
_ROBOT_FILE = re.compile(r"^Robot(\d+)_Odometry\.dat$")


def _read_numeric(path: Path, ncols: int) -> np.ndarray:
    """Read a whitespace-separated numeric file with ``#`` comment lines -> (N, ncols) float64.

    Raises:
        DatasetFormatError: naming the file and line of the first malformed row (wrong column
            count, a non-number, NaN or inf), or a missing file.
    """
    if not path.is_file():
        raise DatasetFormatError(f"{path}: file not found")
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as e:
        raise DatasetFormatError(f"{path}: not a text file ({e})") from None
    lines = text.splitlines()  # handles CRLF
    body = [(i + 1, ln) for i, ln in enumerate(lines) if ln.strip() and not ln.lstrip().startswith("#")]
    tokens = " ".join(ln for _, ln in body).split()
    data = None
    if len(tokens) == len(body) * ncols:
        try:
            data = np.array(tokens, dtype=np.float64).reshape(len(body), ncols)
        except ValueError:
            data = None
    if data is None or not np.isfinite(data).all():
        for lineno, ln in body:  # slow path: find the culprit
            parts = ln.split()
            if len(parts) != ncols:
                raise DatasetFormatError(
                    f"{path}: line {lineno}: expected {ncols} columns, got {len(parts)}: {ln.strip()!r}"
                )
            for c, p in enumerate(parts):
                try:
                    v = float(p)
                except ValueError:
                    raise DatasetFormatError(
                        f"{path}: line {lineno}, column {c + 1}: not a number: {p!r}"
                    ) from None
                if not np.isfinite(v):
                    raise DatasetFormatError(f"{path}: line {lineno}, column {c + 1}: not finite: {p!r}")
    return data if data is not None else np.zeros((0, ncols))


def _int_column(data: np.ndarray, col: int, path: Path) -> np.ndarray:
    vals = data[:, col]
    ints = np.rint(vals)
    bad = np.flatnonzero(ints != vals)
    if bad.size:
        raise DatasetFormatError(
            f"{path}: data row {bad[0] + 1}, column {col + 1}: expected an integer, got {vals[bad[0]]}"
        )
    return ints.astype(np.int64)


def _time_sorted(data: np.ndarray, stats: dict[str, int]) -> np.ndarray:
    t = data[:, 0]
    if len(t) > 1 and bool((np.diff(t) < 0).any()):
        order = np.argsort(t, kind="stable")
        stats["resorted_rows"] = stats.get("resorted_rows", 0) + int((order != np.arange(len(t))).sum())
        return data[order]
    return data


def _track(data: np.ndarray, path: Path, what: str, stats: dict[str, int]) -> np.ndarray | None:
    """``data`` (N, C), or None (counted as ``robots_without_<what>``, logged) when it has fewer than
    the 2 rows a track needs (a header-only or empty file)."""
    if len(data) >= 2:
        return data
    key = f"robots_without_{what}"
    stats[key] = stats.get(key, 0) + 1
    logger.warning("%s: %d data row(s), so no %s for this robot (%s)", path, len(data),
                   what.replace("_", " "), key)
    return None


def _split_measurements(ms: np.ndarray, path: Path, rid: int, barcode_to_subject: dict[int, int],
                        landmarks: PointSet, robot_subjects: set[int],
                        stats: dict[str, int]) -> tuple[Sightings, RobotSightings]:
    """Robot ``rid``'s measurement rows (N, 4) into landmark and robot sightings, counting the rest."""
    code = _int_column(ms, 1, path)
    subj = np.array([barcode_to_subject.get(c, -1) for c in code.tolist()], dtype=np.int64)
    known = subj >= 0
    is_robot = np.isin(subj, list(robot_subjects)) & known
    is_landmark = np.isin(subj, landmarks.ids)
    stats["dropped_unknown_barcodes"] += int((~known).sum())
    stats["dropped_robot_sightings"] += int(is_robot.sum())
    stats["dropped_unmapped_subjects"] = stats.get("dropped_unmapped_subjects", 0) + int(
        (known & ~is_robot & ~is_landmark).sum())
    own = is_robot & (subj == rid)  # MRCLAM: subject k is RobotK
    stats["dropped_self_sightings"] += int(own.sum())
    other = is_robot & ~own
    index = landmarks.index_of()
    keep = is_landmark
    lm = np.array([index[s] for s in subj[keep].tolist()], dtype=np.int64)
    return (Sightings(t=ms[keep, 0], landmark=lm, range=ms[keep, 2], bearing=ms[keep, 3]),
            RobotSightings(t=ms[other, 0], subject=subj[other], range=ms[other, 2], bearing=ms[other, 3]))


def load_mrclam(dataset_dir: str | os.PathLike) -> Dataset:
    """Load an MRCLAM dataset folder.

    Args:
        dataset_dir: the folder (e.g. ``.../MRCLAM_Dataset6``).

    Returns:
        A :class:`~.types.Dataset` with one :class:`~.types.RobotLog` per robot (``"Robot1"``, ...,
        in robot order) carrying odometry, ground truth, landmark sightings and sightings of the
        other robots; ``landmarks`` from ``Landmark_Groundtruth.dat``; ``meta`` with the wheel base,
        the barcode map, the robot subjects' names and landmark position standard deviations;
        ``stats`` with the dropped-row counts.

    Raises:
        DatasetFormatError: missing files (named) or malformed rows (file and line named).
    """
    root = Path(dataset_dir)
    if not root.is_dir():
        raise DatasetFormatError(f"{root}: not a directory")
    stats = {"dropped_robot_sightings": 0, "dropped_unknown_barcodes": 0, "resorted_rows": 0,
             "dropped_self_sightings": 0}

    bc_path = root / "Barcodes.dat"
    bc = _read_numeric(bc_path, 2)
    subjects, barcodes = _int_column(bc, 0, bc_path), _int_column(bc, 1, bc_path)
    if len(np.unique(barcodes)) != len(barcodes):
        raise DatasetFormatError(f"{bc_path}: barcodes are not unique")
    barcode_to_subject = dict(zip(barcodes.tolist(), subjects.tolist()))

    lm_path = root / "Landmark_Groundtruth.dat"
    lm = _read_numeric(lm_path, 5)
    lm_ids = _int_column(lm, 0, lm_path)
    landmarks = PointSet(ids=lm_ids, xy=lm[:, 1:3])

    robot_ids = sorted(int(m.group(1)) for f in os.listdir(root) if (m := _ROBOT_FILE.match(f)))
    if not robot_ids:
        raise DatasetFormatError(f"{root}: no RobotN_Odometry.dat files")
    # Robots are numbered before the landmarks (MRCLAM: 1-5, 6-20): a subject of Barcodes.dat that is
    # absent from Landmark_Groundtruth.dat but numbered among the landmarks is not a robot (its
    # sightings are dropped as dropped_unmapped_subjects).
    first_landmark = int(lm_ids.min()) if len(lm_ids) else np.inf
    robot_subjects = {s for s in set(subjects.tolist()) - set(lm_ids.tolist()) if s < first_landmark}

    robots = []
    for rid in robot_ids:
        name = f"Robot{rid}"
        od_path, gt_path = root / f"{name}_Odometry.dat", root / f"{name}_Groundtruth.dat"
        od = _track(_time_sorted(_read_numeric(od_path, 3), stats), od_path, "odometry", stats)
        gt = _track(_time_sorted(_read_numeric(gt_path, 4), stats), gt_path, "ground_truth", stats)
        ms_path = root / f"{name}_Measurement.dat"
        ms = _time_sorted(_read_numeric(ms_path, 4), stats)
        sightings, robot_sightings = _split_measurements(ms, ms_path, rid, barcode_to_subject, landmarks,
                                                         robot_subjects, stats)
        robots.append(RobotLog(
            name=name,
            odometry=None if od is None else Odometry(t=od[:, 0], v=od[:, 1], omega=od[:, 2]),
            ground_truth=None if gt is None else PoseTrack(t=gt[:, 0], x=gt[:, 1], y=gt[:, 2],
                                                           theta=gt[:, 3]),
            sightings=sightings,
            robot_sightings=robot_sightings,
        ))
    meta = {
        "source": "MRCLAM",
        "units": {"length": "m", "angle": "rad", "time": "s"},
        "wheel_base": MRCLAM_WHEEL_BASE,
        "barcodes": {int(k): int(v) for k, v in barcode_to_subject.items()},
        "landmark_std": lm[:, 3:5].tolist(),
        "robot_subjects": {int(k): f"Robot{k}" for k in sorted(robot_subjects)},
    }
    return Dataset(name=root.name, root=root, robots=robots, landmarks=landmarks, meta=meta, stats=stats)
