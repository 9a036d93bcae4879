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

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from ..datasets._csv import DatasetFormatError
from ..datasets.mrclam import load_mrclam
from ..datasets.types import Dataset, RobotLog
from ..ekf.smoother import smooth_poses
from ..fusion import FilterResult, Reacquire, Stream, TimeGrid, dead_reckoning, make_grid, run_filter
from ..motion import DiffDrive
from ..observation import PositionFix, RangeBearing
from ..wsn import CentroidLocalizer
from .metrics import error_stats, position_errors
from .mrclam_config import (  # the settings live there; re-exported: the experiment's public names
    CentroidConfig,
    GridConfig,
    InitConfig,
    MotionConfig,
    MrclamConfig,
    OdometryConfig,
    RangeBearingConfig,
    ReacquireConfig,
    SlamConfig,
)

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
