"""Sweep, kind ``world`` (and ``format``): a dataset with images, poses, odometry, landmark
sightings and WSN beacons. What does not depend on K or the seed is prepared once
(:func:`prepare_world`: features, the time grid, ground truth, the WSN and landmark streams and
their calibration); then one unit per (K, seed) (:mod:`.kind_world_vision`, then a shared batched
filter run, :mod:`.kind_world_filter`) and one for the baselines. The landmark sightings (Eq. 20):
:mod:`.kind_world_landmarks`.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch
from tqdm.auto import tqdm

from .._io import stable_hash
from ..datasets.types import Dataset, RobotLog
from ..fusion import AdaptiveNoise, GaussMarkov, Stream, TimeGrid, make_grid, odometry_offsets
from ..motion import DiffDrive
from ..observation import PositionFix
from ..wsn import CentroidLocalizer, calibrate_fix_covariance
from .kind_world_filter import SCENARIOS, filter_units
from .kind_world_intervals import interval_rows
from .kind_world_landmarks import landmark_stream
from .kind_world_vision import Fixes, vision_unit, world_variants
from .parts import Part, Unit
from .results import Row
from .sweep_config import DatasetSpec, SweepConfig
from .vision import ImageSet, load_features

__all__ = ["WorldContext", "prepare_world", "WorldRunner"]


@dataclasses.dataclass
class WorldContext:
    """Everything of a world dataset that does not depend on K or the seed (R query traversals,
    T grid steps, L landmarks)."""

    dataset: Dataset
    sets: dict[str, ImageSet]
    db: str
    queries: list[str]
    train_descriptors: np.ndarray
    descriptor_dim: int
    grid: TimeGrid
    truth: torch.Tensor          # (R, T, 3) ground truth on the grid
    truth_valid: torch.Tensor    # (R, T)
    x0: torch.Tensor             # (R, 3)
    P0: torch.Tensor             # (3, 3)
    motion: DiffDrive
    wsn: Stream
    landmarks: Stream | None
    landmark_xy: torch.Tensor    # (L, 2)
    adaptive: AdaptiveNoise | None
    t_mid: list[float]           # per query traversal: when a "silent" source stops
    fingerprint: str
    calibration: dict
    cal: list[str]               # calibration traversals (ground truth, held out from evaluation)
    train_on: list[str]          # traversals whose descriptors train the codebooks


def _robots_with(ds: Dataset, traversal: str) -> list[RobotLog]:
    return [r for r in ds.robots
            if r.frames is not None and len(r.frames) and traversal in set(r.frames.traversal)]


def centroid_fixes(robot: RobotLog, loc: CentroidLocalizer, rate_hz: float
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centroid fixes (Eq. 7) of one run at ``rate_hz`` over its odometry span: times (E,), xy
    (E, 2), and where the robot was half a window before each, in its body frame (E, 2): the point
    a windowed centroid describes (:func:`~ssavlad_torch.fusion.odometry_offsets`)."""
    b = robot.beacons
    if b is None or len(b) == 0 or robot.odometry is None:
        return np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2))
    qt = torch.arange(float(robot.odometry.t[0]), float(robot.odometry.t[-1]), 1.0 / rate_hz,
                      dtype=torch.float64)[None]
    fix = loc.localize(torch.as_tensor(b.t)[None], torch.as_tensor(b.anchor)[None], qt,
                       rssi=torch.as_tensor(b.rssi)[None])
    ok = fix.valid[0]
    t = qt[0][ok].numpy()
    return t, fix.xy[0][ok].numpy(), odometry_offsets(robot.odometry, t, loc.window / 2)


def _centroid_errors(run: RobotLog, loc: CentroidLocalizer, cfg: SweepConfig) -> np.ndarray | None:
    """Errors (E, 2) of a calibration run's centroid fixes against the point the filter compares
    them with (the robot, or the half-window point with ``window_offset``); None if under 10."""
    w = cfg.filter.wsn
    if run.ground_truth is None:
        raise ValueError(f"{run.name}: WSN calibration needs ground truth (or set filter.wsn.sigma)")
    t, xy, off = centroid_fixes(run, loc, w.rate_hz)
    pose, ok = run.ground_truth.interp(t)
    if int(ok.sum()) < 10:
        return None
    e = xy[ok] - pose[ok, :2]
    if w.window_offset:
        c, sn = np.cos(pose[ok, 2]), np.sin(pose[ok, 2])
        o = off[ok]
        e = e - np.stack([c * o[:, 0] - sn * o[:, 1], sn * o[:, 0] + c * o[:, 1]], 1)
    return e


def _wsn_stream(queries: list[RobotLog], runs: list[RobotLog], ds: Dataset, cfg: SweepConfig,
                adaptive: AdaptiveNoise | None) -> tuple[Stream, dict]:
    """The WSN centroid stream of the query traversals, its R (``wsn.sigma`` or calibrated on
    ``runs``: :func:`~ssavlad_torch.wsn.calibrate_fix_covariance`) and optional bias state."""
    w = cfg.filter.wsn
    loc = CentroidLocalizer(torch.as_tensor(ds.anchors.xy), window=w.window, threshold=w.threshold,
                            min_anchors=w.min_anchors, weighting=w.weighting)
    wt, wz, wo = zip(*[centroid_fixes(q, loc, w.rate_hz) for q in queries])
    if w.sigma is not None:
        R, info = np.eye(2) * w.sigma**2, {"source": "config", "sigma": w.sigma}
    else:
        errs = [torch.from_numpy(e) for e in (_centroid_errors(r, loc, cfg) for r in runs) if e is not None]
        if not errs:
            raise ValueError(f"too few centroid fixes on {[r.name for r in runs]} "
                             f"to calibrate the WSN covariance")
        R_t, info = calibrate_fix_covariance(errs)
        R, info = R_t.numpy(), {"source": f"calibrated on {[r.name for r in runs]}", **info}
    bias = None
    if w.bias.share is not None:  # time-correlated part of the error as a state; R: the white part
        c0 = float(np.trace(np.asarray(info["cov"]))) / 2
        bias = GaussMarkov(math.sqrt(w.bias.share * c0), w.bias.tau)
        R = np.asarray(info["cov"]) * w.bias.white
        info["bias_model"] = {"sigma": bias.sigma, "tau": w.bias.tau, "white_share": w.bias.white}
    stream = Stream.from_lists("wsn", list(wt), list(wz), R, PositionFix(), gate=w.gate, adaptive=adaptive,
                               offset=list(wo) if w.window_offset else None, bias=bias)
    return stream, info


def _truth_on_grid(queries: list[RobotLog], grid: TimeGrid) -> tuple[torch.Tensor, torch.Tensor]:
    truth, valid = [], []
    for b, q in enumerate(queries):
        pose, ok = q.ground_truth.interp(np.nan_to_num(grid.t[b].numpy(), nan=-1e18))
        truth.append(torch.from_numpy(pose))
        valid.append(torch.from_numpy(ok) & grid.valid[b])
    return torch.stack(truth), torch.stack(valid)


def _train_descriptors(ds: Dataset, sets: dict[str, ImageSet], train_on: list[str]) -> np.ndarray:
    train = [d for r in ds.robots if r.name in sets
             for d, trav in zip(sets[r.name].features.descriptors, r.frames.traversal) if trav in train_on]
    if not train:
        raise ValueError(f"{ds.name}: no frames of traversal(s) {train_on} to train the codebook on "
                         f"(set train_on in the dataset entry)")
    return np.concatenate(train)


def prepare_world(ds: Dataset, cfg: SweepConfig, cache: Path, progress: bool, timer: Any,
                  train_on: list[str]) -> WorldContext:
    """Features, grid, ground truth, motion model and the WSN / landmark streams of a world."""
    f = cfg.filter
    t0 = time.perf_counter()
    sets = load_features(ds, cfg.sift, cache_dir=cache, workers=cfg.workers, progress=progress)
    timer.add("features (SIFT)", t0)
    dbs = _robots_with(ds, "db")
    if len(dbs) != 1:
        raise ValueError(f"{ds.name}: expected one robot with 'db' frames, got {[r.name for r in dbs]}")
    queries = [r for r in _robots_with(ds, "query") if r.odometry is not None and r.ground_truth is not None]
    if not queries:
        raise ValueError(f"{ds.name}: no query traversal with odometry and ground truth")
    train = _train_descriptors(ds, sets, train_on)
    wheel_base = float(ds.meta.get("wheel_base", 0.0)) or None
    if wheel_base is None:
        raise ValueError(f"{ds.name}: meta.json has no wheel_base")
    grid = make_grid([q.odometry for q in queries], dt=f.dt, wheel_base=wheel_base,
                     t_start=[float(q.ground_truth.t[0]) for q in queries])
    truth, tvalid = _truth_on_grid(queries, grid)
    i = f.init
    P0 = torch.diag(torch.tensor([i.sigma_xy**2, i.sigma_xy**2, i.sigma_theta**2], dtype=torch.float64))
    noise = dict(f.motion.noise) if f.motion.noise else {
        k: v * f.motion.noise_scale for k, v in ds.meta["noise"]["odometry"]["eq19"].items()}
    motion = DiffDrive(wheel_base, **noise, alpha=f.motion.alpha)
    adaptive = AdaptiveNoise(window=f.adaptive_window) if f.adaptive_window else None
    cal = [r for r in _robots_with(ds, "cal") if r.ground_truth is not None]
    wsn, wsn_cal = _wsn_stream(queries, cal or dbs, ds, cfg, adaptive)
    lm_stream, lm_cal = landmark_stream(queries, cal or dbs, ds, f.landmarks, fallback=dbs)
    span = lambda q: (float(q.odometry.t[0]), float(q.odometry.t[-1]))  # noqa: E731
    t_mid = [a + cfg.robustness.silent_after * (b - a) for a, b in map(span, queries)]
    fp = stable_hash(ds.name, ds.meta,
                     [(r.name, len(r.frames) if r.frames is not None else 0) for r in ds.robots])
    return WorldContext(ds, sets, dbs[0].name, [q.name for q in queries], train, int(train.shape[1]), grid,
                        truth, tvalid, truth[:, 0].clone(), P0, motion, wsn,
                        lm_stream, torch.as_tensor(ds.landmarks.xy), adaptive, t_mid, fp,
                        {"wsn": wsn_cal, "landmarks": lm_cal},
                        [r.name for r in cal], list(train_on))


class WorldRunner:
    """The units of one world dataset: the baselines and one per (K, seed)."""

    def __init__(self, spec: DatasetSpec, ds: Dataset, cfg: SweepConfig, cache: Path, timer: Any,
                 progress: bool, unit_config: dict) -> None:
        t0, sift_before = time.perf_counter(), timer.seconds.get("features (SIFT)", 0.0)
        self.spec, self.cfg, self.cache, self.timer, self.progress = spec, cfg, cache, timer, progress
        self.ctx = prepare_world(ds, cfg, cache, progress, timer, spec.train_on or cfg.codebook.train_on)
        timer.add("setup", t0 + timer.seconds["features (SIFT)"] - sift_before)  # exclusive of SIFT
        self.calibration = self.ctx.calibration
        self.descriptor_dim = self.ctx.descriptor_dim
        over = [spec.train_on] if spec.train_on else []  # the global train_on is in unit_config
        fp, name = self.ctx.fingerprint, spec.name
        self.baselines = Unit.make(name, "baselines", fp, unit_config, "baselines", *over)
        self.vision = [Unit.make(name, f"K{K}_seed{sd}", fp, unit_config, K, sd, *over, K=K, seed=sd)
                       for K in cfg.ks for sd in cfg.seeds]

    def units(self) -> list[Unit]:
        return [self.baselines, *self.vision]

    def run(self, pending: list[Unit]) -> Iterator[tuple[Unit, Part]]:
        """Vision stage per pending (K, seed) unit, then shared filter runs of at most
        ``filter.max_batch`` trajectories (the baselines join the first)."""
        todo = [u for u in self.vision if u in pending]
        stage: dict[Unit, tuple[list[Row], Fixes]] = {}
        for u in tqdm(todo, desc=f"vision {self.spec.name}", unit="unit", disable=not self.progress,
                      leave=False):
            stage[u] = vision_unit(self.ctx, self.cfg, self.spec.name, u.K, u.seed, self.cache, self.timer)
        need_base = self.baselines in pending
        for group in tqdm(self._groups(stage), desc=f"filter {self.spec.name}", unit="batch",
                          disable=not self.progress or not stage, leave=False):
            t0 = time.perf_counter()
            filtered, base = filter_units(self.ctx, self.cfg, self.spec.name,
                                          {(u.K, u.seed): stage[u][1] for u in group}, baselines=need_base)
            self.timer.add("filter", t0)
            if base is not None:
                need_base = False
                yield self.baselines, base
            for u in group:
                rows, samples = filtered[(u.K, u.seed)]
                yield u, (stage[u][0] + rows, samples)

    def _groups(self, stage: dict[Unit, tuple[list[Row], Fixes]]) -> list[list[Unit]]:
        n_scen = len(SCENARIOS) if self.cfg.robustness.enabled else 2
        groups: list[list[Unit]] = [[]]
        size = 0
        for u, (_, fx) in stage.items():
            n = n_scen * sum(len(per_robot) for per_robot in fx.values())
            if groups[-1] and size + n > self.cfg.filter.max_batch:
                groups.append([])
                size = 0
            groups[-1].append(u)
            size += n
        return groups

    def collect(self, parts: dict[Unit, Part]) -> tuple[list[Row], dict[str, np.ndarray]]:
        """All rows (baselines first, then the units', then the bootstrap intervals:
        :mod:`.kind_world_intervals`) and the CDF curves at K = ``report.cdf_k`` (default: the
        largest K), pooled over seeds."""
        rows, base_samples = parts[self.baselines]
        rows = list(rows)
        for u in self.vision:
            rows += parts[u][0]
        unit_samples = [parts[u][1] for u in self.vision]
        tk = self.cfg.report.table_k or max(self.cfg.ks)
        rows += interval_rows(self.spec.name, self.cfg, world_variants(self.cfg),
                              tk * self.ctx.descriptor_dim, base_samples, unit_samples)
        ck = self.cfg.report.cdf_k or max(self.cfg.ks)
        return rows, cdf_curves(base_samples, unit_samples, ck)


_CDF_SCENARIOS = {"fused": "fused", "vision-only": "vision-only"}


def cdf_curves(base: dict[str, np.ndarray], units: list[dict[str, np.ndarray]],
               K: int) -> dict[str, np.ndarray]:
    """The CDF figure's curves: the baselines' samples, then each encoder's fused and vision-only
    samples at codebook size ``K`` pooled over seeds, labelled e.g. ``"SSA-VLAD fused, K=64"``.
    Unit samples are keyed ``label|scenario|K<K>|seed<s>`` (robustness scenarios are left out);
    a part written before the scenario was in the key (``label|K<K>|seed<s>``) gives ``label, K=..``.

    >>> e = np.array([0.1, 0.2])
    >>> sorted(cdf_curves({"WSN-only": e}, [{"VLAD|fused|K8|seed0": e, "VLAD|vision-only|K8|seed0": e,
    ...                                       "VLAD|outliers|K8|seed0": e, "VLAD|fused|K4|seed0": e}], 8))
    ['VLAD fused, K=8', 'VLAD vision-only, K=8', 'WSN-only']
    """
    cdf = {k: v for k, v in base.items() if not k.startswith("feat:")}  # feature errors: no CDF
    for samples in units:
        for key, e in samples.items():
            if key.startswith("feat:"):
                continue
            f = key.split("|")
            if f"K{K}" not in f[1:]:
                continue
            if len(f) == 4:
                if f[1] not in _CDF_SCENARIOS:
                    continue
                label = f"{f[0]} {_CDF_SCENARIOS[f[1]]}, K={K}"
            else:
                label = f"{f[0]}, K={K}"
            cdf[label] = np.concatenate([cdf.get(label, np.zeros(0)), e])
    return cdf
