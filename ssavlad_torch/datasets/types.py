"""Dataset types: the in-memory structures shared by every dataset loader (the on-disk format,
MRCLAM, Corridor, the synthetic world, image folders with poses).

Everything is plain NumPy, float64 for times and metric quantities, one object per robot run
("traversal"). Units: metres, radians, seconds; angles counter-clockwise, wrapped to (-pi, pi].
Indices (``landmark``, ``anchor``) are 0-based positions into :class:`Dataset.landmarks` /
:class:`Dataset.anchors`, never raw ids from the source files (those are kept in ``.ids``).
Tensors are made from these at the point of computation (``torch.as_tensor``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "Odometry",
    "PoseTrack",
    "Sightings",
    "RobotSightings",
    "Beacons",
    "Frames",
    "RobotLog",
    "PointSet",
    "Dataset",
]


def _f64(a: Any) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(a, dtype=np.float64))


def _check_lengths(cls: str, **arrays: np.ndarray) -> None:
    n = {k: len(v) for k, v in arrays.items()}
    if len(set(n.values())) > 1:
        raise ValueError(f"{cls}: columns differ in length: {n}")


@dataclass
class Odometry:
    """Velocity commands, time-ordered. ``v[i]``, ``omega[i]`` hold from ``t[i]`` to ``t[i+1]``.

    Shapes: all (N,). ``v`` in m/s (forward), ``omega`` in rad/s (counter-clockwise).
    Wheel travels for the differential-drive model follow as
    ``S = v dt``, ``dtheta = omega dt``, ``S_L = S - b dtheta / 2``, ``S_R = S + b dtheta / 2``.
    """

    t: np.ndarray
    v: np.ndarray
    omega: np.ndarray

    def __post_init__(self) -> None:
        self.t, self.v, self.omega = _f64(self.t), _f64(self.v), _f64(self.omega)
        _check_lengths("Odometry", t=self.t, v=self.v, omega=self.omega)

    def __len__(self) -> int:
        return len(self.t)

    def moving(self) -> np.ndarray:
        """(N,) bool: a motion is commanded from ``t[i]`` (``v != 0`` or ``omega != 0``).

        >>> Odometry(t=[0, 1, 2], v=[0, 0.1, 0], omega=[0, 0, -0.2]).moving().tolist()
        [False, True, True]
        """
        return (self.v != 0) | (self.omega != 0)


@dataclass
class PoseTrack:
    """Poses over time (ground truth or an estimate). Shapes: all (N,)."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    theta: np.ndarray

    def __post_init__(self) -> None:
        self.t, self.x, self.y, self.theta = (_f64(a) for a in (self.t, self.x, self.y, self.theta))
        _check_lengths("PoseTrack", t=self.t, x=self.x, y=self.y, theta=self.theta)

    def __len__(self) -> int:
        return len(self.t)

    @property
    def xy(self) -> np.ndarray:
        """(N, 2)."""
        return np.stack([self.x, self.y], axis=1)

    def interp(self, tq: np.ndarray, max_gap: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
        """Interpolate the pose at query times.

        Positions are interpolated linearly, the heading along the shortest arc. A query time
        outside ``[t[0], t[-1]]`` or inside a gap longer than ``max_gap`` seconds between samples
        has no ground truth: it is marked invalid (``valid=False``) and its pose is NaN.

        Args:
            tq: (M,) query times.
            max_gap: the longest gap (s) between samples that is interpolated across.

        Returns:
            pose (M, 3) as (x, y, theta) and valid (M,) bool.
        """
        tq = _f64(tq)
        out = np.full((len(tq), 3), np.nan)
        if len(self.t) == 0:
            return out, np.zeros(len(tq), bool)
        j = np.searchsorted(self.t, tq, side="right")
        lo = np.clip(j - 1, 0, len(self.t) - 1)
        hi = np.clip(j, 0, len(self.t) - 1)
        inside = (tq >= self.t[0]) & (tq <= self.t[-1])
        gap = self.t[hi] - self.t[lo]
        valid = inside & (gap <= max_gap)
        span = np.where(gap > 0, gap, 1.0)
        a = np.where(gap > 0, (tq - self.t[lo]) / span, 0.0)
        out[:, 0] = self.x[lo] + a * (self.x[hi] - self.x[lo])
        out[:, 1] = self.y[lo] + a * (self.y[hi] - self.y[lo])
        dth = np.angle(np.exp(1j * (self.theta[hi] - self.theta[lo])))
        out[:, 2] = np.angle(np.exp(1j * (self.theta[lo] + a * dth)))
        out[~valid] = np.nan
        return out, valid


@dataclass
class Sightings:
    """Landmark observations from the robot, time-ordered. Shapes: all (N,).

    ``range`` (m) and ``bearing`` (rad, in the robot frame, counter-clockwise from its heading).
    ``rel_theta`` is the landmark's orientation relative to the robot heading (Eq. 20's
    ``theta_i - theta_r``), NaN where the sensor does not give it (MRCLAM's cylinders).
    """

    t: np.ndarray
    landmark: np.ndarray
    range: np.ndarray
    bearing: np.ndarray
    rel_theta: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.t, self.range, self.bearing = _f64(self.t), _f64(self.range), _f64(self.bearing)
        self.landmark = np.asarray(self.landmark, dtype=np.int64)
        if self.rel_theta is None:
            self.rel_theta = np.full(len(self.t), np.nan)
        self.rel_theta = _f64(self.rel_theta)
        _check_lengths(
            "Sightings", t=self.t, landmark=self.landmark, range=self.range,
            bearing=self.bearing, rel_theta=self.rel_theta,
        )

    def __len__(self) -> int:
        return len(self.t)


@dataclass
class RobotSightings:
    """Sightings of other robots (MRCLAM's cooperative measurements), time-ordered. Shapes: all (N,).

    ``subject`` is the sighted robot's subject number in the source (MRCLAM's ``Barcodes.dat``);
    :attr:`Dataset.meta` ``["robot_subjects"]`` maps it to a :class:`RobotLog` name (a name, not an
    index, so that a subset of the robots keeps the meaning). ``range`` (m) and ``bearing`` (rad, in
    the sighting robot's frame) of the sighted robot's position.
    """

    t: np.ndarray
    subject: np.ndarray
    range: np.ndarray
    bearing: np.ndarray

    def __post_init__(self) -> None:
        self.t, self.range, self.bearing = _f64(self.t), _f64(self.range), _f64(self.bearing)
        self.subject = np.asarray(self.subject, dtype=np.int64)
        _check_lengths("RobotSightings", t=self.t, subject=self.subject, range=self.range,
                       bearing=self.bearing)

    def __len__(self) -> int:
        return len(self.t)


@dataclass
class Beacons:
    """WSN beacons received by the robot, time-ordered. Shapes: all (N,). ``rssi`` in dBm."""

    t: np.ndarray
    anchor: np.ndarray
    rssi: np.ndarray

    def __post_init__(self) -> None:
        self.t, self.rssi = _f64(self.t), _f64(self.rssi)
        self.anchor = np.asarray(self.anchor, dtype=np.int64)
        _check_lengths("Beacons", t=self.t, anchor=self.anchor, rssi=self.rssi)

    def __len__(self) -> int:
        return len(self.t)


@dataclass
class Frames:
    """Camera frames, time-ordered within a run. Shapes: all (N,).

    ``image`` holds absolute paths. ``x``, ``y``, ``theta`` are the camera poses, NaN where unknown
    (Corridor has correspondences, not poses). ``traversal`` labels each frame ``"db"``, ``"query"``
    or ``"train"``.
    """

    t: np.ndarray
    image: list[str]
    x: np.ndarray
    y: np.ndarray
    theta: np.ndarray
    traversal: list[str]
    frame: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.t, self.x, self.y, self.theta = (_f64(a) for a in (self.t, self.x, self.y, self.theta))
        self.image = [str(p) for p in self.image]
        self.traversal = [str(s) for s in self.traversal]
        if self.frame is None:
            self.frame = np.arange(len(self.t), dtype=np.int64)
        self.frame = np.asarray(self.frame, dtype=np.int64)
        _check_lengths(
            "Frames", t=self.t, image=self.image, x=self.x, y=self.y, theta=self.theta,
            traversal=self.traversal, frame=self.frame,
        )

    def __len__(self) -> int:
        return len(self.t)

    @property
    def pose(self) -> np.ndarray:
        """(N, 3) as (x, y, theta)."""
        return np.stack([self.x, self.y, self.theta], axis=1)

    def select(self, keep: np.ndarray) -> "Frames":
        """The frames where the boolean (N,) ``keep`` is True (or at the given indices)."""
        idx = np.flatnonzero(keep) if np.asarray(keep).dtype == bool else np.asarray(keep)
        return Frames(
            t=self.t[idx], image=[self.image[i] for i in idx], x=self.x[idx], y=self.y[idx],
            theta=self.theta[idx], traversal=[self.traversal[i] for i in idx], frame=self.frame[idx],
        )


@dataclass
class RobotLog:
    """Everything one robot run recorded. Any stream may be ``None`` when the source lacks it."""

    name: str
    odometry: Odometry | None = None
    ground_truth: PoseTrack | None = None
    sightings: Sightings | None = None
    beacons: Beacons | None = None
    frames: Frames | None = None
    robot_sightings: RobotSightings | None = None


@dataclass
class PointSet:
    """Named points in the world frame: landmarks or WSN anchors.

    ``ids`` (L,) are the source's identifiers (MRCLAM subject numbers, poster numbers);
    ``xy`` (L, 2); ``theta`` (L,) the facing direction, NaN where a point has none.
    """

    ids: np.ndarray
    xy: np.ndarray
    theta: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.ids = np.asarray(self.ids, dtype=np.int64)
        self.xy = _f64(self.xy).reshape(-1, 2)
        if self.theta is None:
            self.theta = np.full(len(self.ids), np.nan)
        self.theta = _f64(self.theta)
        _check_lengths("PointSet", ids=self.ids, xy=self.xy, theta=self.theta)

    def __len__(self) -> int:
        return len(self.ids)

    def index_of(self) -> dict[int, int]:
        """Map from source id to 0-based index."""
        return {int(i): k for k, i in enumerate(self.ids)}


@dataclass
class Dataset:
    """A loaded dataset: robot runs plus the fixed world.

    Attributes:
        name: a short name (``"Dataset6"``, ``"corridor"``, ``"world_small"``).
        root: the folder it was read from.
        robots: one :class:`RobotLog` per run.
        landmarks: landmark positions (may be empty).
        anchors: WSN anchor positions (may be empty).
        correspondences: for datasets whose ground truth is frame correspondences (Corridor): for
            each query frame index, the database frame indices that show the same place.
        meta: units, wheel base, camera intrinsics, seed, generator config, provenance.
        stats: what the loader dropped or repaired, with counts (e.g. ``dropped_robot_sightings``).
    """

    name: str
    root: Path
    robots: list[RobotLog]
    landmarks: PointSet = field(default_factory=lambda: PointSet(np.zeros(0), np.zeros((0, 2))))
    anchors: PointSet = field(default_factory=lambda: PointSet(np.zeros(0), np.zeros((0, 2))))
    correspondences: list[list[int]] | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    stats: dict[str, int] = field(default_factory=dict)

    def robot(self, name: str) -> RobotLog:
        for r in self.robots:
            if r.name == name:
                return r
        raise KeyError(f"{self.name}: no robot {name!r}; have {[r.name for r in self.robots]}")
