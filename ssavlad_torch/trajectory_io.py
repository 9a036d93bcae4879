r"""Planar trajectories in the TUM and KITTI text formats (what ``evo_ape`` / ``evo_traj`` read).

A planar pose :math:`(x, y, \theta)` is the 3-D pose at height 0 rotated by :math:`\theta` about z:

- **TUM**: one line per pose, ``t x y z qx qy qz qw`` (seconds, metres, a unit quaternion, scalar
  last): ``z = qx = qy = 0``, ``qz = sin(theta / 2)``, ``qw = cos(theta / 2)``.
- **KITTI**: one line per pose, the first three rows of the 4x4 pose matrix, row-major:
  ``cos -sin 0 x  sin cos 0 y  0 0 1 0``. KITTI files carry no timestamps; two KITTI files are
  compared row by row.

Numbers are written with ``repr`` (shortest round-trip form), so reading a file back gives the
same float64 values. Shapes: N poses.

>>> import numpy as np, io
>>> tum_lines(np.array([0.5]), np.array([[1.0, 2.0, 0.0]]))
['0.5 1.0 2.0 0.0 0.0 0.0 0.0 1.0']
>>> kitti_lines(np.array([[1.0, 2.0, 0.0]]))
['1.0 -0.0 0.0 1.0 0.0 1.0 0.0 2.0 0.0 0.0 1.0 0.0']
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ._io import atomic_write_text
from .datasets._csv import DatasetFormatError

__all__ = ["tum_lines", "kitti_lines", "write_tum", "write_kitti", "read_tum", "read_kitti"]


def _check_poses(poses: np.ndarray, name: str = "poses") -> np.ndarray:
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (N, 3) of x, y, theta, got {p.shape}")
    bad = np.flatnonzero(~np.isfinite(p).all(1))
    if len(bad):
        raise ValueError(f"{name}[{int(bad[0])}]: not finite ({len(bad)} such poses): {p[bad[0]].tolist()}")
    return p


def tum_lines(t: np.ndarray, poses: np.ndarray) -> list[str]:
    """TUM lines ``t x y z qx qy qz qw`` of times (N,) and planar poses (N, 3)."""
    p = _check_poses(poses)
    t = np.asarray(t, dtype=np.float64)
    if t.shape != (len(p),) or not np.isfinite(t).all():
        raise ValueError(f"t: expected {len(p)} finite times, got shape {t.shape}")
    h = p[:, 2] / 2
    cols = np.stack([t, p[:, 0], p[:, 1], np.zeros_like(t), np.zeros_like(t), np.zeros_like(t),
                     np.sin(h), np.cos(h)], 1)
    return [" ".join(repr(float(v)) for v in row) for row in cols]


def kitti_lines(poses: np.ndarray) -> list[str]:
    """KITTI lines (the 3x4 ``[R | t]``, row-major) of planar poses (N, 3)."""
    p = _check_poses(poses)
    c, s, z, o = np.cos(p[:, 2]), np.sin(p[:, 2]), np.zeros(len(p)), np.ones(len(p))
    cols = np.stack([c, -s, z, p[:, 0], s, c, z, p[:, 1], z, z, o, z], 1)
    return [" ".join(repr(float(v)) for v in row) for row in cols]


def write_tum(path: str | os.PathLike, t: np.ndarray, poses: np.ndarray) -> None:
    """Write a TUM trajectory file atomically (see the module docstring)."""
    atomic_write_text(path, "".join(line + "\n" for line in tum_lines(t, poses)))


def write_kitti(path: str | os.PathLike, poses: np.ndarray) -> None:
    """Write a KITTI pose file atomically (see the module docstring)."""
    atomic_write_text(path, "".join(line + "\n" for line in kitti_lines(poses)))


def _read_numbers(path: Path, width: int) -> np.ndarray:
    rows = []
    for i, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        f = line.replace(",", " ").split()
        if len(f) != width:
            raise DatasetFormatError(f"{path}: line {i}: expected {width} numbers, got {len(f)}")
        try:
            rows.append([float(v) for v in f])
        except ValueError:
            raise DatasetFormatError(f"{path}: line {i}: not a number in {line!r}") from None
    return np.asarray(rows, dtype=np.float64).reshape(-1, width)


def read_tum(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Times (N,) and planar poses (N, 3) of a TUM file (the heading from the quaternion's yaw)."""
    a = _read_numbers(Path(path), 8)
    qx, qy, qz, qw = a[:, 4], a[:, 5], a[:, 6], a[:, 7]
    yaw = np.arctan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy**2 + qz**2))
    return a[:, 0], np.stack([a[:, 1], a[:, 2], yaw], 1)


def read_kitti(path: str | os.PathLike) -> np.ndarray:
    """Planar poses (N, 3) of a KITTI file (the heading from the rotation's first column)."""
    a = _read_numbers(Path(path), 12)
    return np.stack([a[:, 3], a[:, 7], np.arctan2(a[:, 4], a[:, 0])], 1)
