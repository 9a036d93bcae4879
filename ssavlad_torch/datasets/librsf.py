"""Loader of libRSF's typed text format (the Labyrinth UWB set, ``../shared/data/uwb_labyrinth``).

Every line is one measurement whose first token names its type:

- ``range2 t range var anchor_x anchor_y anchor_id snr`` (UWB range to an anchor);
- ``odom2diff t v_right v_left v_y wheel_distance var_r var_l var_y`` (wheel velocities);
- ``point2 t x y c00 c01 c10 c11`` (ground truth).

Tokens are separated by white space; an unknown type or a wrong token count is an error naming the
line and column.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ._csv import DatasetFormatError, where
from ._lines import number, read_lines
from .types import Dataset, Odometry, PointSet, PoseTrack, RobotLog, Sightings

__all__ = ["load_librsf", "read_librsf"]

_TYPES = {"range2": 8, "odom2diff": 9, "point2": 8}


def read_librsf(path: str | os.PathLike) -> dict[str, tuple[np.ndarray, list[int]]]:
    """Every typed line of a libRSF file: ``{type: (values (N, n_tokens - 1) float64, lines)}``."""
    path = Path(path)
    out: dict[str, tuple[list, list[int]]] = {k: ([], []) for k in _TYPES}
    for ln, text in enumerate(read_lines(path), start=1):
        tok = text.split()
        if not tok or tok[0].startswith("#"):
            continue
        kind = tok[0]
        if kind not in _TYPES:
            raise DatasetFormatError(f"{where(path, ln, 1, 'type')}: unknown measurement type {kind!r} "
                                     f"(known: {', '.join(_TYPES)})")
        if len(tok) != _TYPES[kind]:
            raise DatasetFormatError(f"{where(path, ln)}: a {kind} line has {_TYPES[kind]} tokens, "
                                     f"got {len(tok)}")
        out[kind][0].append([number(s, path, ln, j + 2, f"{kind}[{j + 1}]") for j, s in enumerate(tok[1:])])
        out[kind][1].append(ln)
    return {k: (np.asarray(v, dtype=np.float64).reshape(-1, _TYPES[k] - 1), lines)
            for k, (v, lines) in out.items()}


def load_librsf(input_path: str | os.PathLike, gt_path: str | os.PathLike | None = None,
                name: str | None = None) -> Dataset:
    """Load a libRSF UWB recording (``*_Input.txt`` and its ``*_GT.txt``).

    Returns:
        A :class:`Dataset` with one robot: ``odometry`` from the wheel velocities (``v = (v_R +
        v_L) / 2``, ``omega = (v_R - v_L) / b``; ``meta["wheel_base"] = b``, the wheel distance),
        ``sightings`` the UWB ranges (``landmark`` = anchor index, ``range`` [m], ``bearing`` NaN:
        range-only), ``ground_truth`` (theta NaN: the set gives positions only). ``anchors`` and
        ``landmarks`` are the UWB modules (positions from the range lines);
        ``meta["range_var"]`` the median range variance [m^2], ``meta["wheel_velocity_var"]`` the
        median wheel-velocity variance [(m/s)^2].

    Raises:
        DatasetFormatError: an unknown type, a wrong token count, a non-finite number, an anchor id
            whose position changes between lines, a wheel distance that changes or is not positive,
            time going backwards; each names file, line and column.
    """
    path = Path(input_path)
    gt_p = Path(gt_path) if gt_path is not None else path.with_name(path.name.replace("_Input", "_GT"))
    data = read_librsf(path)
    (rng, rl), (odo, ol) = data["range2"], data["odom2diff"]
    gt, gl = read_librsf(gt_p)["point2"]
    for arr, lines, p in ((rng, rl, path), (odo, ol, path), (gt, gl, gt_p)):
        back = np.flatnonzero(np.diff(arr[:, 0]) < 0) if len(arr) else []
        if len(back):
            raise DatasetFormatError(f"{where(p, lines[back[0] + 1], 2, 't')}: time goes backwards")
    ids, first = np.unique(rng[:, 5].astype(np.int64), return_index=True)
    xy = rng[first, 3:5]
    a_idx = np.searchsorted(ids, rng[:, 5].astype(np.int64))
    moved = np.flatnonzero(np.abs(rng[:, 3:5] - xy[a_idx]).max(1) > 1e-9)
    if len(moved):
        i = moved[0]
        raise DatasetFormatError(f"{where(path, rl[i], 5, 'anchor_x')}: anchor {int(rng[i, 5])} position "
                                 f"differs from its first line {rl[first[a_idx[i]]]}")
    if len(odo):
        b = odo[:, 4]
        bad = np.flatnonzero((b <= 0) | (b != b[0]))
        if len(bad):
            raise DatasetFormatError(f"{where(path, ol[bad[0]], 6, 'wheel_distance')}: wheel distance "
                                     f"{b[bad[0]]} (expected one positive value, {b[0]} first)")
    wheel_base = float(odo[0, 4]) if len(odo) else float("nan")
    odometry = Odometry(t=odo[:, 0], v=(odo[:, 1] + odo[:, 2]) / 2,
                        omega=(odo[:, 1] - odo[:, 2]) / wheel_base) if len(odo) else None
    anchors = PointSet(ids=ids, xy=xy)
    robot = RobotLog(
        name=name or path.stem.removesuffix("_Input"), odometry=odometry,
        ground_truth=PoseTrack(t=gt[:, 0], x=gt[:, 1], y=gt[:, 2], theta=np.full(len(gt), np.nan)),
        sightings=Sightings(t=rng[:, 0], landmark=a_idx, range=rng[:, 1], bearing=np.full(len(rng), np.nan)),
    )
    meta = {"source": "librsf", "wheel_base": wheel_base,
            "range_var": float(np.median(rng[:, 2])) if len(rng) else float("nan"),
            "wheel_velocity_var": float(np.median(odo[:, 5:7])) if len(odo) else float("nan")}
    return Dataset(name=robot.name, root=path.parent, robots=[robot], landmarks=anchors, anchors=anchors,
                   meta=meta, stats={})
