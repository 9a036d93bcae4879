"""Dataset format loader and writer: the project's on-disk dataset format (see ``docs/datasets.md``),
a folder of small CSV tables, an ``images/`` folder and ``meta.json``.

::

    DIR/
      meta.json            units, wheel base, camera intrinsics, seed, generator config (optional)
      frames.csv           frame, robot, timestamp, image, x, y, theta, traversal
      odometry.csv         robot, t, v, omega
      ground_truth.csv     robot, t, x, y, theta
      anchors.csv          id, x, y
      beacons.csv          robot, t, anchor, rssi
      landmarks.csv        id, x, y[, theta]
      sightings.csv        robot, t, landmark, range, bearing[, rel_theta]
      correspondences.csv  query, db            (only for frame-correspondence ground truth)
      images/...           the frames' images; frames.csv gives paths relative to DIR

Every file is optional; a missing table means "no such data" (a robot stream becomes ``None``).
Units: metres, radians (counter-clockwise, wrapped to (-pi, pi] on load), seconds, dBm. Empty
cells in ``x, y, theta`` (frames), ``theta`` (landmarks) and ``rel_theta`` are unknown (NaN).
``beacons.anchor`` and ``sightings.landmark`` hold the *ids* of ``anchors.csv`` / ``landmarks.csv``;
in memory they become 0-based indices (:mod:`.types`). Rows of one robot must be time-ordered.
``correspondences.csv`` pairs the i-th ``query`` frame with the j-th ``db`` frame (0-based, counting
frames of that traversal in file order).
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from .._io import atomic_write_bytes, atomic_write_json
from ..geometry import wrap_angle_np
from ._csv import Col, DatasetFormatError, Table, image_paths, read_table, where, write_table
from .types import Beacons, Dataset, Frames, Odometry, PointSet, PoseTrack, RobotLog, Sightings

__all__ = ["load_dataset", "write_dataset", "DatasetFormatError", "FORMAT", "TRAVERSALS"]

log = logging.getLogger(__name__)

FORMAT = "ssavlad-dataset/1"
TRAVERSALS = ("db", "query", "train", "cal")

_FRAMES = (
    Col("frame", "int"), Col("robot", "str"), Col("timestamp", "float"), Col("image", "str"),
    Col("x", "float?"), Col("y", "float?"), Col("theta", "float?"), Col("traversal", "str"),
)
_ODOMETRY = (Col("robot", "str"), Col("t", "float"), Col("v", "float"), Col("omega", "float"))
_GROUND_TRUTH = (
    Col("robot", "str"), Col("t", "float"), Col("x", "float"), Col("y", "float"), Col("theta", "float"),
)
_ANCHORS = (Col("id", "int"), Col("x", "float"), Col("y", "float"))
_BEACONS = (Col("robot", "str"), Col("t", "float"), Col("anchor", "int"), Col("rssi", "float"))
_LANDMARKS = (Col("id", "int"), Col("x", "float"), Col("y", "float"), Col("theta", "float?", required=False))
_SIGHTINGS = (
    Col("robot", "str"), Col("t", "float"), Col("landmark", "int"), Col("range", "float"),
    Col("bearing", "float"), Col("rel_theta", "float?", required=False),
)
_CORRESPONDENCES = (Col("query", "int"), Col("db", "int"))


def _read_optional(root: Path, name: str, cols: tuple[Col, ...]) -> Table | None:
    """The table ``root / name`` with columns ``cols``, or ``None`` when the file does not exist."""
    p = root / name
    return read_table(p, cols) if p.exists() else None


def _read_meta(root: Path) -> dict[str, Any]:
    """``meta.json`` as a dict (empty when absent), checked to be an object of this :data:`FORMAT`."""
    p = root / "meta.json"
    if not p.exists():
        return {}
    try:
        meta = json.loads(p.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise DatasetFormatError(f"{where(p, e.lineno, e.colno)}: invalid JSON: {e.msg}") from None
    if not isinstance(meta, dict):
        raise DatasetFormatError(f"{p}: expected a JSON object at the top level, got {type(meta).__name__}")
    fmt = meta.get("format", FORMAT)
    if fmt != FORMAT:
        raise DatasetFormatError(f"{p}: 'format' is {fmt!r}; this reader understands {FORMAT!r}")
    return meta


def _check_time_order(table: Table, rows: np.ndarray, robot: str, col: str = "t") -> None:
    """Raise at the first of ``rows`` (one robot's row indices, in file order) whose ``col`` is
    earlier than the row before it."""
    t = table.columns[col][rows]
    back = np.flatnonzero(np.diff(t) < 0)
    if back.size:
        i = rows[back[0] + 1]
        raise DatasetFormatError(
            f"{table.where(i, col)}: time goes backwards for robot {robot!r} "
            f"({t[back[0] + 1]!r} after {t[back[0]]!r}); rows of one robot must be time-ordered"
        )


def _points(table: Table | None, with_theta: bool) -> PointSet:
    """The anchors or landmarks of ``table`` (ids unique; theta wrapped, if ``with_theta``); an empty
    set for no table."""
    if table is None:
        return PointSet(np.zeros(0, np.int64), np.zeros((0, 2)))
    ids = table.columns["id"]
    seen: dict[int, int] = {}
    for i, v in enumerate(ids.tolist()):
        if v in seen:
            raise DatasetFormatError(
                f"{table.where(i, 'id')}: duplicate id {v} (first on line {table.lines[seen[v]]})"
            )
        seen[v] = i
    xy = np.stack([table.columns["x"], table.columns["y"]], axis=1)
    theta = wrap_angle_np(table.columns["theta"]) if with_theta else None
    return PointSet(ids, xy, theta)


def _map_ids(table: Table, col: str, points: PointSet, what: str) -> np.ndarray:
    """The 0-based index into ``points`` of each row's id in ``col``, (len(table),) int64; an id not
    in ``points`` is an error naming ``what`` (``"anchor"`` or ``"landmark"``)."""
    index = points.index_of()
    out = np.empty(len(table), dtype=np.int64)
    for i, v in enumerate(table.columns[col].tolist()):
        k = index.get(v)
        if k is None:
            raise DatasetFormatError(f"{table.where(i, col)}: unknown {what} id {v} (not in {what}s.csv)")
        out[i] = k
    return out


class _Tables(NamedTuple):
    """The format's CSV tables (:data:`_TABLES`), each ``None`` where its file is absent."""

    frames: Table | None
    odometry: Table | None
    ground_truth: Table | None
    anchors: Table | None
    beacons: Table | None
    landmarks: Table | None
    sightings: Table | None
    correspondences: Table | None


_TABLES = (
    ("frames.csv", _FRAMES), ("odometry.csv", _ODOMETRY), ("ground_truth.csv", _GROUND_TRUTH),
    ("anchors.csv", _ANCHORS), ("beacons.csv", _BEACONS), ("landmarks.csv", _LANDMARKS),
    ("sightings.csv", _SIGHTINGS), ("correspondences.csv", _CORRESPONDENCES),
)


def _read_tables(root: Path) -> _Tables:
    """Parse every table of the format that exists under ``root``, in :data:`_TABLES` order."""
    return _Tables(*(_read_optional(root, name, cols) for name, cols in _TABLES))


def _check_files(root: Path, meta: dict[str, Any], tables: _Tables) -> None:
    """Cross-file checks: some data exists, and ids in beacons / sightings have a table to refer to."""
    data = [t for t in tables[:-1] if t is not None]  # correspondences alone are no dataset
    if not data and not meta:
        raise FileNotFoundError(
            f"{root}: no dataset files "
            "(expected meta.json, frames.csv, odometry.csv, ... see docs/datasets.md)"
        )
    if tables.beacons is not None and len(tables.beacons) and tables.anchors is None:
        raise FileNotFoundError(f"{root / 'anchors.csv'}: file not found (beacons.csv refers to anchor ids)")
    if tables.sightings is not None and len(tables.sightings) and tables.landmarks is None:
        raise FileNotFoundError(
            f"{root / 'landmarks.csv'}: file not found (sightings.csv refers to landmark ids)"
        )


def _robot_names(root: Path, meta: dict[str, Any], tables: _Tables) -> list[str]:
    """Robots in the order of ``meta.json``'s ``robots`` list, then of first appearance in frames,
    odometry, ground truth, sightings and beacons."""
    names: list[str] = []
    listed = meta.get("robots", [])
    if not isinstance(listed, list) or not all(isinstance(r, str) for r in listed):
        raise DatasetFormatError(f"{root / 'meta.json'}: 'robots' must be a list of names")
    for n in listed:
        if n not in names:
            names.append(n)
    for t in (tables.frames, tables.odometry, tables.ground_truth, tables.sightings, tables.beacons):
        if t is not None:
            for n in t.columns["robot"]:
                if n not in names:
                    names.append(n)
    return names


def _rows_by_robot(table: Table | None) -> dict[str, np.ndarray]:
    """Row indices of each robot named in ``table``'s ``robot`` column (empty for no table)."""
    if table is None:
        return {}
    r = np.asarray(table.columns["robot"], dtype=object)
    return {n: np.flatnonzero(r == n) for n in dict.fromkeys(table.columns["robot"])}


def _robot_log(
    name: str, tables: _Tables, rows: dict[str, dict[str, np.ndarray]],
    landmark_idx: np.ndarray | None, anchor_idx: np.ndarray | None,
) -> RobotLog:
    """One robot's streams from its rows of each table (``rows[table][robot]``), each checked to be
    time-ordered; ``landmark_idx`` / ``anchor_idx`` are the 0-based indices of the sightings' and
    beacons' ids (one per table row)."""
    log_ = RobotLog(name=name)
    if name in rows["frames"]:
        t, i = tables.frames, rows["frames"][name]
        _check_time_order(t, i, name, "timestamp")
        c = t.columns
        log_.frames = Frames(
            t=c["timestamp"][i], image=[c["image"][k] for k in i], x=c["x"][i], y=c["y"][i],
            theta=wrap_angle_np(c["theta"][i]), traversal=[c["traversal"][k] for k in i], frame=c["frame"][i],
        )
    if name in rows["odometry"]:
        t, i = tables.odometry, rows["odometry"][name]
        _check_time_order(t, i, name)
        c = t.columns
        log_.odometry = Odometry(t=c["t"][i], v=c["v"][i], omega=c["omega"][i])
    if name in rows["ground_truth"]:
        t, i = tables.ground_truth, rows["ground_truth"][name]
        _check_time_order(t, i, name)
        c = t.columns
        log_.ground_truth = PoseTrack(
            t=c["t"][i], x=c["x"][i], y=c["y"][i], theta=wrap_angle_np(c["theta"][i])
        )
    if name in rows["sightings"]:
        t, i = tables.sightings, rows["sightings"][name]
        _check_time_order(t, i, name)
        c = t.columns
        log_.sightings = Sightings(
            t=c["t"][i], landmark=landmark_idx[i], range=c["range"][i],
            bearing=wrap_angle_np(c["bearing"][i]), rel_theta=wrap_angle_np(c["rel_theta"][i]),
        )
    if name in rows["beacons"]:
        t, i = tables.beacons, rows["beacons"][name]
        _check_time_order(t, i, name)
        c = t.columns
        log_.beacons = Beacons(t=c["t"][i], anchor=anchor_idx[i], rssi=c["rssi"][i])
    return log_


def load_dataset(root: str | os.PathLike, *, check_images: bool = True) -> Dataset:
    """Read a dataset folder in the project's format.

    Args:
        root: the dataset folder.
        check_images: raise if an image named in ``frames.csv`` does not exist.

    Returns:
        A :class:`~ssavlad_torch.datasets.types.Dataset`. Robots come in the order of
        ``meta.json``'s ``robots`` list, then in order of first appearance in frames, odometry,
        ground truth, sightings and beacons. Frame image paths are absolute.

    Raises:
        FileNotFoundError: ``root`` is not a folder, an image is missing, or a table refers to
            ``anchors.csv`` / ``landmarks.csv`` that is absent.
        DatasetFormatError: a malformed file; the message names the file, line and column.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: dataset folder not found")
    meta = _read_meta(root)
    tables = _read_tables(root)
    _check_files(root, meta, tables)
    anchors = _points(tables.anchors, with_theta=False)
    landmarks = _points(tables.landmarks, with_theta=True)
    names = _robot_names(root, meta, tables)
    streams = ("frames", "odometry", "ground_truth", "sightings", "beacons")
    rows = {k: _rows_by_robot(getattr(tables, k)) for k in streams}
    if tables.frames is not None:
        _check_frames(root, tables.frames, check_images)
    s, b = tables.sightings, tables.beacons
    landmark_idx = _map_ids(s, "landmark", landmarks, "landmark") if s is not None else None
    anchor_idx = _map_ids(b, "anchor", anchors, "anchor") if b is not None else None
    robots = [_robot_log(n, tables, rows, landmark_idx, anchor_idx) for n in names]
    corr = tables.correspondences
    correspondences = _correspondences(corr, robots) if corr is not None else None
    return Dataset(
        name=str(meta.get("name", root.name)), root=root, robots=robots, landmarks=landmarks,
        anchors=anchors, correspondences=correspondences, meta=meta,
    )


def _check_frames(root: Path, frames: Table, check_images: bool) -> None:
    """Check traversal names and that (robot, frame) is unique; make image paths absolute in place
    (relative ones are relative to ``root``), checking the files exist if ``check_images``."""
    c = frames.columns
    seen: dict[tuple[str, int], int] = {}
    for i, (r, f, trav) in enumerate(zip(c["robot"], c["frame"].tolist(), c["traversal"])):
        if trav not in TRAVERSALS:
            raise DatasetFormatError(
                f"{frames.where(i, 'traversal')}: expected one of {list(TRAVERSALS)}, got {trav!r}"
            )
        if (r, f) in seen:
            raise DatasetFormatError(
                f"{frames.where(i, 'frame')}: duplicate frame {f} of robot {r!r} "
                f"(first on line {frames.lines[seen[(r, f)]]})"
            )
        seen[(r, f)] = i
    c["image"] = image_paths(frames, root, check=check_images)


def _correspondences(corr: Table, robots: list[RobotLog]) -> list[list[int]]:
    """For each query frame (all robots' ``query`` frames in order) the list of its ``db`` frames."""
    n_query = sum(r.frames.traversal.count("query") for r in robots if r.frames is not None)
    n_db = sum(r.frames.traversal.count("db") for r in robots if r.frames is not None)
    out: list[list[int]] = [[] for _ in range(n_query)]
    for i, (q, d) in enumerate(zip(corr.columns["query"].tolist(), corr.columns["db"].tolist())):
        if not 0 <= q < n_query:
            raise DatasetFormatError(
                f"{corr.where(i, 'query')}: query index {q} outside [0, {n_query}) "
                "(query frames in frames.csv)"
            )
        if not 0 <= d < n_db:
            raise DatasetFormatError(
                f"{corr.where(i, 'db')}: db index {d} outside [0, {n_db}) (db frames in frames.csv)"
            )
        out[q].append(d)
    return out


def _image_rel(out: Path, robot: str, src: str, copy_images: bool, copied: dict[Path, str]) -> str:
    """The path frames.csv stores for ``src``: relative to ``out``, copying it in if asked."""
    src_p = Path(src).resolve()
    out_r = out.resolve()
    if src_p.is_relative_to(out_r):
        return src_p.relative_to(out_r).as_posix()
    if not copy_images:
        return Path(os.path.relpath(src_p, out_r)).as_posix()
    dst = out / "images" / robot / src_p.name
    prev = copied.get(dst)
    if prev is not None and prev != str(src_p):
        raise ValueError(f"write_dataset: images {prev} and {src_p} would both be copied to {dst}")
    if prev is None:
        atomic_write_bytes(dst, src_p.read_bytes())
        copied[dst] = str(src_p)
    return dst.relative_to(out).as_posix()


def write_dataset(dataset: Dataset, out_dir: str | os.PathLike, *, copy_images: bool = True) -> Path:
    """Write ``dataset`` into ``out_dir`` in the project's format (every file atomically).

    Images already inside ``out_dir`` are referenced in place; others are copied to
    ``images/<robot>/<name>`` (or, with ``copy_images=False``, referenced by a relative path
    leading out of ``out_dir``). ``meta.json`` is written last, with ``format``, ``name`` and the
    robot order added to ``dataset.meta``. Output bytes depend only on the dataset's content.

    Returns:
        ``out_dir`` as a Path.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    copied: dict[Path, str] = {}
    fr: list[list[Any]] = [[] for _ in range(8)]
    od: list[list[Any]] = [[] for _ in range(4)]
    gt: list[list[Any]] = [[] for _ in range(5)]
    be: list[list[Any]] = [[] for _ in range(4)]
    si: list[list[Any]] = [[] for _ in range(6)]
    aid, lid = dataset.anchors.ids, dataset.landmarks.ids
    for r in dataset.robots:
        if r.frames is not None:
            f = r.frames
            n = len(f)
            fr[0] += f.frame.tolist()
            fr[1] += [r.name] * n
            fr[2] += f.t.tolist()
            fr[3] += [_image_rel(out, r.name, p, copy_images, copied) for p in f.image]
            fr[4] += f.x.tolist()
            fr[5] += f.y.tolist()
            fr[6] += f.theta.tolist()
            fr[7] += list(f.traversal)
        if r.odometry is not None:
            o = r.odometry
            for col, vals in zip(od, ([r.name] * len(o), o.t.tolist(), o.v.tolist(), o.omega.tolist())):
                col += vals
        if r.ground_truth is not None:
            g = r.ground_truth
            vals = ([r.name] * len(g), g.t.tolist(), g.x.tolist(), g.y.tolist(), g.theta.tolist())
            for col, v in zip(gt, vals):
                col += v
        if r.beacons is not None:
            b = r.beacons
            vals = ([r.name] * len(b), b.t.tolist(), aid[b.anchor].tolist(), b.rssi.tolist())
            for col, v in zip(be, vals):
                col += v
        if r.sightings is not None:
            s = r.sightings
            vals = ([r.name] * len(s), s.t.tolist(), lid[s.landmark].tolist(), s.range.tolist(),
                    s.bearing.tolist(), s.rel_theta.tolist())
            for col, v in zip(si, vals):
                col += v
    write_table(out / "frames.csv", [c.name for c in _FRAMES], fr)
    write_table(out / "odometry.csv", [c.name for c in _ODOMETRY], od)
    write_table(out / "ground_truth.csv", [c.name for c in _GROUND_TRUTH], gt)
    a = dataset.anchors
    write_table(out / "anchors.csv", ["id", "x", "y"], [a.ids, a.xy[:, 0], a.xy[:, 1]])
    write_table(out / "beacons.csv", [c.name for c in _BEACONS], be)
    lm = dataset.landmarks
    write_table(
        out / "landmarks.csv", ["id", "x", "y", "theta"], [lm.ids, lm.xy[:, 0], lm.xy[:, 1], lm.theta]
    )
    write_table(out / "sightings.csv", [c.name for c in _SIGHTINGS], si)
    corr_path = out / "correspondences.csv"
    if dataset.correspondences is not None:
        pairs = [(q, d) for q, ds in enumerate(dataset.correspondences) for d in ds]
        write_table(corr_path, ["query", "db"], [[p[0] for p in pairs], [p[1] for p in pairs]])
    elif corr_path.exists():
        corr_path.unlink()
    robots = [r.name for r in dataset.robots]
    meta = {**dataset.meta, "format": FORMAT, "name": dataset.name, "robots": robots}
    atomic_write_json(out / "meta.json", meta)
    log.info("wrote dataset %s to %s (%d robots)", dataset.name, out, len(dataset.robots))
    return out

