"""The CSV inputs of ``ssavlad localize``: query frames, wheel odometry, radio RSS and anchors.

Each reader checks its file strictly (:func:`~ssavlad_torch.datasets._csv.read_table`): errors name
the file, the line and the column. Formats (documented in docs/datasets.md):

- frames: ``image, t[, x, y, theta]``: each query image's time (s) and, optionally, its true pose
  (ground truth, for the error and the plot only);
- odometry: ``t, v, omega``: forward speed (m/s) and turn rate (rad/s, CCW) from ``t`` on;
- radio: ``t, anchor, rssi``: a beacon of anchor id ``anchor`` received at ``t`` with ``rssi`` dBm;
- anchors: ``id, x, y``: the WSN anchors' positions (m).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .datasets._csv import Col, DatasetFormatError, Table, image_paths, read_table
from .datasets.types import Beacons, Odometry
from .features import list_images
from .geometry import wrap_angle_np

__all__ = ["QueryFrames", "read_frames", "read_odometry", "read_radio", "read_anchors"]


@dataclass
class QueryFrames:
    """Query images in time order: paths (Q,), t (Q,) s, truth (Q, 3) (NaN where not given)."""

    paths: list[str]
    t: np.ndarray
    truth: np.ndarray


def _sorted(table: Table, name: str = "t") -> None:
    t = table.columns[name]
    bad = np.flatnonzero(np.diff(t) < 0)
    if len(bad):
        i = int(bad[0]) + 1
        raise DatasetFormatError(f"{table.where(i, name)}: time {t[i]} is before the previous row's "
                                 f"{t[i - 1]} (rows must be time-ordered)")


def read_frames(folder: str | os.PathLike, frames_csv: str | os.PathLike | None = None) -> QueryFrames:
    """The query images of ``folder``: those of ``frames_csv`` in its order, or without it every
    image of the folder in name order with ``t`` = its position (0, 1, 2, ... s) and no truth."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: query image folder not found")
    if frames_csv is None:
        paths = [str(p) for p in list_images(folder)]
        n = len(paths)
        return QueryFrames(paths, np.arange(n, dtype=np.float64), np.full((n, 3), np.nan))
    cols = (Col("image", "str"), Col("t", "float"), Col("x", "float?", required=False),
            Col("y", "float?", required=False), Col("theta", "float?", required=False))
    table = read_table(frames_csv, cols)
    if len(table) == 0:
        raise DatasetFormatError(f"{frames_csv}: no rows (expected one per query image)")
    _sorted(table)
    paths = image_paths(table, folder)
    c = table.columns
    truth = np.stack([c["x"], c["y"], wrap_angle_np(c["theta"])], 1)
    return QueryFrames(paths, c["t"], truth)


def read_odometry(path: str | os.PathLike) -> Odometry:
    """Wheel odometry ``t, v, omega`` (at least two rows, time-ordered)."""
    table = read_table(path, (Col("t", "float"), Col("v", "float"), Col("omega", "float")))
    if len(table) < 2:
        raise DatasetFormatError(f"{path}: {len(table)} rows; odometry needs at least 2")
    _sorted(table)
    c = table.columns
    return Odometry(t=c["t"], v=c["v"], omega=c["omega"])


def read_anchors(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Anchor ids (A,) int64 and positions (A, 2) m; ids unique."""
    table = read_table(path, (Col("id", "int"), Col("x", "float"), Col("y", "float")))
    ids = table.columns["id"]
    if len(ids) == 0:
        raise DatasetFormatError(f"{path}: no anchors")
    _, first, counts = np.unique(ids, return_index=True, return_counts=True)
    if (counts > 1).any():
        dup = int(ids[first[counts > 1][0]])
        row = int(np.flatnonzero(ids == dup)[1])
        raise DatasetFormatError(f"{table.where(row, 'id')}: anchor id {dup} appears twice")
    return ids, np.stack([table.columns["x"], table.columns["y"]], 1)


def read_radio(path: str | os.PathLike, anchor_ids: np.ndarray, anchors_path: str | os.PathLike) -> Beacons:
    """Radio beacons ``t, anchor, rssi``; anchors become 0-based indices into ``anchor_ids``."""
    table = read_table(path, (Col("t", "float"), Col("anchor", "int"), Col("rssi", "float")))
    _sorted(table)
    a = table.columns["anchor"]
    order = np.argsort(anchor_ids)
    pos = np.searchsorted(anchor_ids[order], a)
    pos = np.minimum(pos, len(order) - 1)
    known = anchor_ids[order][pos] == a
    if not known.all():
        i = int(np.flatnonzero(~known)[0])
        raise DatasetFormatError(f"{table.where(i, 'anchor')}: unknown anchor id {int(a[i])} "
                                 f"(not in {anchors_path})")
    return Beacons(t=table.columns["t"], anchor=order[pos].astype(np.int64), rssi=table.columns["rssi"])
