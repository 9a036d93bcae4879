r"""Sweep, kind ``world``: the landmark sightings in EKF-SLAM, as the paper's Eq. 20 where the data
allows it, and their noise calibrated on the calibration traversals.

**Which observation** (``filter.landmarks.model``). ``pose`` is Eq. 20 (:class:`~ssavlad_torch.
observation.LandmarkPose`): the landmark's position in the robot frame and its orientation relative
to the robot, :math:`z = (R(\theta_r)^T (m_i - p_r), \theta_i - \theta_r)`. In EKF-SLAM the state
holds landmark positions only, so the landmark orientations :math:`\theta_i` come from the dataset
(a poster faces away from its wall: the floor plan gives it; its position stays unknown).
``range_bearing`` (:class:`~ssavlad_torch.observation.RangeBearing`) is used where the data gives
no relative orientation (MRCLAM's cylinders). ``auto`` (default) takes ``pose`` when every
landmark has an orientation and some sightings a relative orientation, else ``range_bearing``.

**The noise** is that of the sensor, range ``sigma_range``, bearing ``sigma_bearing`` and relative
orientation ``sigma_rel_theta``. Each one left null is calibrated by this rule: the root mean square
of its residual ``z - h(x_true, m_true)`` over every sighting of the calibration traversals (ground
truth poses interpolated at the sighting times, the surveyed landmark positions), about zero so
that a bias counts as noise. Eq. 20's position part is ``r (cos b, sin b)``; its covariance per
sighting is the polar one carried through that map,

.. math::  R_{xy} = J \operatorname{diag}(\sigma_r^2, \sigma_b^2) J^T, \quad
           J = \begin{pmatrix} \cos b & -r \sin b \\ \sin b & r \cos b \end{pmatrix},

with :math:`\sigma_\theta^2` for the orientation (uncorrelated with it).
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from ..datasets.types import Dataset, RobotLog, Sightings
from ..fusion import Stream
from ..geometry import wrap_angle_np
from ..observation import LandmarkPose, RangeBearing
from .sweep_config import LandmarkFilterSpec

__all__ = ["landmark_model_kind", "sighting_residuals", "calibrate_sighting_noise", "sighting_covariances",
           "landmark_stream"]

_MIN_CAL = 10  # fewest calibration sightings a calibrated sigma is computed from


def landmark_model_kind(ds: Dataset, spec: LandmarkFilterSpec) -> Literal["pose", "range_bearing"]:
    """``spec.model``, with ``auto`` resolved: ``pose`` (Eq. 20) when every landmark has an
    orientation and some sighting a relative orientation, else ``range_bearing``. ``pose`` asked
    for on data without those is an error naming what is missing."""
    has_theta = len(ds.landmarks) > 0 and bool(np.isfinite(ds.landmarks.theta).all())
    has_rel = any(r.sightings is not None and bool(np.isfinite(r.sightings.rel_theta).any())
                  for r in ds.robots)
    if spec.model == "auto":
        return "pose" if has_theta and has_rel else "range_bearing"
    if spec.model == "pose" and not (has_theta and has_rel):
        what = "landmark orientations (landmarks theta)" if not has_theta else "relative orientations"
        raise ValueError(f"filter.landmarks.model: 'pose' (Eq. 20) needs {what}; {ds.name} has none "
                         f"(use 'range_bearing' or 'auto')")
    return spec.model


def sighting_residuals(run: RobotLog, landmarks_xy: np.ndarray, landmarks_theta: np.ndarray
                       ) -> np.ndarray:
    """Residuals (E, 3) of range (m), bearing and relative orientation (rad, wrapped) of a run's
    sightings against its ground truth and the true landmark poses; sightings without ground truth
    are left out, a missing relative orientation is NaN.

    >>> from ssavlad_torch.datasets.types import PoseTrack
    >>> gt = PoseTrack(t=np.array([0.0, 0.5]), x=np.zeros(2), y=np.zeros(2), theta=np.zeros(2))
    >>> s = Sightings(t=np.array([0.25]), landmark=np.array([0]), range=np.array([2.1]),
    ...               bearing=np.array([0.0]), rel_theta=np.array([3.0]))
    >>> run = RobotLog(name="cal0", ground_truth=gt, sightings=s)
    >>> sighting_residuals(run, np.array([[2.0, 0.0]]), np.array([np.pi])).round(4)
    array([[ 0.1   ,  0.    , -0.1416]])
    """
    s = run.sightings
    if s is None or len(s) == 0 or run.ground_truth is None:
        return np.zeros((0, 3))
    pose, ok = run.ground_truth.interp(s.t)
    lm = s.landmark[ok]
    d = landmarks_xy[lm] - pose[ok, :2]
    r_true = np.hypot(d[:, 0], d[:, 1])
    b_true = np.arctan2(d[:, 1], d[:, 0]) - pose[ok, 2]
    th_true = landmarks_theta[lm] - pose[ok, 2]
    return np.stack([s.range[ok] - r_true, wrap_angle_np(s.bearing[ok] - b_true),
                     wrap_angle_np(s.rel_theta[ok] - th_true)], 1)


def calibrate_sighting_noise(runs: list[RobotLog], ds: Dataset, spec: LandmarkFilterSpec,
                             fallback: list[RobotLog] | None = None) -> dict:
    """The sighting noise: each of ``sigma_range``, ``sigma_bearing``, ``sigma_rel_theta`` as set in
    ``spec``, or, when null, the root mean square of its residual (:func:`sighting_residuals`) over
    ``runs`` (the calibration traversals). When these hold fewer than 10 sightings, the
    ``fallback`` runs (the database traversal, with ground truth) are added, and the source says
    so. Returns the three sigmas, their sources and the number of residuals each came from."""
    e = _residuals(runs, ds)
    if fallback and len(e) < _MIN_CAL:
        runs = [*runs, *(r for r in fallback if r not in runs)]
        e = _residuals(runs, ds)
    out: dict = {}
    for j, key in enumerate(("sigma_range", "sigma_bearing", "sigma_rel_theta")):
        given = getattr(spec, key)
        if given is not None:
            out[key], out[f"{key}_source"] = float(given), "config"
            continue
        col = e[:, j][np.isfinite(e[:, j])]
        if key == "sigma_rel_theta" and col.size == 0:
            out[key], out[f"{key}_source"] = math.nan, "none in the data"
            continue
        if col.size < _MIN_CAL:
            raise ValueError(f"filter.landmarks.{key} is null (calibrate) but the calibration traversals "
                             f"{[r.name for r in runs]} have {col.size} usable sightings (need {_MIN_CAL}); "
                             f"set filter.landmarks.{key}")
        out[key] = float(np.sqrt(np.mean(col**2)))
        out[f"{key}_source"] = f"calibrated on {[r.name for r in runs]}"
        out[f"{key}_n"] = int(col.size)
    return out


def _residuals(runs: list[RobotLog], ds: Dataset) -> np.ndarray:
    res = [sighting_residuals(r, ds.landmarks.xy, ds.landmarks.theta) for r in runs]
    return np.concatenate(res) if res else np.zeros((0, 3))


def sighting_covariances(s: Sightings, kind: str, sigma_range: float, sigma_bearing: float,
                         sigma_rel_theta: float = math.nan) -> np.ndarray:
    """Per-sighting R: (E, 2, 2) ``diag(sr^2, sb^2)`` for range-bearing; (E, 3, 3) for Eq. 20, the
    polar noise carried to ``r (cos b, sin b)`` at the measured range and bearing, then ``st^2``.

    >>> s = Sightings(t=np.zeros(1), landmark=np.zeros(1, int), range=np.array([2.0]),
    ...               bearing=np.array([np.pi / 2]))
    >>> sighting_covariances(s, "pose", 0.1, 0.05, 0.2)[0].round(6) + 0.0  # along y: sr^2; across: (r sb)^2
    array([[0.01, 0.  , 0.  ],
           [0.  , 0.01, 0.  ],
           [0.  , 0.  , 0.04]])
    """
    E = len(s)
    if kind == "range_bearing":
        return np.broadcast_to(np.diag([sigma_range**2, sigma_bearing**2]), (E, 2, 2)).copy()
    c, sn, r = np.cos(s.bearing), np.sin(s.bearing), s.range
    J = np.stack([np.stack([c, -r * sn], -1), np.stack([sn, r * c], -1)], 1)  # (E, 2, 2)
    R = np.zeros((E, 3, 3))
    R[:, :2, :2] = J @ np.diag([sigma_range**2, sigma_bearing**2]) @ J.transpose(0, 2, 1)
    R[:, 2, 2] = sigma_rel_theta**2 if math.isfinite(sigma_rel_theta) else 1.0  # unused where NaN
    return R


def landmark_stream(queries: list[RobotLog], cal: list[RobotLog], ds: Dataset, spec: LandmarkFilterSpec,
                    fallback: list[RobotLog] | None = None) -> tuple[Stream | None, dict]:
    """The query traversals' landmark stream for EKF-SLAM (Eq. 20 or range-bearing, see the module
    docstring) with its per-sighting R calibrated on ``cal`` (plus ``fallback``, the database
    traversal, when ``cal`` has too few sightings), and what was chosen (model, sigmas, sources).
    None when landmarks are off or the dataset has none."""
    if not spec.enabled or not len(ds.landmarks):
        return None, {"model": "off"}
    kind = landmark_model_kind(ds, spec)
    noise = calibrate_sighting_noise(cal, ds, spec, fallback)
    if kind == "pose" and not math.isfinite(noise["sigma_rel_theta"]):
        raise ValueError("filter.landmarks: Eq. 20 needs sigma_rel_theta; the calibration traversals give "
                         "no relative orientation (set it)")
    empty = Sightings(t=np.zeros(0), landmark=np.zeros(0, np.int64), range=np.zeros(0), bearing=np.zeros(0))
    sights = [q.sightings if q.sightings is not None else empty for q in queries]
    R = [sighting_covariances(s, kind, noise["sigma_range"], noise["sigma_bearing"], noise["sigma_rel_theta"])
         for s in sights]
    model = (LandmarkPose(None, landmark_theta=ds.landmarks.theta.copy()) if kind == "pose"
             else RangeBearing(None))
    stream = Stream.from_sightings("landmarks", sights, model, R, gate=spec.gate)
    return stream, {"model": kind, **noise}
