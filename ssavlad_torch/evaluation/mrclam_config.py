"""The MRCLAM experiment's settings (evaluation): one dataclass per section of the YAML config, the
defaults tuned on MRCLAM Dataset6 only (issue 13's stages, docs/results.md) and used unchanged on every
other MRCLAM dataset. :mod:`.mrclam` runs the experiment with them; ``ssavlad mrclam --print-config``
writes them as YAML and :func:`~ssavlad_torch.config.load_config` reads one back.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from ..datasets.types import Odometry
from ..ekf import UpdateMethod

__all__ = [
    "MrclamConfig",
    "GridConfig",
    "MotionConfig",
    "InitConfig",
    "RangeBearingConfig",
    "CentroidConfig",
    "ReacquireConfig",
    "SlamConfig",
    "OdometryConfig",
]


@dataclass
class GridConfig:
    dt: float = 0.05          # s per filter step
    max_hold: float = 1.0     # s an odometry command is held across a gap
    odometry_stamp: Literal["start", "end"] = "start"  # a message's command drives the interval
                              # after it, or it reports the one before it (make_grid's ``stamp``)


@dataclass
class MotionConfig:
    """Eq. 19 coefficients (variance per metre / per radian), wheel-travel noise, and the velocity
    model's control-space noise per grid step, ``var(S) = alpha1 S^2 + alpha2 dtheta^2``,
    ``var(dtheta) = alpha3 S^2 + alpha4 dtheta^2`` (:class:`~ssavlad_torch.motion.DiffDrive`'s
    ``alpha``; per step, so they scale with ``grid.dt``: a filter predicting every odometry
    message of period p has the same noise per second with its alphas times ``p / dt``)."""

    # Defaults (issue 13, docs/results.md "The velocity motion model ...", stage 4): the velocity
    # model's alphas, Eq. 19 off, fitted by `ssavlad mrclam tune --objective rmse` on the first half
    # of Dataset6 and adopted because they were better on its second half. Before them: the
    # FilterPy reference's alphas (stage 2, configs/mrclam_filter_stage2.yaml); before those the
    # hand-set Eq. 19 values (configs/mrclam_filter_eq19.yaml).
    k_x: float = 0.0
    k_y: float = 0.0
    k_s_theta: float = 0.0
    k_theta_theta: float = 0.0
    input_var: float = 0.0
    input_var_per_m: float = 0.0
    alpha1: float = 2.898
    alpha2: float = 0.05977
    alpha3: float = 1.535
    alpha4: float = 2.438
    wheel_base: float | None = None  # None: the dataset's meta (iRobot Create, 0.26 m)


@dataclass
class InitConfig:
    sigma_xy: float = 0.05     # initial pose std (m), the pose itself from ground truth
    sigma_theta: float = 0.05  # rad


@dataclass
class RangeBearingConfig:
    sigma_range: float = 1.332         # m (with the alphas above; issue 13, stage 4)
    sigma_range_per_m: float = 0.0     # m of range std per m of range
    sigma_bearing: float = 0.008926    # rad (stage 4)
    gate: float | None = 0.999         # chi-square gate probability (NIS 13.8 for 2 dof)
    max_range: float | None = None     # ignore sightings beyond (m)
    # The measurement update (ekf.robust): Eq. 13, Huber M-estimation of each innovation (IRLS on
    # R, threshold huber_k innovation stds), the iterated EKF, or both; update_iterations IRLS /
    # Gauss-Newton iterations. The gate (above) applies to each of them at the prior.
    update: Literal["standard", "huber", "iekf", "iekf-huber"] = "standard"
    huber_k: float = 1.345
    update_iterations: int = 3

    def __post_init__(self) -> None:
        # check huber_k and update_iterations when the config is read (one line naming the key),
        # not when the first stream is built, whichever update is chosen
        UpdateMethod(self.update, self.huber_k, self.update_iterations)

    def method(self) -> UpdateMethod | None:
        """The :class:`~ssavlad_torch.ekf.UpdateMethod` of these settings (None: Eq. 13)."""
        if self.update == "standard":
            return None
        return UpdateMethod(self.update, float(self.huber_k), int(self.update_iterations))


@dataclass
class CentroidConfig:
    window: float = 5.0            # s: connected = sighted at least `threshold` times in the window
    threshold: int = 1
    min_anchors: int = 1
    weighting: Literal["none", "count", "rssi"] = "none"
    rate_hz: float = 1.0           # fixes per second fed to the EKF
    sigma: float = 6.0             # m, std of a fix in the EKF (R = sigma^2 I): its errors are
                                   # biased and correlated in time, so far above their spread
    gate: float | None = None
    gated_max_range: float = 3.0   # m, the range gate of the "_range_gated" variants


@dataclass
class ReacquireConfig:
    enabled: bool = False  # off with issue 13's defaults (on with the Eq. 19 ones before)
    after: int = 5
    var_xy: float = 0.25
    var_theta: float = 0.25


@dataclass
class SlamConfig:
    """The per-robot EKF-SLAM filter (``ekf_slam``, ``ekf_slam_fused``; ``ekf_slam_shared`` is
    another filter). ``jacobians``: where the sightings and time updates are linearised, at the
    current estimates (the plain EKF) or at first estimates (FEJ-EKF,
    :mod:`ssavlad_torch.ekf.first_estimates`; docs/results.md, "Per-robot EKF-SLAM"). With first
    estimates the per-robot filter runs the standard update (Eq. 13) whatever
    ``range_bearing.update`` says: the robust and iterated updates relinearise at the estimate.

    ``smoother_tolerance`` (m, rad), ``smoother_max_iterations``: when ``ekf_slam_smoothed``'s IEKS
    (:mod:`ssavlad_torch.fusion.ieks`) stops: after a Gauss-Newton step within the tolerance (with
    ``smoother_step="line_search"`` each robot on its own, also when its cost falls at no step
    length), or after that many passes; a priori (docs/results.md, "Smoothing the per-robot SLAM
    run"): results are reported to the mm, and each iteration costs about one filter pass.
    ``smoother_step``: ``line_search`` (backtracking along the Gauss-Newton step, at most
    ``smoother_max_halvings`` halvings; the default by the rule of docs/results.md, "The line-search
    IEKS") or ``gauss_newton`` (the plain IEKS).

    ``sigma_range``, ``sigma_range_per_m``, ``sigma_bearing``: the per-robot filter's sighting noise
    (``sigma_range + sigma_range_per_m r`` m, rad); each None takes ``range_bearing``'s. A filter that
    builds its map from the sightings wants the sensor's noise, which ``ssavlad mrclam
    calibrate-sightings`` fits from the sightings against the ground truth
    (:mod:`.mrclam_sightings`; issue 13, stage 8).

    >>> SlamConfig(sigma_bearing=0.01).range_bearing(RangeBearingConfig(sigma_bearing=0.02)).sigma_bearing
    0.01
    """

    jacobians: Literal["current", "first_estimates"] = "first_estimates"
    sigma_range: float | None = None
    sigma_range_per_m: float | None = None
    sigma_bearing: float | None = None
    smoother_tolerance: float = 1e-3
    smoother_max_iterations: int = 10
    smoother_step: Literal["gauss_newton", "line_search"] = "line_search"
    smoother_max_halvings: int = 8

    def __post_init__(self) -> None:
        tol, its = float(self.smoother_tolerance), self.smoother_max_iterations
        if not (math.isfinite(tol) and tol > 0):
            raise ValueError(f"slam.smoother_tolerance: expected a finite number > 0, got {tol!r}")
        if isinstance(its, bool) or int(its) != its or int(its) < 1:
            raise ValueError(f"slam.smoother_max_iterations: expected an integer >= 1, got {its!r}")
        if self.smoother_step not in ("gauss_newton", "line_search"):
            raise ValueError(f"slam.smoother_step: expected 'gauss_newton' or 'line_search', got "
                             f"{self.smoother_step!r}")
        hv = self.smoother_max_halvings
        if isinstance(hv, bool) or int(hv) != hv or int(hv) < 0:
            raise ValueError(f"slam.smoother_max_halvings: expected an integer >= 0, got {hv!r}")
        for key in ("sigma_range", "sigma_range_per_m", "sigma_bearing"):
            val = getattr(self, key)
            if val is None:
                continue
            val = float(val)
            if not math.isfinite(val) or val < 0 or (key == "sigma_bearing" and val == 0):
                raise ValueError(f"slam.{key}: expected a finite number "
                                 f"{'> 0' if key == 'sigma_bearing' else '>= 0'} or null, got {val!r}")

    def range_bearing(self, rb: RangeBearingConfig) -> RangeBearingConfig:
        """``rb`` with the per-robot filter's noise in place of its own where set.

        Raises:
            ValueError: the resulting range noise is zero at every range.
        """
        keys = ("sigma_range", "sigma_range_per_m", "sigma_bearing")
        out = dataclasses.replace(rb, **{k: float(getattr(self, k)) for k in keys
                                         if getattr(self, k) is not None})
        if out.sigma_range <= 0 and out.sigma_range_per_m <= 0:
            raise ValueError("slam.sigma_range / slam.sigma_range_per_m: the range noise is zero at every "
                             "range")
        return out


@dataclass
class OdometryConfig:
    """A fleet calibration of the commanded odometry (issue 13, stage 6): ``v' = v_scale v``,
    ``omega' = omega_scale omega + omega_bias`` (rad/s), the bias only on messages that command a
    motion (``v != 0`` or ``omega != 0``: a robot told to stand still stands still). Applied to every
    robot's commands before the grid (:func:`.mrclam.odometry_grid`), so every variant and the tuner see it.
    Fitted by ``ssavlad mrclam calibrate-odometry`` (:mod:`.mrclam_odometry`); 1, 1, 0: as given.

    Defaults (issue 13, stage 6, docs/results.md "The commanded odometry's scale and bias"): fitted
    on the first half of Dataset6 (all five robots pooled) and adopted because the range-bearing
    EKF's RMSE fell on both halves; the commands as given: configs/mrclam_odometry_uncalibrated.yaml.

    >>> OdometryConfig(v_scale=0.9).apply(Odometry(np.array([0.0, 1.0]), np.array([1.0, 0.0]),
    ...                                            np.array([0.0, 0.0]))).v.tolist()
    [0.9, 0.0]
    """

    v_scale: float = 0.962
    omega_scale: float = 0.9592
    omega_bias: float = -0.002766

    def __post_init__(self) -> None:
        for key in ("v_scale", "omega_scale", "omega_bias"):
            val = float(getattr(self, key))
            positive = key != "omega_bias"
            if not math.isfinite(val) or (positive and val <= 0):
                raise ValueError(f"odometry.{key}: expected a finite number{' > 0' if positive else ''}, "
                                 f"got {val!r}")

    def is_identity(self) -> bool:
        return (self.v_scale, self.omega_scale, self.omega_bias) == (1.0, 1.0, 0.0)

    def apply(self, od: Odometry) -> Odometry:
        """The calibrated commands (``od`` itself with the identity calibration)."""
        if self.is_identity():
            return od
        moving = od.moving()
        return Odometry(t=od.t, v=self.v_scale * od.v,
                        omega=np.where(moving, self.omega_scale * od.omega + self.omega_bias, od.omega))


@dataclass
class MrclamConfig:
    """Everything the experiment uses. The defaults are the values tuned on MRCLAM Dataset6 only
    and used unchanged on every other MRCLAM dataset; they exist only here (``ssavlad mrclam
    --print-config`` writes them as YAML). Load a YAML that overrides some of them with
    :func:`~ssavlad_torch.config.load_config` (``load_config(MrclamConfig, path)``)."""

    grid: GridConfig = field(default_factory=GridConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    init: InitConfig = field(default_factory=InitConfig)
    range_bearing: RangeBearingConfig = field(default_factory=RangeBearingConfig)
    centroid: CentroidConfig = field(default_factory=CentroidConfig)
    reacquire: ReacquireConfig = field(default_factory=ReacquireConfig)
    slam: SlamConfig = field(default_factory=SlamConfig)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)

    def __post_init__(self) -> None:
        # the per-robot SLAM's noise combines two sections: check it when the config is read (one
        # line naming the keys), not when the first SLAM stream is built
        self.slam.range_bearing(self.range_bearing)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)
