"""Localize a later run against a map: ``localize(map.pt, query images) -> trajectory, fixes, plot``
(``ssavlad localize``).

1. **Vision fixes.** Each query image is encoded like the map images and retrieved against the
   keyframes (:meth:`~ssavlad_torch.retrieval.KeyframeDatabase.localize`): a position (m) with a
   covariance R (m^2), times ``retrieval.r_scale``. Its heading is the best keyframe's
   (0 where the map has none).
2. **WSN fixes** (with radio RSS and anchors, and odometry): the connected-anchor centroid, Eq. 7
   (:class:`~ssavlad_torch.wsn.CentroidLocalizer`), at ``wsn.rate_hz``, R = ``wsn.sigma``^2 I.
3. **The EKF** (with odometry): the differential-drive model (Eqs. 14-19) on a grid of
   ``filter.dt`` s, updated with both fixes (Eq. 13) through :func:`~ssavlad_torch.fusion.run_filter`.
   It starts at ``filter.init.pose``, or (null) at the first vision fix with its keyframe's heading.
   Without odometry there is no motion model: the trajectory is the vision fixes.

The trajectory holds one pose per query image (at its time): ``trajectory.tum``,
``trajectory.kitti``; with ground truth, ``ground_truth.tum`` / ``.kitti`` for the same images, for
``evo_ape``. ``fixes.csv`` lists every fix with its covariance; ``localization.png`` plots the map
poses, the fixes, the filtered path and the ground truth.

Settings are priors, not fitted here (a later run has no ground truth to fit on): the noise of
your robot (``filter.motion``) and of its radio (``wsn.sigma``) come from your own calibration.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from ._io import atomic_write_text
from .config import ConfigError
from .datasets.types import Beacons, Odometry, RobotLog
from .fusion import Stream, bin_times, make_grid, run_filter
from .localize_inputs import QueryFrames, read_anchors, read_frames, read_odometry, read_radio
from .mapping import LocalizationMap, encode_images, extract_images
from .motion import DiffDrive
from .observation import PositionFix
from .retrieval import KeyframeDatabase
from .trajectory_io import write_kitti, write_tum
from .wsn import CentroidLocalizer

__all__ = ["LocalizeConfig", "LocalizeResult", "localize"]

logger = logging.getLogger(__name__)


@dataclasses.dataclass
class LocRetrieval:
    """Vision fixes (:meth:`~ssavlad_torch.retrieval.KeyframeDatabase.localize`)."""

    k: int = 5
    temperature: float = 0.02
    sigma0: float = 0.5
    r_scale: float = 1.0
    gate: float | None = 0.999


@dataclasses.dataclass
class LocMotion:
    """The robot: wheel base (m, needed with odometry) and Eq. 19's noise constants."""

    wheel_base: float | None = None
    k_x: float = 1e-3
    k_y: float = 1e-3
    k_s_theta: float = 1e-3
    k_theta_theta: float = 1e-3


@dataclasses.dataclass
class LocInit:
    """The initial state: ``pose`` [x, y, theta] (null: the first vision fix) and its sigmas."""

    pose: list[float] | None = None
    sigma_xy: float = 1.0
    sigma_theta: float = 0.3


@dataclasses.dataclass
class LocWSN:
    """The WSN centroid fix (Eq. 7)."""

    window: float = 2.0
    threshold: int = 2
    min_anchors: int = 1
    weighting: Literal["none", "count", "rssi"] = "rssi"
    rate_hz: float = 1.0
    sigma: float = 2.0
    gate: float | None = 0.999


@dataclasses.dataclass
class LocalizeConfig:
    """``--config`` of ``ssavlad localize``: ``retrieval``, ``motion``, ``init``, ``wsn``, ``dt``."""

    dt: float = 0.1
    retrieval: LocRetrieval = dataclasses.field(default_factory=LocRetrieval)
    motion: LocMotion = dataclasses.field(default_factory=LocMotion)
    init: LocInit = dataclasses.field(default_factory=LocInit)
    wsn: LocWSN = dataclasses.field(default_factory=LocWSN)

    def validate(self, *, odometry: bool) -> None:
        """Raise :class:`ConfigError` naming the key, before any image is read."""
        checks = [("dt", self.dt > 0), ("retrieval.k", self.retrieval.k >= 1),
                  ("retrieval.temperature", self.retrieval.temperature > 0),
                  ("retrieval.sigma0", self.retrieval.sigma0 >= 0),
                  ("retrieval.r_scale", self.retrieval.r_scale > 0),
                  ("init.sigma_xy", self.init.sigma_xy > 0), ("init.sigma_theta", self.init.sigma_theta > 0),
                  ("wsn.window", self.wsn.window > 0), ("wsn.rate_hz", self.wsn.rate_hz > 0),
                  ("wsn.sigma", self.wsn.sigma > 0)]
        for key, ok in checks:
            if not ok:
                raise ConfigError(f"{key}: out of range ({_get(self, key)!r})")
        if self.init.pose is not None and len(self.init.pose) != 3:
            raise ConfigError(f"init.pose: expected [x, y, theta], got {self.init.pose!r}")
        if odometry and not (self.motion.wheel_base or 0) > 0:
            raise ConfigError("motion.wheel_base: odometry needs the robot's wheel base in metres "
                              "(e.g. --set motion.wheel_base=0.3)")


def _get(obj: object, key: str) -> object:
    for part in key.split("."):
        obj = getattr(obj, part)
    return obj


@dataclasses.dataclass
class LocalizeResult:
    """What :func:`localize` found.

    Attributes:
        t: (Q,) query image times (s); poses: (Q, 3) the trajectory at them (NaN where none).
        vision_xy, vision_cov, vision_valid: (Q, 2), (Q, 2, 2), (Q,) the vision fixes.
        wsn_t, wsn_xy: (E,), (E, 2) the WSN fixes (empty without radio).
        path_t, path: (T,), (T, 3) the filtered path on the grid (empty without odometry).
        truth: (Q, 3) the given ground truth (NaN where none); errors: (Q,) position errors (m).
        files: the files written (name -> path).
    """

    t: np.ndarray
    poses: np.ndarray
    vision_xy: np.ndarray
    vision_cov: np.ndarray
    vision_valid: np.ndarray
    wsn_t: np.ndarray
    wsn_xy: np.ndarray
    path_t: np.ndarray
    path: np.ndarray
    truth: np.ndarray
    errors: np.ndarray
    files: dict[str, str]


def _inputs(query_images: str | os.PathLike, frames_csv: str | os.PathLike | None,
            odometry_csv: str | os.PathLike | None, radio_csv: str | os.PathLike | None,
            anchors_csv: str | os.PathLike | None, cfg: LocalizeConfig
            ) -> tuple[QueryFrames, Odometry | None, Beacons | None, np.ndarray | None]:
    """Every input file read and checked, before any SIFT."""
    if (radio_csv is None) != (anchors_csv is None):
        raise ConfigError("--radio and --anchors: give both or neither")
    if odometry_csv is not None and frames_csv is None:
        raise ConfigError("--odometry needs --frames FRAMES.csv (image, t): each image's time on the "
                          "odometry clock")
    cfg.validate(odometry=odometry_csv is not None)
    frames = read_frames(query_images, frames_csv)
    if not frames.paths:
        raise FileNotFoundError(f"{query_images}: no images")
    od = read_odometry(odometry_csv) if odometry_csv is not None else None
    beacons = anchors_xy = None
    if radio_csv is not None and anchors_csv is not None:
        ids, anchors_xy = read_anchors(anchors_csv)
        beacons = read_radio(radio_csv, ids, anchors_csv)
    return frames, od, beacons, anchors_xy


def _filter(m: LocalizationMap, cfg: LocalizeConfig, frames: QueryFrames, od: Odometry, fix,
            top_theta: np.ndarray, wsn: tuple[np.ndarray, np.ndarray, np.ndarray] | None
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The EKF over the odometry grid: (T,) times, (T, 3) path, (Q, 3) poses at the frames."""
    mo = cfg.motion
    grid = make_grid([od], dt=cfg.dt, wheel_base=float(mo.wheel_base or 0))
    ok = fix.valid.numpy()
    streams = [Stream.from_lists("vision", [frames.t[ok]], [fix.xy.numpy()[ok]], [fix.cov.numpy()[ok] *
                                 cfg.retrieval.r_scale], PositionFix(), gate=cfg.retrieval.gate)]
    if wsn is not None:
        w = cfg.wsn
        streams.append(Stream.from_lists("wsn", [wsn[0]], [wsn[1]], np.eye(2) * w.sigma**2, PositionFix(),
                                         gate=w.gate, offset=[wsn[2]]))
    if cfg.init.pose is not None:
        x0 = np.asarray(cfg.init.pose, dtype=np.float64)
    elif ok.any():
        i = int(np.flatnonzero(ok)[0])
        x0 = np.array([*fix.xy[i].tolist(), np.nan_to_num(top_theta[i])])
    else:
        raise ConfigError("init.pose: no query image gave a vision fix; give the start pose [x, y, theta]")
    s = cfg.init
    P0 = torch.diag(torch.tensor([s.sigma_xy**2, s.sigma_xy**2, s.sigma_theta**2], dtype=torch.float64))
    motion = DiffDrive(float(mo.wheel_base or 0), k_x=mo.k_x, k_y=mo.k_y, k_s_theta=mo.k_s_theta,
                       k_theta_theta=mo.k_theta_theta)
    res = run_filter(grid, motion, torch.from_numpy(x0)[None], P0, streams, record_cov=False)
    path = res.x[0].numpy()
    k = bin_times(grid, torch.from_numpy(frames.t)[None], torch.ones(1, len(frames.t), dtype=torch.bool))[0]
    poses = np.full((len(frames.t), 3), np.nan)
    inside = (k >= 0).numpy()
    poses[inside] = path[k[inside].numpy()]
    return grid.t[0].numpy(), path, poses


def _wsn_fixes(anchors_xy: np.ndarray, beacons: Beacons, od: Odometry, cfg: LocalizeConfig
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """WSN centroid fixes (Eq. 7): times (E,), xy (E, 2), body-frame offsets (E, 2)."""
    from .evaluation.kind_world import centroid_fixes

    w = cfg.wsn
    loc = CentroidLocalizer(torch.as_tensor(anchors_xy), window=w.window, threshold=w.threshold,
                            min_anchors=w.min_anchors, weighting=w.weighting)
    return centroid_fixes(RobotLog("query", odometry=od, beacons=beacons), loc, w.rate_hz)


def localize(
    map_: LocalizationMap | str | os.PathLike,
    query_images: str | os.PathLike,
    *,
    frames: str | os.PathLike | None = None,
    odometry: str | os.PathLike | None = None,
    radio: str | os.PathLike | None = None,
    anchors: str | os.PathLike | None = None,
    config: LocalizeConfig | None = None,
    out: str | os.PathLike | None = None,
    workers: int | None = None,
    progress: bool = False,
) -> LocalizeResult:
    """Localize the query images against a map (see the module docstring).

    Args:
        map_: a :class:`~ssavlad_torch.mapping.LocalizationMap` or its file.
        query_images: the query image folder.
        frames: ``image, t[, x, y, theta]`` CSV (default: every image, ``t`` = its index, no truth).
        odometry: ``t, v, omega`` CSV (enables the EKF; needs ``frames`` and ``motion.wheel_base``).
        radio, anchors: ``t, anchor, rssi`` and ``id, x, y`` CSVs (the WSN fix; used with odometry).
        config: the settings (:class:`LocalizeConfig`).
        out: the output folder (None: write nothing).

    Raises:
        ConfigError, DatasetFormatError, FileNotFoundError: bad settings or input files, naming the
            key or the file, line and column; raised before any SIFT.
    """
    cfg = config or LocalizeConfig()
    fr, od, beacons, anchors_xy = _inputs(query_images, frames, odometry, radio, anchors, cfg)
    m = map_ if isinstance(map_, LocalizationMap) else LocalizationMap.load(map_)
    if cfg.retrieval.k > len(m.images):
        raise ConfigError(f"retrieval.k: {cfg.retrieval.k} is more than the map's {len(m.images)} keyframes")
    fs = extract_images(fr.paths, m.sift, workers=workers, progress=progress, desc="SIFT query")
    q = encode_images(m.encoder, fs.descriptors)
    r = cfg.retrieval
    kf = KeyframeDatabase(m.descriptors, m.poses)
    fix = kf.localize(q, k=r.k, temperature=r.temperature, sigma0=r.sigma0)
    top_theta = np.nan_to_num(m.poses[:, 2].numpy()[fix.index[:, 0].numpy()], nan=0.0)  # unknown: 0
    ok = fix.valid.numpy()
    logger.debug("vision fixes: %d of %d query images", int(ok.sum()), len(ok))
    wsn = None
    if od is not None and beacons is not None and anchors_xy is not None:
        wsn = _wsn_fixes(anchors_xy, beacons, od, cfg)
    if od is not None:
        path_t, path, poses = _filter(m, cfg, fr, od, fix, top_theta, wsn)
    else:
        path_t, path = np.zeros(0), np.zeros((0, 3))
        poses = np.concatenate([fix.xy.numpy(), top_theta[:, None]], 1)
        poses[~ok] = np.nan
    err = np.linalg.norm(poses[:, :2] - fr.truth[:, :2], axis=1)
    res = LocalizeResult(fr.t, poses, fix.xy.numpy(), fix.cov.numpy(), ok,
                         *(wsn[:2] if wsn is not None else (np.zeros(0), np.zeros((0, 2)))),
                         path_t, path, fr.truth, err, {})
    if out is not None:
        res.files = write_outputs(res, m, Path(out))
    return res


def write_outputs(res: LocalizeResult, m: LocalizationMap, out: Path) -> dict[str, str]:
    """``trajectory.tum`` / ``.kitti`` (and ``ground_truth.*`` with truth), ``fixes.csv``,
    ``localization.png`` in ``out``; returns name -> path."""
    from .localize_plot import plot_localization

    out.mkdir(parents=True, exist_ok=True)
    have = np.isfinite(res.poses).all(1)
    with_truth = np.isfinite(res.truth[:, :2]).all(1)
    if with_truth.any():  # the same images in both, so KITTI rows (no timestamps) correspond
        have &= with_truth
    files = {"trajectory.tum": out / "trajectory.tum", "trajectory.kitti": out / "trajectory.kitti",
             "fixes.csv": out / "fixes.csv", "localization.png": out / "localization.png"}
    write_tum(files["trajectory.tum"], res.t[have], res.poses[have])
    write_kitti(files["trajectory.kitti"], res.poses[have])
    if with_truth.any():
        gt = np.nan_to_num(res.truth[have], nan=0.0)  # an unknown true heading is written as 0
        files["ground_truth.tum"] = out / "ground_truth.tum"
        files["ground_truth.kitti"] = out / "ground_truth.kitti"
        write_tum(files["ground_truth.tum"], res.t[have], gt)
        write_kitti(files["ground_truth.kitti"], gt)
    atomic_write_text(files["fixes.csv"], fixes_csv(res))
    plot_localization(res, m.poses.numpy(), files["localization.png"])
    return {k: str(v) for k, v in files.items()}


def fixes_csv(res: LocalizeResult) -> str:
    """The fixes as CSV text: ``source, t, x, y, cov_xx, cov_xy, cov_yy, valid`` (units in the
    comment line; read back with the project's table reader, which skips ``#`` lines)."""
    lines = ["# units: t s; x, y m; cov_xx, cov_xy, cov_yy m^2; valid 0/1 (0: no fix, other cells empty)",
             "source,t,x,y,cov_xx,cov_xy,cov_yy,valid"]
    f = lambda v: repr(float(v)) if np.isfinite(v) else ""  # noqa: E731
    for i in range(len(res.t)):  # one text line per fix: formatting, not arithmetic
        v = bool(res.vision_valid[i])
        c = res.vision_cov[i]
        cells = [res.vision_xy[i, 0], res.vision_xy[i, 1], c[0, 0], c[0, 1], c[1, 1]] if v else [np.nan] * 5
        lines.append(",".join(["vision", f(res.t[i]), *map(f, cells), str(int(v))]))
    # the WSN R is the configured sigma^2 I, shared by every fix; written per row for one format
    for t, (x, y) in zip(res.wsn_t, res.wsn_xy):
        lines.append(",".join(["wsn", f(t), f(x), f(y), "", "", "", "1"]))
    return "\n".join(lines) + "\n"
