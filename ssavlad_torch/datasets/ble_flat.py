"""Loader of the BLE flat recording (Kolakowski 2021, ``../shared/data/ble_flat``): a wheeled robot
logs the RSS of 6 BLE anchors in ~3 Hz slots together with its LiDAR pose.

``calibration_df.csv``: ``(index), ts [ns], x, heading, y, rssi_1..rssi_N``; NOTE the column order
x, heading, y: columns are found by their header names, never by position. An empty ``rssi_K`` cell
means anchor K was not received in that slot. ``anchors.csv``: ``id, x, y, z``.
"""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path

import numpy as np

from ._csv import DatasetFormatError, where
from ._lines import check_anchor_xy, number, read_lines
from .types import Beacons, Dataset, PointSet, PoseTrack, RobotLog

__all__ = ["load_ble_flat", "read_ble_anchors", "read_layout"]


def read_layout(path: str | os.PathLike) -> np.ndarray:
    """``layout.csv`` (header ``x, y``): the flat's outline, (K, 2) polygon vertices (m); a cell that
    is not a finite number is an error naming the line and column."""
    path = Path(path)
    rows = _csv_rows(path)
    if not rows or rows[0][1][:2] != ["x", "y"]:
        raise DatasetFormatError(f"{where(path, rows[0][0] if rows else 1)}: expected the header x,y")
    xy = [[number(rec[c], path, ln, c + 1, k) for c, k in ((0, "x"), (1, "y"))] for ln, rec in rows[1:]]
    if len(xy) < 3:
        raise DatasetFormatError(f"{path}: a layout needs at least 3 vertices, got {len(xy)}")
    return np.asarray(xy, dtype=np.float64)


def read_ble_anchors(path: str | os.PathLike) -> PointSet:
    """``anchors.csv`` (``id, x, y[, z]``) as a :class:`PointSet`; a NaN / non-number position or a
    duplicate id is an error naming the line and column."""
    path = Path(path)
    rows = _csv_rows(path)
    if not rows:
        raise DatasetFormatError(f"{path}: empty file (expected a header id,x,y[,z])")
    (hl, header), body = rows[0], rows[1:]
    for k in ("id", "x", "y"):
        if k not in header:
            raise DatasetFormatError(f"{where(path, hl)}: missing column {k!r} (header: {header})")
    ci, cx, cy = (header.index(k) for k in ("id", "x", "y"))
    ids, xy, lines = [], [], []
    for ln, rec in body:
        if len(rec) != len(header):
            raise DatasetFormatError(f"{where(path, ln)}: expected {len(header)} fields, got {len(rec)}")
        try:
            ids.append(int(rec[ci]))
        except ValueError:
            raise DatasetFormatError(f"{where(path, ln, ci + 1, 'id')}: expected an integer id, "
                                     f"got {rec[ci]!r}") from None
        xy.append([_maybe_nan(rec[c], path, ln, c + 1, n) for c, n in ((cx, "x"), (cy, "y"))])
        lines.append(ln)
    xy_a = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    check_anchor_xy(xy_a, path, lines, (cx + 1, cy + 1))
    if len(set(ids)) != len(ids):
        dup = next(i for i in ids if ids.count(i) > 1)
        raise DatasetFormatError(f"{path}: anchor id {dup} appears twice")
    return PointSet(ids=np.asarray(ids), xy=xy_a)


def _maybe_nan(tok: str, path: Path, ln: int, col: int, name: str) -> float:
    if tok.strip().lower() == "nan":
        return float("nan")  # reported by check_anchor_xy with its position
    return number(tok, path, ln, col, name, allow_empty=True)


def _csv_rows(path: Path) -> list[tuple[int, list[str]]]:
    text = "\n".join(read_lines(path))
    out = []
    for ln, rec in enumerate(csv.reader(io.StringIO(text)), start=1):
        if rec and any(f.strip() for f in rec) and not rec[0].lstrip().startswith("#"):
            out.append((ln, [f.strip() for f in rec]))
    return out


def load_ble_flat(csv_path: str | os.PathLike, anchors_path: str | os.PathLike | None = None,
                  name: str | None = None) -> Dataset:
    """Load one BLE-flat run.

    Args:
        csv_path: the run's RSS table (``calibration_df.csv`` or another run in its format).
        anchors_path: the anchor table (default: ``anchors.csv`` beside ``csv_path``).
        name: the robot run's name (default: the file's stem).

    Returns:
        A :class:`Dataset` with one robot: ``ground_truth`` (t [s] from ``ts`` [ns], x, y, theta =
        ``heading`` wrapped to (-pi, pi]) and ``beacons`` (one per received cell: t, anchor index,
        rssi [dBm]); ``anchors``; ``stats["empty_rssi_cells"]`` (cells not received) and
        ``stats["slots_without_anchor"]`` (slots where no anchor was heard: no fix there);
        ``meta["layout"]``: the flat's outline (K, 2) from ``layout.csv`` beside ``csv_path`` (None
        without one).

    Raises:
        DatasetFormatError: a missing file, a column missing from the header, an ``rssi_K`` column
            whose K is not in the anchor table, a cell that is not a finite number (non-finite RSS
            included), time going backwards; each names file, line and column.
    """
    path = Path(csv_path)
    anchors = read_ble_anchors(anchors_path if anchors_path is not None else path.parent / "anchors.csv")
    rows = _csv_rows(path)
    if not rows:
        raise DatasetFormatError(f"{path}: empty file")
    (hl, header), body = rows[0], rows[1:]
    for k in ("ts", "x", "y", "heading"):
        if k not in header:
            raise DatasetFormatError(f"{where(path, hl)}: missing column {k!r} (header: {header})")
    index = anchors.index_of()
    rssi_cols: list[tuple[int, int]] = []  # (column, anchor index)
    for j, h in enumerate(header):
        if h.startswith("rssi_"):
            try:
                aid = int(h[5:])
            except ValueError:
                raise DatasetFormatError(f"{where(path, hl, j + 1, h)}: expected rssi_<anchor id>") from None
            if aid not in index:
                raise DatasetFormatError(f"{where(path, hl, j + 1, h)}: anchor id {aid} is not in the "
                                         f"anchor table (ids {sorted(index)})")
            rssi_cols.append((j, index[aid]))
    pose_cols = [(header.index(k), k) for k in ("ts", "x", "y", "heading")]
    pose = np.empty((len(body), 4))
    rssi = np.full((len(body), len(rssi_cols)), np.nan)
    for i, (ln, rec) in enumerate(body):
        if len(rec) != len(header):
            raise DatasetFormatError(f"{where(path, ln)}: expected {len(header)} fields, got {len(rec)}")
        for c, (j, k) in enumerate(pose_cols):
            pose[i, c] = number(rec[j], path, ln, j + 1, k)
        for c, (j, _) in enumerate(rssi_cols):
            rssi[i, c] = number(rec[j], path, ln, j + 1, header[j], allow_empty=True)
    t = pose[:, 0] * 1e-9
    back = np.flatnonzero(np.diff(t) < 0)
    if len(back):
        ln = body[back[0] + 1][0]
        raise DatasetFormatError(f"{where(path, ln, pose_cols[0][0] + 1, 'ts')}: time goes backwards")
    heard = np.isfinite(rssi)
    slot, col = np.nonzero(heard)  # row-major: time-ordered
    a_idx = np.asarray([a for _, a in rssi_cols], dtype=np.int64)
    theta = np.angle(np.exp(1j * pose[:, 3]))
    robot = RobotLog(
        name=name or path.stem,
        ground_truth=PoseTrack(t=t, x=pose[:, 1], y=pose[:, 2], theta=theta),
        beacons=Beacons(t=t[slot], anchor=a_idx[col], rssi=rssi[slot, col]),
    )
    stats = {"empty_rssi_cells": int((~heard).sum()), "slots_without_anchor": int((~heard.any(1)).sum())}
    lay = path.parent / "layout.csv"
    meta = {"source": "ble_flat", "slot_times": "ground_truth.t",
            "layout": read_layout(lay) if lay.is_file() else None}
    return Dataset(name=name or path.stem, root=path.parent, robots=[robot], anchors=anchors, meta=meta,
                   stats=stats)
