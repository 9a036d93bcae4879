"""Loader of the position-annotated BLE tracks (Danis et al. 2021, ``../shared/data/ble_tracks``):
12 fixed receivers (the anchor nodes) hear one moving beacon; a camera gives its position.

``cnf/tetam.dev``: lines ``Dongles:{JSON}`` and ``Beacons:{JSON}``, the JSON mapping a MAC to
``[[x, y, z], colour, name]``. ``trk/*_all_sensors.mbd``: one packet per line,
``timestamp [s], receiver MAC, beacon MAC, RSSI [dBm], x, y, z [m], 9 orientation numbers``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from ._csv import DatasetFormatError, where
from ._lines import number, read_lines
from .types import Beacons, Dataset, PointSet, PoseTrack, RobotLog

__all__ = ["load_ble_tracks", "read_dongles"]

_N_FIELDS = 16
_RESORT_TOL = 1e-3  # s: packets logged out of order by less than this are re-sorted (counted)


def read_dongles(path: str | os.PathLike) -> tuple[PointSet, list[str], list[str]]:
    """The receivers of ``tetam.dev``: ``(anchors, receiver MACs, beacon MACs)``; anchor ids are
    0..11 in file order, ``anchors.xy`` their x, y. Malformed JSON names the line and column."""
    path = Path(path)
    blocks: dict[str, tuple[int, dict]] = {}
    for ln, text in enumerate(read_lines(path), start=1):
        if not text.strip():
            continue
        key, sep, rest = text.partition(":")
        if not sep:
            raise DatasetFormatError(f"{where(path, ln)}: expected 'Name:{{JSON}}', got {text[:40]!r}")
        try:
            blocks[key.strip()] = (ln, json.loads(rest))
        except json.JSONDecodeError as e:
            col = len(key) + 1 + e.colno
            raise DatasetFormatError(f"{where(path, ln, col)}: invalid JSON: {e.msg}") from None
    if "Dongles" not in blocks:
        raise DatasetFormatError(f"{path}: no 'Dongles:' line (the receiver table)")
    ln, dongles = blocks["Dongles"]
    macs, xy = [], []
    for mac, entry in dongles.items():
        try:
            x, y = float(entry[0][0]), float(entry[0][1])
        except (TypeError, ValueError, IndexError):
            raise DatasetFormatError(f"{where(path, ln)}: receiver {mac}: expected [[x, y, z], ...], "
                                     f"got {entry!r}") from None
        macs.append(mac.lower())
        xy.append([x, y])
    xy_a = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    bad = np.flatnonzero(~np.isfinite(xy_a).all(1))
    if len(bad):
        raise DatasetFormatError(f"{where(path, ln)}: receiver {macs[bad[0]]}: position is not finite")
    beacons = [m.lower() for m in blocks.get("Beacons", (0, {}))[1]]
    return PointSet(ids=np.arange(len(macs)), xy=xy_a), macs, beacons


def load_ble_tracks(tracks: Sequence[str | os.PathLike],
                    dev_path: str | os.PathLike | None = None) -> Dataset:
    """Load BLE tracks: one robot run per track file (named by the file's stem without
    ``_all_sensors``).

    Args:
        tracks: the ``*.mbd`` files.
        dev_path: the receiver table (default: ``../cnf/tetam.dev`` from the first track's folder).

    Returns:
        A :class:`Dataset`: per track ``beacons`` (t, receiver index, rssi) and ``ground_truth``
        (the beacon's camera position x, y at each packet; theta NaN: the tracks carry no heading
        in the plane we use); ``anchors`` the receivers. ``stats["other_beacon_packets"]`` counts
        packets of a beacon MAC not in ``Beacons:`` or with RSS >= 0 dBm (a logging glitch;
        dropped), ``stats["resorted_packets"]`` the
        packets logged out of time order by under 1 ms (the logger's clock rounding; re-sorted).

    Raises:
        DatasetFormatError: a receiver MAC missing from the table, a non-finite RSS or position,
            a wrong field count, time going backwards by more than 1 ms; each names file, line and column.
    """
    tracks = [Path(p) for p in tracks]
    if not tracks:
        raise DatasetFormatError("load_ble_tracks: no track files given")
    dev = Path(dev_path) if dev_path is not None else tracks[0].parent.parent / "cnf" / "tetam.dev"
    anchors, macs, beacon_macs = read_dongles(dev)
    index = {m: i for i, m in enumerate(macs)}
    robots, dropped, resorted = [], 0, 0
    for p in tracks:
        robot, n_drop, n_sort = _read_track(p, index, set(beacon_macs))
        robots.append(robot)
        dropped, resorted = dropped + n_drop, resorted + n_sort
    return Dataset(name="ble_tracks", root=dev.parent.parent, robots=robots, anchors=anchors,
                   meta={"source": "ble_tracks", "receiver_macs": macs},
                   stats={"other_beacon_packets": dropped, "resorted_packets": resorted})


def _read_track(path: Path, index: dict[str, int], beacons: set[str]) -> tuple[RobotLog, int, int]:
    t, a, rssi, xy = [], [], [], []
    dropped = resorted = 0
    for ln, text in enumerate(read_lines(path), start=1):
        if not text.strip() or text.lstrip().startswith("#"):
            continue
        f = text.split(",")
        if len(f) != _N_FIELDS:
            raise DatasetFormatError(f"{where(path, ln)}: expected {_N_FIELDS} comma-separated fields, "
                                     f"got {len(f)}")
        if beacons and f[2].strip().lower() not in beacons:
            dropped += 1
            continue
        mac = f[1].strip().lower()
        if mac not in index:
            raise DatasetFormatError(f"{where(path, ln, 2, 'receiver')}: receiver {mac!r} is not in the "
                                     "receiver table (tetam.dev)")
        r = number(f[3], path, ln, 4, "rssi")
        if r >= 0.0:  # a positive dBm reading from a BLE receiver is a logging glitch
            dropped += 1
            continue
        t.append(number(f[0], path, ln, 1, "timestamp"))
        a.append(index[mac])
        rssi.append(r)
        xy.append((number(f[4], path, ln, 5, "x"), number(f[5], path, ln, 6, "y")))
        if len(t) > 1 and t[-1] < t[-2]:
            if t[-2] - t[-1] > _RESORT_TOL:
                raise DatasetFormatError(f"{where(path, ln, 1, 'timestamp')}: time goes backwards "
                                         f"by {t[-2] - t[-1]:.3g} s")
            resorted += 1
    xy_a = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    t_a = np.asarray(t)
    order = np.argsort(t_a, kind="stable")  # the counted sub-millisecond reorderings
    t_a, xy_a, a, rssi = t_a[order], xy_a[order], np.asarray(a)[order], np.asarray(rssi)[order]
    name = path.stem.removesuffix("_all_sensors")
    gt = PoseTrack(t=t_a, x=xy_a[:, 0], y=xy_a[:, 1], theta=np.full(len(t_a), np.nan))
    beacons = Beacons(t=t_a, anchor=a, rssi=rssi)
    return RobotLog(name=name, ground_truth=gt, beacons=beacons), dropped, resorted
