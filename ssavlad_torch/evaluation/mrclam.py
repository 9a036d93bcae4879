"""MRCLAM experiment (evaluation): on one MRCLAM dataset, dead reckoning, the EKF with range-bearing landmark
sightings, the landmark-centroid "WSN" fix (landmarks stand in as anchor nodes, "received" means
"sighted"), the EKF with the centroid, and the EKF with both; plus the same with range-gated
connectivity (a sighting counts as a received beacon only within ``gated_max_range``, as a radio
would behave). All robots run in one batched filter call per variant.

Errors are position errors against the Vicon ground truth, evaluated at the grid steps where ground
truth exists (:meth:`~ssavlad_torch.datasets.types.PoseTrack.interp`); the centroid alone is
evaluated at its fix times where it gives a fix (its coverage is reported).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Sequence

import numpy as np
import torch

from ..datasets._csv import DatasetFormatError
from ..datasets.mrclam import load_mrclam
from ..datasets.types import Dataset, Odometry, RobotLog
from ..ekf import UpdateMethod
from ..ekf.smoother import smooth_poses
from ..fusion import FilterResult, Reacquire, Stream, TimeGrid, dead_reckoning, make_grid, run_filter
from ..motion import DiffDrive
from ..observation import PositionFix, RangeBearing
from ..wsn import CentroidLocalizer
from .metrics import error_stats, position_errors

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
    "VARIANTS",
    "SLAM_VARIANTS",
    "COOP_VARIANTS",
    "OPT_IN_VARIANTS",
    "MrclamSetup",
    "filter_robots",
    "robot_starts",
    "truth_on_grid",
    "odometry_grid",
    "prepare_mrclam",
    "run_variant",
    "evaluate_mrclam",
]

logger = logging.getLogger(__name__)

VARIANTS = (
    "dead_reckoning",
    "ekf_range_bearing",
    "centroid",
    "ekf_centroid",
    "ekf_both",
    "centroid_range_gated",
    "ekf_centroid_range_gated",
    "ekf_both_range_gated",
    "ekf_range_bearing_smoothed",
)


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
    (:mod:`ssavlad_torch.fusion.ieks`) stops; a priori (docs/results.md, "Smoothing the per-robot
    SLAM run"): results are reported to the mm, and each iteration costs about one filter pass.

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

    def __post_init__(self) -> None:
        tol, its = float(self.smoother_tolerance), self.smoother_max_iterations
        if not (math.isfinite(tol) and tol > 0):
            raise ValueError(f"slam.smoother_tolerance: expected a finite number > 0, got {tol!r}")
        if isinstance(its, bool) or int(its) != its or int(its) < 1:
            raise ValueError(f"slam.smoother_max_iterations: expected an integer >= 1, got {its!r}")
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
    robot's commands before the grid (:func:`odometry_grid`), so every variant and the tuner see it.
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

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class MrclamSetup:
    """The batched inputs shared by every variant.

    Attributes:
        dataset: the loaded dataset.
        grid: the common time grid (B robots).
        motion: the motion model.
        x0, P0: (B, 3) initial poses (ground truth at the grid start) and (3, 3) covariance.
        truth: (B, T, 3) ground truth at the grid steps; truth_valid (B, T).
        sightings: (B, E) padded sighting times / landmark indices / ranges / bearings and mask.
    """

    dataset: Dataset
    cfg: MrclamConfig
    grid: TimeGrid
    motion: DiffDrive
    x0: torch.Tensor
    P0: torch.Tensor
    truth: torch.Tensor
    truth_valid: torch.Tensor
    s_t: torch.Tensor
    s_landmark: torch.Tensor
    s_range: torch.Tensor
    s_bearing: torch.Tensor
    s_valid: torch.Tensor


def _pad_rows(rows: Sequence[np.ndarray], fill: float, dtype: torch.dtype) -> torch.Tensor:
    E = max([len(r) for r in rows] + [1])
    out = torch.full((len(rows), E), fill, dtype=dtype)
    for b, r in enumerate(rows):
        out[b, : len(r)] = torch.as_tensor(r, dtype=dtype)
    return out


def filter_robots(dataset: Dataset) -> list[RobotLog]:
    """The robots of ``dataset`` the experiment runs: those with both odometry and ground truth."""
    return [r for r in dataset.robots if r.odometry is not None and r.ground_truth is not None]


def robot_starts(robots: Sequence[RobotLog]) -> list[float]:
    """Each robot's start (s): its first time with both odometry and ground truth."""
    return [max(float(r.odometry.t[0]), float(r.ground_truth.t[0])) for r in robots]


def truth_on_grid(robots: Sequence[RobotLog], grid: TimeGrid) -> tuple[torch.Tensor, torch.Tensor]:
    """Ground truth at the grid's steps: (B, T, 3) float64 poses (NaN where none) and (B, T) valid."""
    B, T = grid.batch_size, grid.num_steps
    truth = torch.full((B, T, 3), float("nan"), dtype=torch.float64)
    tv = torch.zeros(B, T, dtype=torch.bool)
    for b, r in enumerate(robots):  # B robots (5 in MRCLAM), once per run
        n = int(grid.valid[b].sum())
        pose, ok = r.ground_truth.interp(grid.t[b, :n].numpy())
        truth[b, :n] = torch.from_numpy(pose)
        tv[b, :n] = torch.from_numpy(ok)
    return truth, tv


def odometry_grid(robots: Sequence[RobotLog], cfg: MrclamConfig, wheel_base: float, t_start: Sequence[float],
                  t_end: Sequence[float] | None = None) -> TimeGrid:
    """The robots' odometry, calibrated by ``cfg.odometry``, on the experiment's time grid
    (``cfg.grid``: dt, max_hold, stamp)."""
    return make_grid([cfg.odometry.apply(r.odometry) for r in robots], dt=cfg.grid.dt, wheel_base=wheel_base,
                     t_start=t_start, t_end=t_end, max_hold=cfg.grid.max_hold, stamp=cfg.grid.odometry_stamp)


def prepare_mrclam(dataset: Dataset, cfg: MrclamConfig) -> MrclamSetup:
    """Grid, initial poses, ground truth and padded sightings for every robot of ``dataset``."""
    robots = filter_robots(dataset)
    if not robots:  # DatasetFormatError: one line in the CLI, naming the dataset
        raise DatasetFormatError(f"{dataset.name}: no robot has both odometry and ground truth")
    wheel_base = cfg.motion.wheel_base or float(dataset.meta.get("wheel_base", 0.26))
    starts = robot_starts(robots)
    apart = [r.name for r, t0 in zip(robots, starts) if not t0 < min(r.odometry.t[-1], r.ground_truth.t[-1])]
    if apart:
        raise DatasetFormatError(f"{dataset.name}: the odometry and ground truth of {', '.join(apart)} "
                                 "do not overlap in time")
    grid = odometry_grid(robots, cfg, wheel_base, starts)
    truth, tv = truth_on_grid(robots, grid)
    if bad := [r.name for r, ok in zip(robots, tv[:, 0].tolist()) if not ok]:
        raise DatasetFormatError(f"{dataset.name}: no ground truth at the grid start of {', '.join(bad)}")
    m = cfg.motion
    motion = DiffDrive(wheel_base, k_x=m.k_x, k_y=m.k_y, k_s_theta=m.k_s_theta, k_theta_theta=m.k_theta_theta,
                       input_var=m.input_var, input_var_per_m=m.input_var_per_m,
                       alpha=(m.alpha1, m.alpha2, m.alpha3, m.alpha4))
    P0 = torch.diag(torch.tensor([cfg.init.sigma_xy**2, cfg.init.sigma_xy**2, cfg.init.sigma_theta**2],
                                 dtype=torch.float64))
    sights = [r.sightings for r in robots]
    empty = np.zeros(0)
    return MrclamSetup(
        dataset=dataset, cfg=cfg, grid=grid, motion=motion, x0=truth[:, 0].clone(), P0=P0, truth=truth,
        truth_valid=tv,
        s_t=_pad_rows([s.t if s is not None else empty for s in sights], float("nan"), torch.float64),
        s_landmark=_pad_rows([s.landmark if s is not None else empty for s in sights], -1, torch.long),
        s_range=_pad_rows([s.range if s is not None else empty for s in sights], float("nan"), torch.float64),
        s_bearing=_pad_rows([s.bearing if s is not None else empty for s in sights], float("nan"),
                            torch.float64),
        s_valid=_pad_rows([np.ones(len(s.t)) if s is not None else empty for s in sights], 0, torch.bool),
    )


# EKF-SLAM variants (landmarks unknown, initialised on first sighting): evaluation/mrclam_slam.py.
SLAM_VARIANTS = ("ekf_slam", "ekf_slam_fused", "ekf_slam_shared")
VARIANTS = VARIANTS + SLAM_VARIANTS
# Cooperative variants (the robots' sightings of each other, one joint state): evaluation/mrclam_coop.py.
# ekf_range_bearing_coop is a default: it lowers the held-out RMSE (docs/results.md, "Cooperative
# sightings"); ekf_slam_shared_coop is opt-in (--variants; it costs a second joint run).
COOP_VARIANTS = ("ekf_range_bearing_coop", "ekf_slam_shared_coop")
VARIANTS = VARIANTS + ("ekf_range_bearing_coop",)
# ekf_slam_smoothed (the IEKS over ekf_slam's run, evaluation/mrclam_slam.py) is opt-in: it costs up
# to slam.smoother_max_iterations more filter passes.
OPT_IN_VARIANTS = ("ekf_slam_shared_coop", "ekf_slam_smoothed")


def _range_bearing_stream(setup: MrclamSetup, c: RangeBearingConfig | None = None) -> Stream:
    """The landmark sightings as a filter stream, with the noise of ``c`` (``cfg.range_bearing``)."""
    c = setup.cfg.range_bearing if c is None else c
    valid = setup.s_valid.clone()
    if c.max_range is not None:
        valid &= setup.s_range <= c.max_range
    sr = c.sigma_range + c.sigma_range_per_m * torch.nan_to_num(setup.s_range)
    R = torch.zeros(*setup.s_t.shape, 2, 2, dtype=torch.float64)
    R[..., 0, 0] = sr**2
    R[..., 1, 1] = c.sigma_bearing**2
    z = torch.stack([setup.s_range, setup.s_bearing], -1)
    t = torch.where(valid, setup.s_t, torch.full_like(setup.s_t, float("nan")))
    model = RangeBearing(torch.as_tensor(setup.dataset.landmarks.xy))
    return Stream(name="landmarks", t=t, z=z, R=R, valid=valid, model=model,
                  landmark=setup.s_landmark.clamp_min(0), gate=c.gate, update=c.method())


def _centroid_stride(setup: MrclamSetup) -> int:
    return max(1, int(round(1.0 / (setup.cfg.centroid.rate_hz * setup.grid.dt))))


def centroid_fixes(setup: MrclamSetup,
                   max_range: float | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Landmark-centroid fixes at ``rate_hz``: query times (B, Q), fixes (B, Q, 2), valid (B, Q)."""
    c = setup.cfg.centroid
    stride = _centroid_stride(setup)
    q = setup.grid.t[:, ::stride]
    qv = setup.grid.valid[:, ::stride]
    loc = CentroidLocalizer(torch.as_tensor(setup.dataset.landmarks.xy), window=c.window,
                            threshold=c.threshold, min_anchors=c.min_anchors, weighting=c.weighting,
                            max_range=max_range)
    fix = loc.localize(setup.s_t, setup.s_landmark.clamp_min(0),
                       torch.where(qv, q, torch.full_like(q, float("nan"))),
                       valid=setup.s_valid, ranges=torch.nan_to_num(setup.s_range, nan=float("inf")))
    return q, fix.xy, fix.valid & qv


def _centroid_stream(setup: MrclamSetup, max_range: float | None) -> Stream:
    c = setup.cfg.centroid
    q, xy, ok = centroid_fixes(setup, max_range)
    R = torch.eye(2, dtype=torch.float64) * c.sigma**2
    return Stream(name="centroid", t=torch.where(ok, q, torch.full_like(q, float("nan"))), z=xy, R=R,
                  valid=ok, model=PositionFix(), gate=c.gate)


def run_variant(
    setup: MrclamSetup, variant: str, *, compile: bool = False, progress: bool = False
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, FilterResult | None, torch.Tensor | None]:
    """Run one variant for all robots at once (``compile``: the batch-last filter kernels under
    ``torch.compile``, about 3x faster per run after a one-off compilation).

    Returns:
        ``(xy, truth_xy, valid, result, coverage)``: estimated and true positions (B, N, 2) at the
        evaluation times (the grid steps; the fix times for the centroid alone), which of them to
        score (B, N), the filter result (None for dead reckoning / centroid), and for the centroid
        alone its coverage per robot (B,) (fraction of query times with a fix).
    """
    if variant not in VARIANTS + OPT_IN_VARIANTS:
        raise ValueError(f"variant: expected one of {list(VARIANTS + OPT_IN_VARIANTS)}, got {variant!r}")
    if variant in COOP_VARIANTS:
        from .mrclam_coop import run_coop_variant
        return run_coop_variant(setup, variant, progress=progress)
    if variant in SLAM_VARIANTS + ("ekf_slam_smoothed",):
        from .mrclam_slam import run_slam_variant
        return run_slam_variant(setup, variant, progress=progress)
    gated = setup.cfg.centroid.gated_max_range if variant.endswith("_range_gated") else None
    smoothed = variant.endswith("_smoothed")  # the RTS smoother over the filter's run (ekf.smoother)
    base = variant.removesuffix("_range_gated").removesuffix("_smoothed")
    truth = setup.truth[..., :2]
    if base == "dead_reckoning":
        x = dead_reckoning(setup.grid, setup.motion, setup.x0)
        return x[..., :2], truth, setup.truth_valid, None, None
    if base == "centroid":
        q, xy, ok = centroid_fixes(setup, gated)
        stride = _centroid_stride(setup)
        tv = setup.truth_valid[:, ::stride]
        coverage = (ok & tv).sum(1).double() / tv.sum(1).clamp_min(1).double()
        return xy, truth[:, ::stride], ok & tv, None, coverage
    streams = []
    if base in ("ekf_range_bearing", "ekf_both"):
        streams.append(_range_bearing_stream(setup))
    if base in ("ekf_centroid", "ekf_both"):
        streams.append(_centroid_stream(setup, gated))
    rc = setup.cfg.reacquire
    reacq = Reacquire(after=rc.after, var_xy=rc.var_xy, var_theta=rc.var_theta) if rc.enabled else None
    res = run_filter(setup.grid, setup.motion, setup.x0, setup.P0, streams, reacquire=reacq,
                     record_cov=smoothed, layout="batch_last" if compile else "auto", compile=compile,
                     progress=progress)
    if smoothed:
        xs, _ = smooth_poses(setup.motion, res.x, res.P, setup.grid.u, setup.grid.valid)
        return xs[..., :2], truth, setup.truth_valid, res, None
    return res.x[..., :2], truth, setup.truth_valid, res, None


def _stats_dict(st: dict[str, torch.Tensor], b: int | None) -> dict[str, float]:
    out = {}
    for k, v in st.items():
        val = v if b is None else v[b]
        out[k] = int(val) if k == "n" else float(val)
    return out


def evaluate_mrclam(
    dataset: Dataset | str | Path,
    cfg: MrclamConfig | None = None,
    *,
    variants: Sequence[str] = VARIANTS,
    compile: bool = False,
    progress: bool = False,
) -> dict[str, Any]:
    """Run the variants on one MRCLAM dataset; per-robot and overall (pooled) error statistics.

    Returns:
        A JSON-serialisable dict: ``dataset``, ``robots``, ``config``, ``loader_stats``,
        ``variants[name] = {"overall": stats, "per_robot": {robot: stats}, ...}`` where stats are
        ``rmse, mean, median, std, max, n`` (m), plus filter counts and timings; the SLAM variants
        add ``landmarks`` (:func:`.mrclam_slam.landmark_report`).
    """
    cfg = cfg or MrclamConfig()
    if not isinstance(dataset, Dataset):
        dataset = load_mrclam(dataset)
    setup = prepare_mrclam(dataset, cfg)
    names = [r.name for r in dataset.robots if r.odometry is not None and r.ground_truth is not None]
    out: dict[str, Any] = {
        "dataset": dataset.name,
        "robots": names,
        "config": cfg.to_dict(),
        "loader_stats": dict(dataset.stats),
        "grid": {"steps": setup.grid.num_steps, "dt": setup.grid.dt, **setup.grid.stats},
        "variants": {},
    }
    for v in variants:
        t0 = time.perf_counter()
        xy, truth, valid, res, coverage = run_variant(setup, v, compile=compile, progress=progress)
        err, ok = position_errors(xy, truth, valid)
        per = error_stats(err, ok, dim=-1, ddof=1)
        entry: dict[str, Any] = {
            "overall": _stats_dict(error_stats(err, ok, dim=None, ddof=1), None),
            "per_robot": {n: _stats_dict(per, b) for b, n in enumerate(names)},
            "seconds": round(time.perf_counter() - t0, 3),
        }
        if coverage is not None:
            entry["coverage"] = {n: float(coverage[b]) for b, n in enumerate(names)}
        if res is not None:
            entry["filter"] = {
                s: {k: [int(c) for c in val] for k, val in cnt.items()} for s, cnt in res.counts.items()
            }
            entry["filter"]["reacquisitions"] = [int(c) for c in res.reacquisitions]
        if v in SLAM_VARIANTS + ("ekf_slam_shared_coop", "ekf_slam_smoothed"):
            from .mrclam_slam import slam_landmarks_entry
            entry["landmarks"] = slam_landmarks_entry(setup, res, names)
        if hasattr(res, "summary"):  # the IEKS's iterations (ekf_slam_smoothed)
            entry["smoother"] = res.summary()
        out["variants"][v] = entry
        logger.info("%s: %s RMSE %.3f m", dataset.name, v, entry["overall"]["rmse"])
    return out
