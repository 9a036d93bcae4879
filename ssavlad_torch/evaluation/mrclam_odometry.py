"""A fleet calibration of MRCLAM's commanded odometry against the ground truth (issue 13, stage 6).

MRCLAM's odometry is the robots' velocity *commands*; the robots follow them only roughly. Over
windows of ``window`` seconds (2 s) the commanded travel ``S = sum v dt`` and turn
``W = sum omega dt`` (each message's ``dt`` capped at ``max_dt``, 0.1 s, as the gaps in the
commands are) are set against the ground truth's displacement ``D`` (the chord between the
window's ends) and heading change ``H``, and three numbers are fitted by linear least squares,
pooled over all robots (one calibration for the fleet, :class:`~.mrclam.OdometryConfig`):

- the speed scale ``s_v = sum D S / sum S^2`` over the windows that move (``S > min_travel``);
- the turn-rate scale and bias ``(s_w, b_w)`` from ``H ~ s_w W + b_w M``, where ``M`` is the time
  in the window during which a motion is commanded (``v != 0`` or ``omega != 0``): the bias is
  applied only to those messages, so that is the model fitted. (The diagnostic
  ``eval/mrclam_odometry_scale.py`` regresses on the window's length instead, ``bias_time="window"``,
  as its table in docs/results.md was made.)

The chord ``D`` is shorter than the travelled arc when the robot turns within a window
(``D = S sinc(H / 2)``), so ``s_v`` is biased low by about ``H^2 / 24`` (0.7 % at 0.4 rad per
window); the fit keeps the chord, as the stage-6 rule names it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from ..datasets.types import Dataset, Odometry, PoseTrack
from .mrclam import OdometryConfig

__all__ = ["OdometryWindows", "OdometryCalibration", "odometry_windows", "fit_windows",
           "fit_odometry_calibration"]


@dataclass
class OdometryWindows:
    """Per window (all (N,)): commanded travel ``travel`` (m), turn ``turn`` (rad) and time with a
    motion commanded ``moving_time`` (s); the ground truth's chord ``displacement`` (m) and heading
    change ``heading_change`` (rad); ``duration`` (s) the window length."""

    travel: np.ndarray
    turn: np.ndarray
    moving_time: np.ndarray
    displacement: np.ndarray
    heading_change: np.ndarray
    duration: float

    def __len__(self) -> int:
        return len(self.travel)

    def part(self, sl: slice) -> OdometryWindows:
        return OdometryWindows(self.travel[sl], self.turn[sl], self.moving_time[sl], self.displacement[sl],
                               self.heading_change[sl], self.duration)

    @staticmethod
    def concat(parts: list[OdometryWindows]) -> OdometryWindows:
        cat = [np.concatenate([getattr(p, k) for p in parts]) for k in
               ("travel", "turn", "moving_time", "displacement", "heading_change")]
        return OdometryWindows(*cat, duration=parts[0].duration)


@dataclass
class OdometryCalibration:
    """The fitted fleet calibration and its diagnostics: the heading residual std per window before
    (``H - W``) and after (``H - s_w W - b_w M``), the window counts, the robots used and skipped."""

    v_scale: float
    omega_scale: float
    omega_bias: float
    residual_std_before: float
    residual_std_after: float
    windows: int
    moving_windows: int
    robots: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)

    def config(self, digits: int | None = None) -> OdometryConfig:
        """The :class:`~.mrclam.OdometryConfig` (rounded to ``digits`` significant digits if given)."""
        vals = [self.v_scale, self.omega_scale, self.omega_bias]
        if digits is not None:
            vals = [float(f"{v:.{digits}g}") for v in vals]
        return OdometryConfig(*vals)


def _cumulative(t: np.ndarray, rate: np.ndarray, dt: np.ndarray, at: np.ndarray) -> np.ndarray:
    """``sum rate dt`` from ``t[0]`` to the times ``at``, linear within a message's interval."""
    tt = np.append(t, t[-1] + dt[-1])
    return np.interp(at, tt, np.concatenate([[0.0], np.cumsum(rate * dt)]))


def odometry_windows(od: Odometry, truth: PoseTrack, window: float = 2.0,
                     max_dt: float = 0.1) -> OdometryWindows | None:
    """One robot's windows of ``window`` s over its overlap of commands and ground truth (None if
    the overlap holds no whole window).

    >>> t = np.arange(0, 10, 0.01)
    >>> od = Odometry(t, np.full_like(t, 0.2), np.zeros_like(t))
    >>> gt = PoseTrack(t, 0.1 * t, np.zeros_like(t), np.zeros_like(t))
    >>> w = odometry_windows(od, gt)
    >>> len(w), round(float(w.displacement[0] / w.travel[0]), 6)
    (4, 0.5)
    """
    if len(od.t) < 2 or len(truth.t) < 2:
        return None
    edges = np.arange(max(od.t[0], truth.t[0]), min(od.t[-1], truth.t[-1]), window)
    if len(edges) < 2:
        return None
    dt = np.minimum(np.diff(np.append(od.t, od.t[-1])), max_dt)
    moving = od.moving().astype(np.float64)
    S, W, M = (np.diff(_cumulative(od.t, r, dt, edges)) for r in (od.v, od.omega, moving))
    gx, gy = np.interp(edges, truth.t, truth.x), np.interp(edges, truth.t, truth.y)
    gth = np.interp(edges, truth.t, np.unwrap(truth.theta))
    return OdometryWindows(S, W, M, np.hypot(np.diff(gx), np.diff(gy)), np.diff(gth), float(window))


def fit_windows(w: OdometryWindows, min_travel: float = 0.05,
                bias_time: Literal["moving", "window"] = "moving") -> tuple[float, ...]:
    """Least squares over windows: ``(s_v, s_w, b_w, residual_std_before, residual_std_after)``
    (module docstring; ``bias_time``: the bias's regressor, the commanded-motion time or the window).

    Raises:
        ValueError: no window, or no window that moves more than ``min_travel``.
    """
    if len(w) == 0:
        raise ValueError("no odometry window to fit")
    mv = w.travel > min_travel
    if not mv.any():
        raise ValueError(f"no window with a commanded travel above {min_travel} m")
    s_v = float(np.sum(w.displacement[mv] * w.travel[mv]) / np.sum(w.travel[mv] ** 2))
    col = w.moving_time if bias_time == "moving" else np.full(len(w), w.duration)
    A = np.stack([w.turn, col], 1)
    (s_w, b_w), *_ = np.linalg.lstsq(A, w.heading_change, rcond=None)
    before = float(np.std(w.heading_change - w.turn))
    after = float(np.std(w.heading_change - A @ np.array([s_w, b_w])))
    return s_v, float(s_w), float(b_w), before, after


def fit_odometry_calibration(dataset: Dataset, window: float = 2.0, max_dt: float = 0.1,
                             min_travel: float = 0.05) -> OdometryCalibration:
    """One fleet calibration from every robot of ``dataset`` with odometry and ground truth (pooled
    windows, :func:`odometry_windows`, :func:`fit_windows`); robots without ground truth (or
    without a whole window of it) are skipped and named in ``skipped``.

    Raises:
        ValueError: no robot has a window with ground truth (naming the dataset).
    """
    parts, used, skipped = [], [], []
    for r in dataset.robots:  # the robots (5 in MRCLAM); each robot's windows are vectorised
        w = (odometry_windows(r.odometry, r.ground_truth, window, max_dt)
             if r.odometry is not None and r.ground_truth is not None else None)
        if w is None or len(w) == 0:
            skipped.append(r.name)
            continue
        parts.append(w)
        used.append(r.name)
    if not parts:
        raise ValueError(f"{dataset.name}: no robot has odometry and ground truth over a {window:g} s window "
                         f"(skipped: {', '.join(skipped) or 'none'})")
    pooled = OdometryWindows.concat(parts)
    s_v, s_w, b_w, before, after = fit_windows(pooled, min_travel)
    return OdometryCalibration(s_v, s_w, b_w, before, after, len(pooled),
                               int((pooled.travel > min_travel).sum()), used, skipped)
