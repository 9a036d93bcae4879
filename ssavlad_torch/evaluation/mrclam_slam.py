"""EKF-SLAM on MRCLAM (evaluation): the landmarks are unknown, initialised on first sighting, and
each landmark's final estimate is scored against ``Landmark_Groundtruth.dat``.

Three variants (``SLAM_VARIANTS`` in :mod:`.mrclam`), all with the range-bearing noise, gate and
re-acquisition of ``ekf_range_bearing`` and every robot's initial pose from Vicon:

- ``ekf_slam``: one map per robot, all robots in one batched filter call
  (:class:`~ssavlad_torch.ekf.BatchedEKF` in SLAM mode, 3 + 2 L columns per robot), linearised at
  first estimates by default (``cfg.slam.jacobians``, :mod:`ssavlad_torch.ekf.first_estimates`: a
  robot alone cannot observe its map's frame, and the plain EKF-SLAM gains spurious information
  about it; docs/results.md, "Per-robot EKF-SLAM");
- ``ekf_slam_fused``: those per-robot maps fused per landmark, information-weighted
  (``P = (sum_b P_b^-1)^-1``, ``m = P sum_b P_b^-1 m_b``; the robots' maps are treated as
  independent, which they are up to the shared initial frame); its trajectories are ``ekf_slam``'s;
- ``ekf_slam_shared``: one joint state (5 poses + 15 landmarks), one map shared by all robots
  (:func:`~ssavlad_torch.fusion.joint_slam.run_joint_slam`);
- ``ekf_slam_smoothed`` (opt-in): ``ekf_slam``'s run smoothed by the iterated extended Kalman
  smoother (:func:`~ssavlad_torch.fusion.ieks.ieks_slam`, Gauss-Newton on each robot's whole run;
  ``cfg.slam.smoother_tolerance`` / ``smoother_max_iterations`` / ``smoother_step``); the smoother
  does not re-acquire.

The frame: each robot's initial pose is Vicon's at the grid start (as in every MRCLAM variant), so
the map is in Vicon's frame and the landmark errors are reported **unaligned**. The same errors
after a rigid SE(2) alignment of the estimated landmarks onto the true ones (Umeyama without scale,
as evo's APE ``--align``) are reported beside them (``aligned_se2``): they show how much of the
error is a common rotation / shift of the map.

The map is the filter's estimate at the end of the run. A Rauch-Tung-Striebel smoother over one
linearisation would not change it: landmarks are static, so their smoothed estimate at any time is
the final filtered one. The iterated smoother relinearises about the smoothed trajectory, which can.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import torch

from ..fusion import FilterResult, Reacquire, run_filter
from ..fusion.ieks import IEKSResult, ieks_slam
from ..fusion.joint_slam import JointSLAMResult, run_joint_slam
from ..observation import RangeBearing
from .mrclam import SLAM_VARIANTS, MrclamSetup, _range_bearing_stream

__all__ = ["run_slam_variant", "fuse_maps", "rigid_align_2d", "landmark_report"]


_LAST_PER_ROBOT: list = []  # (setup, result) of the last per-robot run: the fused variant reuses it


def _reacquire(setup: MrclamSetup) -> Reacquire | None:
    rc = setup.cfg.reacquire
    return Reacquire(after=rc.after, var_xy=rc.var_xy, var_theta=rc.var_theta) if rc.enabled else None


def fuse_maps(xy: torch.Tensor, cov: torch.Tensor,
              initialized: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Information-weighted fusion of B maps of L landmarks.

    Args:
        xy: (B, L, 2), cov: (B, L, 2, 2), initialized: (B, L) (NaN entries where False are ignored).

    Returns:
        fused xy (L, 2), cov (L, 2, 2), initialized (L,) (NaN where no map has the landmark).

    >>> f64 = torch.float64
    >>> xy = torch.tensor([[[0.0, 0.0]], [[1.0, 0.0]]], dtype=f64)
    >>> cov = torch.stack([torch.eye(2, dtype=f64), 3 * torch.eye(2, dtype=f64)])[:, None]
    >>> m, P, ok = fuse_maps(xy, cov, torch.ones(2, 1, dtype=torch.bool))
    >>> m[0].tolist(), P[0, 0, 0].item()
    ([0.25, 0.0], 0.75)
    """
    eye = torch.eye(2, dtype=xy.dtype, device=xy.device)
    w = initialized[..., None, None].to(xy.dtype)
    info = torch.linalg.inv(torch.where(initialized[..., None, None], cov, eye)) * w  # (B, L, 2, 2)
    vec = info @ torch.nan_to_num(xy)[..., None]
    ok = initialized.any(0)
    total = info.sum(0) + torch.where(ok, 0.0, 1.0).to(xy.dtype)[:, None, None] * eye
    P = torch.linalg.inv(total)
    m = (P @ vec.sum(0))[..., 0]
    nan = torch.full((), float("nan"), dtype=xy.dtype, device=xy.device)
    return torch.where(ok[:, None], m, nan), torch.where(ok[:, None, None], P, nan), ok


def rigid_align_2d(est: torch.Tensor, true: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The rotation ``Rot`` (2, 2) and translation ``t`` (2,) minimising ``sum |Rot est_i + t - true_i|^2``
    over N >= 2 point pairs (N, 2) (Umeyama 1991 without scale, as evo's ``umeyama_alignment``)."""
    mu_e, mu_t = est.mean(0), true.mean(0)
    C = (true - mu_t).T @ (est - mu_e) / est.shape[0]
    U, _, Vh = torch.linalg.svd(C)
    D = torch.eye(2, dtype=est.dtype, device=est.device)
    D[1, 1] = torch.sign(torch.linalg.det(U @ Vh))
    Rot = U @ D @ Vh
    return Rot, mu_t - Rot @ mu_e


def _stats(err: np.ndarray) -> dict[str, float | int]:
    if err.size == 0:
        return {**dict.fromkeys(("mean", "rmse", "median", "std", "max"), float("nan")), "n": 0}
    return {"mean": float(err.mean()), "rmse": float(np.sqrt((err ** 2).mean())),
            "median": float(np.median(err)), "std": float(err.std(ddof=1)) if err.size > 1 else float("nan"),
            "max": float(err.max()), "n": int(err.size)}


def landmark_report(xy: torch.Tensor, initialized: torch.Tensor, true: np.ndarray, ids: np.ndarray,
                    map_names: list[str] | None = None) -> dict[str, Any]:
    """Final landmark errors (m) of M maps (M, L, 2) against the truth (L, 2), pooled over the maps.

    Returns:
        ``mean, rmse, median, std (ddof = 1, Table 1's), max, n`` (unaligned), ``initialized`` /
        ``landmarks`` (counts),
        ``per_landmark`` (subject id -> error, the mean over maps where M > 1), ``aligned_se2``
        (the same stats after each map's rigid SE(2) alignment), ``mean_offset`` (the mean error
        vector (dx, dy), m: a common shift of the map), and ``per_map`` where M > 1.
    """
    truth = torch.as_tensor(true, dtype=xy.dtype)
    err = (xy - truth).norm(dim=-1)  # (M, L), NaN where not initialised
    aligned = torch.full_like(err, float("nan"))
    for m in range(xy.shape[0]):  # M <= 5 maps, once per run: not a hot path
        ok = initialized[m]
        if int(ok.sum()) >= 2:
            Rot, t = rigid_align_2d(xy[m, ok], truth[ok])
            aligned[m, ok] = (xy[m, ok] @ Rot.T + t - truth[ok]).norm(dim=-1)
    e, a, ini = err.numpy(), aligned.numpy(), initialized.numpy()
    seen = ini.sum(0)
    per_lm = np.where(seen > 0, np.where(ini, e, 0.0).sum(0) / np.maximum(seen, 1), np.nan)
    d = np.where(ini[..., None], (xy - truth).numpy(), 0.0).sum((0, 1)) / max(int(ini.sum()), 1)
    out: dict[str, Any] = {**_stats(e[ini]), "initialized": int(ini.sum()), "landmarks": int(ini.size),
                           "per_landmark": {str(int(i)): float(v) for i, v in zip(ids, per_lm)},
                           "aligned_se2": _stats(a[ini & np.isfinite(a)]),
                           "mean_offset": [float(v) if ini.any() else float("nan") for v in d]}
    if map_names is not None and len(map_names) > 1:
        out["per_map"] = {n: _stats(e[m][ini[m]]) for m, n in enumerate(map_names)}
    return out


def run_slam_variant(
    setup: MrclamSetup, variant: str, *, progress: bool = False
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, FilterResult | JointSLAMResult | IEKSResult, None]:
    """Run one SLAM variant for all robots; the same return as :func:`.mrclam.run_variant`, whose
    result carries the map(s): ``landmarks`` (M, L, 2), ``landmark_cov``, ``landmark_initialized``
    with M = B (``ekf_slam``, ``ekf_slam_smoothed``) or 1 (fused, shared)."""
    known = SLAM_VARIANTS + ("ekf_slam_smoothed",)
    if variant not in known:
        raise ValueError(f"variant: expected one of {list(known)}, got {variant!r}")
    fej = setup.cfg.slam.jacobians == "first_estimates"
    cfg = setup.cfg
    noise = cfg.range_bearing if variant == "ekf_slam_shared" else cfg.slam.range_bearing(cfg.range_bearing)
    stream = dataclasses.replace(_range_bearing_stream(setup, noise), model=RangeBearing())  # SLAM mode
    if fej and variant != "ekf_slam_shared":  # FEJ fixes the linearisation: Eq. 13 (SlamConfig)
        stream = dataclasses.replace(stream, update=None)
    L = len(setup.dataset.landmarks)
    truth = setup.truth[..., :2]
    if variant == "ekf_slam_shared":
        res = run_joint_slam(setup.grid, setup.motion, setup.x0, setup.P0, stream, num_landmarks=L, groups=1,
                             reacquire=_reacquire(setup), progress=progress)
        return res.x[..., :2], truth, setup.truth_valid, res, None
    if _LAST_PER_ROBOT and _LAST_PER_ROBOT[0] is setup:
        res = _LAST_PER_ROBOT[1]  # ekf_slam's run, for ekf_slam_fused
    else:
        res = run_filter(setup.grid, setup.motion, setup.x0, setup.P0, [stream], num_landmarks=L,
                         reacquire=_reacquire(setup), record_cov=False, progress=progress,
                         first_estimates=fej)
        _LAST_PER_ROBOT[:] = [setup, res]
    if variant == "ekf_slam_smoothed":  # iteration 0 is ekf_slam's run
        sm = ieks_slam(setup.grid, setup.motion, setup.x0, setup.P0, stream, L, res,
                       tolerance=cfg.slam.smoother_tolerance, max_iterations=cfg.slam.smoother_max_iterations,
                       step=cfg.slam.smoother_step, max_halvings=cfg.slam.smoother_max_halvings)
        return sm.x[..., :2], truth, setup.truth_valid, sm, None
    if variant == "ekf_slam_fused":
        m, P, ok = fuse_maps(res.landmarks, res.landmark_cov, res.landmark_initialized)
        res = dataclasses.replace(res, landmarks=m[None], landmark_cov=P[None], landmark_initialized=ok[None])
    return res.x[..., :2], truth, setup.truth_valid, res, None


def slam_landmarks_entry(setup: MrclamSetup, res: FilterResult | JointSLAMResult | IEKSResult,
                         robot_names: list[str]) -> dict[str, Any]:
    """The ``variants/<slam variant>/landmarks`` JSON entry of a result of :func:`run_slam_variant`."""
    lm = setup.dataset.landmarks
    names = robot_names if res.landmarks.shape[0] == len(robot_names) else None
    return landmark_report(res.landmarks.cpu(), res.landmark_initialized.cpu(), lm.xy, lm.ids, names)
