"""The sensor's sighting noise, fitted from MRCLAM sightings against the ground truth (issue 13, stage 8).

For each landmark sighting, the true range and bearing from the interpolated ground-truth pose to the
surveyed landmark give the residuals ``e_r = range - r_true`` and ``e_b = wrap(bearing - b_true)``; no
filter is involved. The noise model is the filter's, ``sigma_r(r) = sigma_range + sigma_range_per_m r``
and a constant ``sigma_bearing``, fitted robustly, since a few sightings are misread barcodes
(bearing residuals of radians):

- the sightings are cut into ``bins`` equal-count bins of true range; each bin gives its median true
  range ``r_k`` and the robust std of its range residuals ``s_k = 1.4826 MAD`` (about the bin's
  median, so a range bias is not counted as noise);
- ``(sigma_range, sigma_range_per_m)`` is the count-weighted least-squares line through the points
  ``(r_k, s_k)``; where its intercept is negative, it is clipped at 0 and the slope refitted through
  the origin;
- ``sigma_bearing`` is the robust std of all bearing residuals, pooled.

This is the noise of the sensor, for a filter that builds its map from the sightings (the per-robot
EKF-SLAM, ``MrclamConfig.slam``). The known-map filter's noise (``MrclamConfig.range_bearing``) is fitted
by its position RMSE instead (``ssavlad mrclam tune``) and absorbs the errors of its models.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..datasets.types import Dataset

__all__ = ["SightingResiduals", "SightingNoise", "sighting_residuals", "robust_std", "fit_noise_line",
           "fit_sighting_noise"]

MAD_TO_STD = 1.4826  # the std of a Gaussian per unit of its median absolute deviation


def robust_std(e: np.ndarray) -> float:
    """``1.4826 median |e - median(e)|``: the std of a Gaussian sample, unmoved by a few outliers.

    >>> robust_std(np.array([-1.0, 0.0, 1.0, 100.0]))
    1.4826
    """
    e = np.asarray(e, dtype=np.float64)
    if e.size == 0:
        return float("nan")
    return float(MAD_TO_STD * np.median(np.abs(e - np.median(e))))


@dataclass
class SightingResiduals:
    """Per sighting with ground truth (all (N,)): the true range (m), the range residual (m) and the
    wrapped bearing residual (rad); ``without_truth`` counts the sightings dropped for want of a
    ground-truth pose at their time, per robot."""

    true_range: np.ndarray
    range_residual: np.ndarray
    bearing_residual: np.ndarray
    without_truth: dict[str, int] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.true_range)


@dataclass
class SightingNoise:
    """The fitted noise, ``sigma_range + sigma_range_per_m r`` (m) and ``sigma_bearing`` (rad), with
    the bins it came from ((K,) median true range, robust std, count) and the sightings used."""

    sigma_range: float
    sigma_range_per_m: float
    sigma_bearing: float
    bin_range: np.ndarray
    bin_std: np.ndarray
    bin_count: np.ndarray
    sightings: int
    without_truth: dict[str, int] = field(default_factory=dict)

    def rounded(self, digits: int = 4) -> tuple[float, float, float]:
        """The three numbers to ``digits`` significant digits (as written to a config)."""
        return tuple(float(f"{v:.{digits}g}") for v in (self.sigma_range, self.sigma_range_per_m,
                                                         self.sigma_bearing))


def sighting_residuals(dataset: Dataset, max_gap: float = 0.5) -> SightingResiduals:
    """The residuals of every landmark sighting of every robot with ground truth (module docstring).

    Robots without ground truth or sightings contribute nothing; sightings outside the ground
    truth's span (or in a gap longer than ``max_gap`` s) are counted in ``without_truth``.
    """
    lm = np.asarray(dataset.landmarks.xy, dtype=np.float64)
    parts, dropped = [], {}
    for r in dataset.robots:  # the robots (5 in MRCLAM); each robot's sightings are vectorised
        s = r.sightings
        if s is None or len(s) == 0 or r.ground_truth is None:
            continue
        pose, ok = r.ground_truth.interp(s.t, max_gap=max_gap)
        dropped[r.name] = int((~ok).sum())
        d = lm[s.landmark[ok]] - pose[ok, :2]
        rt = np.hypot(d[:, 0], d[:, 1])
        eb = np.angle(np.exp(1j * (s.bearing[ok] - np.arctan2(d[:, 1], d[:, 0]) + pose[ok, 2])))
        parts.append((rt, s.range[ok] - rt, eb))
    if not parts:
        return SightingResiduals(np.zeros(0), np.zeros(0), np.zeros(0), dropped)
    rt, er, eb = (np.concatenate(c) for c in zip(*parts))
    return SightingResiduals(rt, er, eb, dropped)


def fit_noise_line(r: np.ndarray, s: np.ndarray, w: np.ndarray) -> tuple[float, float]:
    """The weighted least-squares line ``s ~ a + b r`` with ``a >= 0`` (clipped, then ``b`` through
    the origin), ``b >= 0``.

    >>> fit_noise_line(np.array([1.0, 2.0, 3.0]), np.array([0.15, 0.2, 0.25]), np.ones(3))
    (0.1, 0.05)
    >>> fit_noise_line(np.array([1.0, 2.0]), np.array([0.0, 0.2]), np.ones(2))  # intercept < 0
    (0.0, 0.08)
    """
    r, s, w = (np.asarray(v, dtype=np.float64) for v in (r, s, w))
    A = np.stack([np.ones_like(r), r], 1) * np.sqrt(w)[:, None]
    (a, b), *_ = np.linalg.lstsq(A, s * np.sqrt(w), rcond=None)
    if a < 0:
        a, b = 0.0, float(np.sum(w * r * s) / np.sum(w * r * r))
    return round(float(a), 12), round(float(max(b, 0.0)), 12)


def fit_sighting_noise(dataset: Dataset, bins: int = 8, min_per_bin: int = 20) -> SightingNoise:
    """Fit the sensor's sighting noise of ``dataset`` (module docstring).

    Args:
        dataset: an MRCLAM-style dataset (landmarks, and robots with sightings and ground truth).
        bins: equal-count bins of true range (fewer where there are fewer than
            ``bins * min_per_bin`` sightings, at least one).

    Raises:
        ValueError: fewer than ``min_per_bin`` sightings with ground truth (naming the dataset).
    """
    res = sighting_residuals(dataset)
    n = len(res)
    if n < min_per_bin:
        raise ValueError(f"{dataset.name}: {n} landmark sightings with ground truth "
                         f"({sum(res.without_truth.values())} without); the noise fit needs at least "
                         f"{min_per_bin}")
    k = max(1, min(int(bins), n // min_per_bin))
    order = np.argsort(res.true_range, kind="stable")
    groups = np.array_split(order, k)
    br = np.array([np.median(res.true_range[g]) for g in groups])
    bs = np.array([robust_std(res.range_residual[g]) for g in groups])
    bc = np.array([len(g) for g in groups])
    if k == 1:
        a, b = float(bs[0]), 0.0
    else:
        a, b = fit_noise_line(br, bs, bc)
    return SightingNoise(a, b, robust_std(res.bearing_residual), br, bs, bc, n, res.without_truth)
