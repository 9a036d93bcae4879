"""The evaluation sweep (paper section 3): datasets x methods x codebook size / PCA dimension x sigma x
seed, through SIFT, encoding, retrieval, the WSN centroid and the batched EKF, into tidy results,
Table 1, Figs 1-4, sigma curves, CDFs and a manifest.

Work is split into units that each write their rows atomically into ``parts/``; an interrupted sweep
re-run with the same config skips the units already written (resume). A unit's file name carries a
hash of everything its numbers depend on, so a changed config never reuses stale parts.

Per world dataset:

- **baselines** (one unit): ``dead-reckoning`` (odometry integrated, no filter updates),
  ``odometry-only`` (EKF-SLAM with odometry and landmark sightings, no position fix) and ``WSN-only``
  (the same plus the WSN centroid fixes);
- **one unit per (K, seed)**: a codebook; every method and sigma encoded from ONE distance pass; PCA
  dimensions; retrieval against the database traversal (recall@k, the vision fix); then ONE batched
  EKF run over every (method, sigma, dimension) x scenario x query traversal: ``vision-only``
  (vision + landmarks; also the "WSN off" robustness row), ``fused`` (vision + WSN + landmarks: the
  paper's X-R), and the robustness scenarios ``vision-silent`` / ``wsn-silent`` (the source stops
  half way) and ``outliers`` (a fraction of both sources' fixes corrupted). "Vision off" is the
  ``WSN-only`` baseline: the same filter with the vision stream switched off.

Corridor (images, no poses) gets retrieval rows only; MRCLAM (no images) gets the real-data EKF
variants of :mod:`ssavlad_torch.evaluation.mrclam`, with vision rows N/A.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import platform
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from .. import __version__
from .._io import atomic_save_npy, atomic_write_json, stable_hash
from ..datasets.types import Dataset, RobotLog
from ..fusion import (AdaptiveNoise, GaussMarkov, Perturbation, Reacquire, Stream, TimeGrid, dead_reckoning, make_grid,
                      odometry_offsets, run_filter)
from ..motion import DiffDrive
from ..geometry import wrap_angle
from ..observation import PositionFix, RangeBearing
from ..retrieval import KeyframeDatabase, correct_by_distance, correct_by_frames, recall_at_k
from ..wsn import CentroidLocalizer, correlation_time, fix_covariance
from .config import SweepConfig
from .report import BASELINES, write_report
from .results import Row, read_rows, write_rows
from .vision import ImageSet, Variant, cached_codebook, encode_variants, load_features, project_pca

__all__ = ["run_sweep", "SCENARIOS"]

log = logging.getLogger(__name__)

SCENARIOS = ("vision-only", "fused", "vision-silent", "wsn-silent", "outliers")


class _Timer:
    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    def add(self, key: str, t0: float) -> None:
        self.seconds[key] = self.seconds.get(key, 0.0) + time.perf_counter() - t0


# -- helpers ----------------------------------------------------------------------------------------
def _git_revision() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).resolve().parent)
        dirty = subprocess.run(["git", "status", "--porcelain"], capture_output=True, text=True, timeout=5,
                               cwd=Path(__file__).resolve().parent).stdout.strip()
        return out.stdout.strip() + ("+dirty" if dirty else "") if out.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def _versions() -> dict[str, str]:
    import cv2
    import faiss

    return {"ssavlad_torch": __version__, "torch": torch.__version__, "numpy": np.__version__,
            "opencv": cv2.__version__, "faiss": getattr(faiss, "__version__", "?"), "python": platform.python_version()}


def _stats(err: np.ndarray, prefix: str) -> dict[str, float]:
    e = err[np.isfinite(err)]
    if e.size == 0:
        return {f"{prefix}_{k}": math.nan for k in ("mean", "std", "max", "rmse", "median", "p95")} | {f"{prefix}_n": 0.0}
    return {
        f"{prefix}_mean": float(e.mean()), f"{prefix}_std": float(e.std(ddof=1)) if e.size > 1 else 0.0,
        f"{prefix}_max": float(e.max()), f"{prefix}_rmse": float(np.sqrt((e**2).mean())),
        f"{prefix}_median": float(np.median(e)), f"{prefix}_p95": float(np.quantile(e, 0.95)),
        f"{prefix}_n": float(e.size),
    }


@dataclasses.dataclass
class _WorldContext:
    """Everything of a world dataset that does not depend on K or the seed."""

    dataset: Dataset
    sets: dict[str, ImageSet]
    db: str
    queries: list[str]
    train_descriptors: np.ndarray
    grid: TimeGrid
    truth: torch.Tensor          # (R, T, 3) ground truth on the grid
    truth_valid: torch.Tensor    # (R, T)
    x0: torch.Tensor             # (R, 3)
    P0: torch.Tensor             # (3, 3)
    motion: DiffDrive
    wsn: Stream
    landmarks: Stream | None
    landmark_xy: torch.Tensor    # (L, 2)
    t_mid: list[float]           # per query traversal: when a "silent" source stops
    fingerprint: str
    calibration: dict
    cal: list[str]               # calibration traversals (ground truth, held out from evaluation)
    train_on: list[str]          # traversals whose descriptors train the codebooks


def _robots_with(ds: Dataset, traversal: str) -> list[RobotLog]:
    return [r for r in ds.robots if r.frames is not None and len(r.frames) and traversal in set(r.frames.traversal)]


def _prepare_world(ds: Dataset, cfg: SweepConfig, cache: Path, progress: bool, timer: _Timer,
                   train_on: list[str]) -> _WorldContext:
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
    train = [d for r in ds.robots if r.name in sets
             for d, trav in zip(sets[r.name].features.descriptors, r.frames.traversal) if trav in train_on]
    if not train:
        raise ValueError(f"{ds.name}: no frames of traversal(s) {train_on} to train the codebook on "
                         f"(set train_on in the dataset entry)")
    wheel_base = float(ds.meta.get("wheel_base", 0.0)) or None
    if wheel_base is None:
        raise ValueError(f"{ds.name}: meta.json has no wheel_base")
    grid = make_grid([q.odometry for q in queries], dt=f.dt, wheel_base=wheel_base,
                     t_start=[float(q.ground_truth.t[0]) for q in queries])
    truth, tvalid = [], []
    for b, q in enumerate(queries):
        pose, ok = q.ground_truth.interp(np.nan_to_num(grid.t[b].numpy(), nan=-1e18))
        truth.append(torch.from_numpy(pose))
        tvalid.append(torch.from_numpy(ok) & grid.valid[b])
    truth_t, tvalid_t = torch.stack(truth), torch.stack(tvalid)
    x0 = truth_t[:, 0].clone()
    P0 = torch.diag(torch.tensor([f.init_sigma_xy**2, f.init_sigma_xy**2, f.init_sigma_theta**2], dtype=torch.float64))
    noise = dict(f.motion_noise) if f.motion_noise else {
        k: v * f.motion_noise_scale for k, v in ds.meta["noise"]["odometry"]["eq19"].items()}
    motion = DiffDrive(wheel_base, **noise)
    # WSN centroid fixes (Eq. 7) at wsn_rate_hz, independent of the vision method.
    loc = CentroidLocalizer(torch.as_tensor(ds.anchors.xy), window=f.wsn_window, threshold=f.wsn_threshold,
                            min_anchors=f.wsn_min_anchors, weighting=f.wsn_weighting)
    wt, wz, wo = zip(*[_centroid_fixes(q, loc, f.wsn_rate_hz) for q in queries])
    cal = [r for r in _robots_with(ds, "cal") if r.ground_truth is not None]
    wsn_R, wsn_cal = _wsn_covariance(cal or dbs, loc, f)
    bias = None
    if f.wsn_bias_share is not None:  # time-correlated part of the error as a state; R: the white part
        c0 = float(np.trace(np.asarray(wsn_cal["cov"]))) / 2
        bias = GaussMarkov(math.sqrt(f.wsn_bias_share * c0), f.wsn_bias_tau)
        wsn_R = np.asarray(wsn_cal["cov"]) * f.wsn_bias_white
        wsn_cal["bias_model"] = {"sigma": bias.sigma, "tau": f.wsn_bias_tau, "white_share": f.wsn_bias_white}
    wsn = Stream.from_lists("wsn", list(wt), list(wz), wsn_R, PositionFix(), gate=f.wsn_gate, adaptive=_adaptive(cfg),
                            offset=list(wo) if f.wsn_window_offset else None, bias=bias)
    lm_stream = None
    if f.landmarks and len(ds.landmarks):
        lm_stream = Stream.from_sightings("landmarks", [q.sightings for q in queries], RangeBearing(None),
                                          np.diag([f.sigma_range**2, f.sigma_bearing**2]), gate=f.landmark_gate)
    t_mid = [float(q.odometry.t[0]) + cfg.robustness.silent_after * (float(q.odometry.t[-1]) - float(q.odometry.t[0]))
             for q in queries]
    fp = stable_hash(ds.name, ds.meta, [(r.name, len(r.frames) if r.frames is not None else 0) for r in ds.robots])
    return _WorldContext(ds, sets, dbs[0].name, [q.name for q in queries], np.concatenate(train), grid, truth_t,
                         tvalid_t, x0, P0, motion, wsn, lm_stream, torch.as_tensor(ds.landmarks.xy), t_mid, fp,
                         {"wsn": wsn_cal}, [r.name for r in cal], list(train_on))


def _adaptive(cfg: SweepConfig) -> AdaptiveNoise | None:
    return AdaptiveNoise(window=cfg.filter.adaptive_window) if cfg.filter.adaptive_window else None


def _centroid_fixes(robot: RobotLog, loc: CentroidLocalizer, rate_hz: float
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centroid fixes of one run at ``rate_hz`` over its odometry span: times (E,), xy (E, 2), and
    where the robot was half a window before each, in its body frame (E, 2): the point a windowed
    centroid describes (:func:`~ssavlad_torch.fusion.odometry_offsets`)."""
    b = robot.beacons
    if b is None or len(b) == 0 or robot.odometry is None:
        return np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2))
    qt = torch.arange(float(robot.odometry.t[0]), float(robot.odometry.t[-1]), 1.0 / rate_hz, dtype=torch.float64)[None]
    fix = loc.localize(torch.as_tensor(b.t)[None], torch.as_tensor(b.anchor)[None], qt, rssi=torch.as_tensor(b.rssi)[None])
    ok = fix.valid[0]
    t = qt[0][ok].numpy()
    return t, fix.xy[0][ok].numpy(), odometry_offsets(robot.odometry, t, loc.window / 2)


def _wsn_covariance(runs: list[RobotLog], loc: CentroidLocalizer, f) -> tuple[np.ndarray, dict]:
    """R of the centroid fixes: ``wsn_sigma^2 I`` if set, else calibrated on runs with known poses
    (the calibration traversals, or the database traversal): the fixes' error covariance times their
    integrated autocorrelation time (correlated fixes carry less information than their number)."""
    if f.wsn_sigma is not None:
        return np.eye(2) * f.wsn_sigma**2, {"source": "config", "sigma": f.wsn_sigma}
    errs, taus = [], []
    for run in runs:
        if run.ground_truth is None:
            raise ValueError(f"{run.name}: WSN calibration needs ground truth (or set filter.wsn_sigma)")
        t, xy, off = _centroid_fixes(run, loc, f.wsn_rate_hz)
        pose, ok = run.ground_truth.interp(t)
        if int(ok.sum()) >= 10:
            e = xy[ok] - pose[ok, :2]
            if f.wsn_window_offset:  # the error against the point the filter compares the fix with
                c, sn = np.cos(pose[ok, 2]), np.sin(pose[ok, 2])
                o = off[ok]
                e = e - np.stack([c * o[:, 0] - sn * o[:, 1], sn * o[:, 0] + c * o[:, 1]], 1)
            errs.append(e)
            taus.append((correlation_time(torch.from_numpy(e)), len(e)))
    if not errs:
        raise ValueError(f"too few centroid fixes on {[r.name for r in runs]} to calibrate the WSN covariance")
    e = np.concatenate(errs)
    cov, bias, n = fix_covariance(torch.from_numpy(e), torch.zeros(len(e), 2, dtype=torch.float64),
                                  torch.ones(len(e), dtype=torch.bool))
    tau = sum(t * m for t, m in taus) / sum(m for _, m in taus)
    return (cov * tau).numpy(), {"source": f"calibrated on {[r.name for r in runs]}", "cov": cov.tolist(),
                                 "bias": bias.tolist(), "tau_samples": tau, "n": n}


def _vision_factor(db: KeyframeDatabase, vecs: dict[str, torch.Tensor], sets: dict[str, ImageSet], cal: list[str],
                   cfg: SweepConfig) -> float:
    """The factor on the retrieval covariance of one encoder variant: ``vision_r_scale`` if set,
    else calibrated on the calibration traversals: the median NIS of their fixes over the median of
    chi-square(2) (robust: the EKF's gate handles the outliers), times the fixes' integrated
    autocorrelation time."""
    if cfg.filter.vision_r_scale is not None:
        return float(cfg.filter.vision_r_scale)
    if not cal:
        raise ValueError("filter.vision_r_scale is null (calibrate) but the dataset has no 'cal' traversal; "
                         "add calibration runs to the world or set filter.vision_r_scale")
    nis, taus = [], []
    for name in cal:
        fix = db.localize(vecs[name], k=cfg.retrieval.k, temperature=cfg.retrieval.temperature,
                          sigma0=cfg.retrieval.sigma0)
        ok = fix.valid
        e = (fix.xy - torch.from_numpy(sets[name].frames.pose[:, :2]))[ok]
        nis.append(torch.einsum("qi,qi->q", e, torch.linalg.solve(fix.cov[ok], e.unsqueeze(-1)).squeeze(-1)))
        taus.append((correlation_time(e), len(e)))
    med = float(torch.cat(nis).median()) / (2 * math.log(2))  # median of chi2(2) = 2 ln 2
    tau = sum(t * m for t, m in taus) / sum(m for _, m in taus)
    return max(med, 1e-3) * tau


def _filter_rows(ctx: _WorldContext, res, jobs: list[tuple], robots: list[int]) -> tuple[dict, dict, dict]:
    """Pool errors over query traversals per job key: position error per grid step, feature error
    per landmark, absolute heading error per grid step (rad: it is what places the landmarks).
    Returns {key: pos errors}, {key: feature errors}, {key: heading errors}."""
    pos: dict[tuple, list[np.ndarray]] = {}
    feat: dict[tuple, list[np.ndarray]] = {}
    head: dict[tuple, list[np.ndarray]] = {}
    est = res.x[..., :3].cpu()
    for j, (key, r) in enumerate(zip(jobs, robots)):
        ok = ctx.truth_valid[r]
        e = (est[j, :, :2] - ctx.truth[r, :, :2]).norm(dim=-1)[ok].numpy()
        pos.setdefault(key, []).append(e)
        head.setdefault(key, []).append(wrap_angle(est[j, :, 2] - ctx.truth[r, :, 2]).abs()[ok].numpy())
        if res.landmarks is not None:
            init = res.landmark_initialized[j].cpu()
            fe = (res.landmarks[j].cpu() - ctx.landmark_xy).norm(dim=-1)[init].numpy()
            feat.setdefault(key, []).append(fe)
    cat = lambda d: {k: np.concatenate(v) for k, v in d.items()}  # noqa: E731
    return cat(pos), cat(feat), cat(head)


def _run_jobs(ctx: _WorldContext, cfg: SweepConfig, jobs: list[tuple], robots: list[int],
              vision: Stream | None, perturb: dict[str, list], seed: int) -> Any:
    idx = torch.tensor(robots)
    streams = [] if vision is None else [vision]
    streams.append(ctx.wsn.take(idx))
    if ctx.landmarks is not None:
        streams.append(ctx.landmarks.take(idx))
    f = cfg.filter
    reacq = Reacquire(after=f.reacquire_after) if f.reacquire_after else None
    return run_filter(ctx.grid.take(idx), ctx.motion, ctx.x0[idx], ctx.P0, streams, perturb=perturb, seed=seed,
                      num_landmarks=len(ctx.landmark_xy) if ctx.landmarks is not None else 0, reacquire=reacq,
                      record_cov=False)


def _baseline_rows(ctx: _WorldContext, cfg: SweepConfig, name: str, pos: dict, feat: dict, head: dict
                   ) -> tuple[list[Row], dict[str, np.ndarray]]:
    """Rows of the baselines (dead reckoning, and the filters without vision: odometry + landmarks,
    and WSN-only) from their pooled errors."""
    R = len(ctx.queries)
    dr = dead_reckoning(ctx.grid, ctx.motion, ctx.x0)
    ok = ctx.truth_valid
    e_dr = np.concatenate([(dr[r, :, :2] - ctx.truth[r, :, :2]).norm(dim=-1)[ok[r]].numpy() for r in range(R)])
    h_dr = np.concatenate([wrap_angle(dr[r, :, 2] - ctx.truth[r, :, 2]).abs()[ok[r]].numpy() for r in range(R)])
    rows, samples = [], {"dead-reckoning": e_dr}
    for s in cfg.seeds:  # deterministic: the same numbers for every seed, so seed tables line up
        for k, v in {**_stats(e_dr, "pos"), **_stats(h_dr, "head")}.items():
            rows.append(Row(name, "dead-reckoning", "-", 0, 0, math.nan, s, k, v))
        for m in BASELINES:
            for k, v in {**_stats(pos[(m,)], "pos"), **_stats(feat.get((m,), np.zeros(0)), "feat"),
                         **_stats(head[(m,)], "head")}.items():
                rows.append(Row(name, m, "-", 0, 0, math.nan, s, k, v))
    for m in BASELINES:
        samples[m] = pos[(m,)]
    return rows, samples


def _variants(cfg: SweepConfig) -> list[Variant]:
    out = []
    for m in cfg.methods:
        out += [Variant(m, s) for s in cfg.sigmas] if m == "SSA-VLAD" else [Variant(m)]
    return out


def _vision_unit(ctx: _WorldContext, cfg: SweepConfig, name: str, K: int, seed: int, cache: Path,
                 timer: _Timer) -> tuple[list[Row], dict[tuple, list[tuple[np.ndarray, np.ndarray, np.ndarray]]]]:
    """Codebook, encodings, retrieval rows and vision fixes of one (K, seed) unit.

    Returns the retrieval rows and, per (variant, dimension), each query traversal's fixes
    (times (E,), xy (E, 2), R (E, 2, 2)).
    """
    t0 = time.perf_counter()
    cb = cached_codebook(ctx.train_descriptors, K, seed, cfg.codebook, cache_dir=cache,
                         key={"dataset": ctx.fingerprint, "train_on": ctx.train_on, "sift": cfg.sift.as_dict()},
                         feature_type=cfg.sift.feature_type)
    timer.add("codebook", t0)
    t0 = time.perf_counter()
    variants = _variants(cfg)
    vecs = encode_variants(cb, ctx.sets, variants, cfg.encoder)
    timer.add("encode", t0)
    t0 = time.perf_counter()
    db_pose = torch.from_numpy(ctx.sets[ctx.db].frames.pose)
    train_names = [n for n, s in ctx.sets.items() if set(s.frames.traversal) & set(ctx.train_on)]
    n_train = sum(len(ctx.sets[n].frames) for n in train_names)
    rows: list[Row] = []
    fixes: dict[tuple, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    for v in variants:
        sig = math.nan if v.sigma is None else v.sigma
        for dim, pca in [(K * 128, None)] + [(d, d) for d in cfg.pca_dims]:
            if pca is not None and pca >= n_train:
                log.warning("%s: PCA dimension %d needs more than %d training images; skipped", name, pca, n_train)
                continue
            vv = vecs[v] if pca is None else project_pca(vecs[v], train_names, pca, whiten=cfg.encoder.pca_whiten)
            db = KeyframeDatabase(vv[ctx.db], db_pose, backend=cfg.retrieval.backend)
            factor = _vision_factor(db, vv, ctx.sets, ctx.cal, cfg)
            idx_all, true_all, fix_err, per_robot = [], [], [], []
            for q in ctx.queries:
                fr = ctx.sets[q].frames
                fix = db.localize(vv[q], k=cfg.retrieval.k, temperature=cfg.retrieval.temperature,
                                  sigma0=cfg.retrieval.sigma0)
                ok = fix.valid.numpy()
                per_robot.append((fr.t[ok], fix.xy.numpy()[ok], fix.cov.numpy()[ok] * factor))
                idx_all.append(fix.index)
                true_all.append(torch.from_numpy(fr.pose))
                fix_err.append(np.where(ok, np.linalg.norm(fix.xy.numpy() - fr.pose[:, :2], axis=1), np.nan))
            fixes[(v, dim)] = per_robot
            idx, true = torch.cat(idx_all), torch.cat(true_all)
            for th in cfg.retrieval.thresholds:
                rec = recall_at_k(correct_by_distance(idx, db_pose, true, th), (1, min(5, cfg.retrieval.k)))
                for kk, val in rec.items():
                    rows.append(Row(name, v.method, "retrieval", K, dim, sig, seed, f"recall@{kk}_{th:g}m", val))
            for kk, val in _stats(np.concatenate(fix_err), "fix").items():
                rows.append(Row(name, v.method, "retrieval", K, dim, sig, seed, kk, val))
            rows.append(Row(name, v.method, "retrieval", K, dim, sig, seed, "vision_r_factor", factor))
    timer.add("retrieval", t0)
    return rows, fixes


def _filter_units(ctx: _WorldContext, cfg: SweepConfig, name: str, units: dict[tuple[int, int], dict],
                  timer: _Timer, *, baselines: bool = False
                  ) -> tuple[dict[tuple[int, int], tuple[list[Row], dict[str, np.ndarray]]],
                             tuple[list[Row], dict[str, np.ndarray]] | None]:
    """ONE batched EKF run for every pending unit: (K, seed) x (variant, dimension) x scenario x query
    traversal, plus, with ``baselines``, the filters without vision (odometry + landmarks, WSN-only).
    Each trajectory's perturbations carry their own seed, so a unit's numbers do not depend on which
    other units share the batch (a resumed sweep reproduces them).

    Returns the rows and CDF samples per unit, and those of the baselines (or None)."""
    t0 = time.perf_counter()
    scen = list(SCENARIOS) if cfg.robustness.enabled else ["vision-only", "fused"]
    rb = cfg.robustness
    jobs, robots, vt, vz, vR, pv, pw = [], [], [], [], [], [], []
    for (K, seed), fixes in units.items():
        for (v, dim), per_robot in fixes.items():
            for sc in scen:
                for r, (t, z, Rm) in enumerate(per_robot):
                    job_seed = int(stable_hash(seed, K, v.label, dim, sc, r, n=8), 16)
                    jobs.append((K, seed, v, dim, sc))
                    robots.append(r)
                    vt.append(t)
                    vz.append(z)
                    vR.append(Rm)
                    out_v = Perturbation(outlier_rate=rb.outlier_rate, outlier_std=rb.outlier_std, seed=job_seed)
                    out_w = dataclasses.replace(out_v, seed=job_seed + 1)
                    silent = Perturbation(silent_after=ctx.t_mid[r])
                    pv.append({"vision-silent": silent, "outliers": out_v}.get(sc))
                    pw.append({"vision-only": Perturbation(enabled=False), "wsn-silent": silent, "outliers": out_w}.get(sc))
    if baselines:  # no vision fixes; odometry-only also without the WSN
        for m in BASELINES:
            for r in range(len(ctx.queries)):
                jobs.append((m,))
                robots.append(r)
                vt.append(np.zeros(0))
                vz.append(np.zeros((0, 2)))
                vR.append(np.zeros((0, 2, 2)))
                pv.append(None)
                pw.append(Perturbation(enabled=False) if m == "odometry-only" else None)
    out: dict[tuple[int, int], tuple[list[Row], dict[str, np.ndarray]]] = {u: ([], {}) for u in units}
    if not jobs:
        return out, None
    vision = Stream.from_lists("vision", vt, vz, vR, PositionFix(), gate=cfg.filter.vision_gate,
                               adaptive=_adaptive(cfg))
    res = _run_jobs(ctx, cfg, jobs, robots, vision, {"vision": pv, "wsn": pw}, 0)
    pos, feat, head = _filter_rows(ctx, res, jobs, robots)
    acc = res.counts["vision"]
    frac: dict[tuple, list[float]] = {}
    for j, key in enumerate(jobs):
        applied = int(acc["applied"][j])
        if applied:
            frac.setdefault(key, []).append(int(acc["accepted"][j]) / applied)
    for key, e in pos.items():
        if len(key) == 1:
            continue
        K, seed, v, dim, sc = key
        sig = math.nan if v.sigma is None else v.sigma
        vals = {**_stats(e, "pos"), **_stats(feat.get(key, np.zeros(0)), "feat"), **_stats(head[key], "head"),
                "vision_accepted": float(np.mean(frac[key])) if key in frac else math.nan}
        rows, samples = out[(K, seed)]
        for kk, val in vals.items():
            rows.append(Row(name, v.method, sc, K, dim, sig, seed, kk, val))
        if sc == "fused" and dim == K * 128:
            samples[f"{v.label}|K{K}|seed{seed}"] = e
    timer.add("filter", t0)
    return out, (_baseline_rows(ctx, cfg, name, pos, feat, head) if baselines else None)


def _corridor_unit(ds: Dataset, sets: dict[str, ImageSet], cfg: SweepConfig, name: str, K: int, seed: int,
                   cache: Path, train: np.ndarray, fingerprint: str, train_on: list[str]) -> list[Row]:
    cb = cached_codebook(train, K, seed, cfg.codebook, cache_dir=cache,
                         key={"dataset": fingerprint, "train_on": train_on, "sift": cfg.sift.as_dict()},
                         feature_type=cfg.sift.feature_type)
    db = next(n for n, s in sets.items() if "db" in set(s.frames.traversal))
    q = next(n for n, s in sets.items() if "query" in set(s.frames.traversal))
    variants = _variants(cfg)
    vecs = encode_variants(cb, {db: sets[db], q: sets[q]}, variants, cfg.encoder)
    rows = []
    kmax = max(5, cfg.retrieval.k)
    for v in variants:
        _, idx = KeyframeDatabase(vecs[v][db], backend=cfg.retrieval.backend).search(vecs[v][q], kmax)
        correct = correct_by_frames(idx, ds.correspondences, cfg.retrieval.frame_tolerance)
        sig = math.nan if v.sigma is None else v.sigma
        for kk, val in recall_at_k(correct, (1, 5)).items():
            rows.append(Row(name, v.method, "retrieval", K, K * 128, sig, seed, f"recall@{kk}", val))
        # frame error of the top match: frames between it and the nearest correct reference frame
        ferr = [min(abs(int(idx[i, 0]) - r) for r in refs) for i, refs in enumerate(ds.correspondences) if refs]
        rows.append(Row(name, v.method, "retrieval", K, K * 128, sig, seed, "frame_err_mean", float(np.mean(ferr))))
    return rows


def _mrclam_rows(path: Path, cfg: SweepConfig, name: str, progress: bool) -> list[Row]:
    from .mrclam import MrclamConfig, evaluate_mrclam

    res = evaluate_mrclam(path, MrclamConfig(), progress=progress)
    rows = []
    label = {"dead_reckoning": "dead-reckoning", "ekf_range_bearing": "EKF range-bearing (landmarks)",
             "centroid": "WSN centroid alone", "ekf_centroid": "WSN-only (EKF + centroid)",
             "ekf_both": "EKF range-bearing + centroid", "centroid_range_gated": "WSN centroid alone, range-gated",
             "ekf_centroid_range_gated": "WSN-only, range-gated", "ekf_both_range_gated": "EKF both, range-gated"}
    for v, entry in res["variants"].items():
        for k, val in entry["overall"].items():
            if k == "n":
                continue
            rows.append(Row(name, label.get(v, v), "-", 0, 0, math.nan, cfg.seeds[0], f"pos_{k}", float(val)))
    return rows


# -- the sweep --------------------------------------------------------------------------------------
def run_sweep(cfg: SweepConfig, out_dir: str | os.PathLike, *, progress: bool = True, force: bool = False) -> dict[str, Any]:
    """Run the sweep into ``out_dir``; returns the manifest. Existing parts are reused unless ``force``."""
    t_start = time.perf_counter()
    out = Path(out_dir)
    parts = out / "parts"
    parts.mkdir(parents=True, exist_ok=True)
    cache = cfg.resolve(cfg.cache_dir) if cfg.cache_dir else out / "cache"
    timer = _Timer()
    all_rows: list[Row] = []
    kinds: dict[str, str] = {}
    cdf: dict[str, dict[str, np.ndarray]] = {}
    calibration: dict[str, dict] = {}
    units = {"done": 0, "resumed": 0}
    for spec in cfg.datasets:
        kinds[spec.name] = spec.kind
        t0 = time.perf_counter()
        if spec.kind == "mrclam":
            key = stable_hash(dataclasses.asdict(spec), cfg.seeds[0], __version__)
            rows = _load_or_run(parts / spec.name / f"mrclam_{key}.csv", force, units,
                                lambda: _mrclam_rows(cfg.resolve(spec.path), cfg, spec.name, progress))
            all_rows += rows
            timer.add("mrclam", t0)
            continue
        ds = _load_dataset(spec, cfg, cache, progress)
        timer.add("dataset (render / load)", t0)
        if spec.kind == "corridor":
            t0 = time.perf_counter()
            sets = load_features(ds, cfg.sift, cache_dir=cache, workers=cfg.workers, progress=progress)
            timer.add("features (SIFT)", t0)
            train_on = spec.train_on or cfg.codebook.train_on
            train = [d for s in sets.values() for d, tr in zip(s.features.descriptors, s.frames.traversal) if tr in train_on]
            if not train:
                raise ValueError(f"{spec.name}: no frames of traversal(s) {train_on} to train the codebook on "
                                 f"(set train_on in the dataset entry)")
            train = np.concatenate(train)
            fp = stable_hash(ds.name, [(n, s.features.files_hash()) for n, s in sets.items()])
            for K in cfg.ks:
                for seed in cfg.seeds:
                    t0 = time.perf_counter()
                    key = stable_hash(fp, _unit_config(cfg), K, seed, train_on)
                    all_rows += _load_or_run(parts / spec.name / f"K{K}_seed{seed}_{key}.csv", force, units,
                                             lambda: _corridor_unit(ds, sets, cfg, spec.name, K, seed, cache, train, fp,
                                                                    train_on))
                    timer.add("corridor", t0)
            continue
        t0, sift_before = time.perf_counter(), timer.seconds.get("features (SIFT)", 0.0)
        ctx = _prepare_world(ds, cfg, cache, progress, timer, spec.train_on or cfg.codebook.train_on)
        timer.add("setup", t0 + timer.seconds["features (SIFT)"] - sift_before)  # exclusive of SIFT
        calibration[spec.name] = ctx.calibration
        bkey = stable_hash(ctx.fingerprint, _unit_config(cfg), "baselines", *([spec.train_on] if spec.train_on else []))
        base_stem = parts / spec.name / f"baselines_{bkey}"
        base = _load_part(base_stem, force)  # None: pending, it joins the first filter run
        units["resumed" if base is not None else "done"] += 1
        # Units already on disk are reused; the pending ones get their vision stage each, then share
        # one batched filter run, and are written one by one.
        override = [spec.train_on] if spec.train_on else []  # the global train_on is in _unit_config
        stems = {(K, sd): parts / spec.name / f"K{K}_seed{sd}_{stable_hash(ctx.fingerprint, _unit_config(cfg), K, sd, *override)}"
                 for K in cfg.ks for sd in cfg.seeds}
        done: dict[tuple[int, int], tuple[list[Row], dict[str, np.ndarray]]] = {}
        pending: dict[tuple[int, int], tuple[list[Row], dict]] = {}
        for u, stem in tqdm(stems.items(), desc=f"vision {spec.name}", unit="unit", disable=not progress, leave=False):
            loaded = _load_part(stem, force)
            if loaded is not None:
                done[u] = loaded
                units["resumed"] += 1
            else:
                pending[u] = _vision_unit(ctx, cfg, spec.name, u[0], u[1], cache, timer)
        # Pending units share filter runs of at most filter.max_batch trajectories (memory bound).
        n_scen = len(SCENARIOS) if cfg.robustness.enabled else 2
        groups: list[list[tuple[int, int]]] = [[]]
        size = 0
        for u, (_, fx) in pending.items():
            n = n_scen * sum(len(per_robot) for per_robot in fx.values())
            if groups[-1] and size + n > cfg.filter.max_batch:
                groups.append([])
                size = 0
            groups[-1].append(u)
            size += n
        for group in groups:
            filtered, new_base = _filter_units(ctx, cfg, spec.name, {u: pending[u][1] for u in group}, timer,
                                               baselines=base is None)
            if new_base is not None:
                base = new_base
                _save_part(base_stem, *base)
            for u in group:
                rows, samples = filtered[u]
                done[u] = (pending[u][0] + rows, samples)
                _save_part(stems[u], *done[u])
                units["done"] += 1
        all_rows += base[0]
        cdf[spec.name] = dict(base[1])
        ck = cfg.report.cdf_k or max(cfg.ks)
        for u in stems:
            rows, samples = done[u]
            all_rows += rows
            for label, e in samples.items():
                if f"|K{ck}|" in label:
                    lab = label.split("|")[0]
                    cdf[spec.name][lab] = np.concatenate([cdf[spec.name].get(lab, np.zeros(0)), e])
    t0 = time.perf_counter()
    write_rows(out / "results.csv", all_rows)
    table_k = cfg.report.table_k or max(cfg.ks)
    table_sigma = cfg.report.table_sigma if cfg.report.table_sigma is not None else cfg.sigmas[0]
    files = write_report(all_rows, out, kinds=kinds, methods=cfg.methods, table_k=table_k, table_sigma=table_sigma,
                         cdf_samples=cdf)
    timer.add("report", t0)
    manifest = {
        "config": cfg.to_dict(), "seeds": cfg.seeds, "versions": _versions(), "git_revision": _git_revision(),
        "timings_s": {k: round(v, 3) for k, v in timer.seconds.items()},
        "total_s": round(time.perf_counter() - t_start, 3), "units": units,
        "outputs": sorted(str(p.relative_to(out)) for p in files) + ["results.csv"],
        "rows": len(all_rows), "threads": torch.get_num_threads(), "calibration": calibration,
    }
    atomic_write_json(out / "manifest.json", manifest)
    return manifest


def _unit_config(cfg: SweepConfig) -> dict:
    """The parts of the config a unit's numbers depend on (datasets are keyed by their fingerprint)."""
    d = cfg.to_dict()
    for k in ("name", "datasets", "ks", "seeds", "report", "cache_dir", "workers", "base_dir"):
        d.pop(k, None)
    return {**d, "version": __version__}


def _load_dataset(spec, cfg: SweepConfig, cache: Path, progress: bool) -> Dataset:
    if spec.kind == "world":
        from ..sim import ensure_world

        return ensure_world(cfg.resolve(spec.config), cache / "worlds" / spec.name, seed=spec.seed, progress=progress)
    if spec.kind == "corridor":
        from ..datasets import load_corridor

        return load_corridor(cfg.resolve(spec.path))
    from ..datasets import load_dataset

    return load_dataset(cfg.resolve(spec.path))


def _load_or_run(path: Path, force: bool, units: dict, fn) -> list[Row]:
    if path.exists() and not force:
        try:
            rows = read_rows(path)
            units["resumed"] += 1
            return rows
        except ValueError as e:
            log.warning("part %s unreadable (%s); recomputing", path, e)
    rows = fn()
    write_rows(path, rows)
    units["done"] += 1
    return rows


def _load_part(stem: Path, force: bool) -> tuple[list[Row], dict[str, np.ndarray]] | None:
    """A finished unit's rows and per-step error samples (for the CDFs), or None if absent."""
    csv_path, sdir = stem.with_suffix(".csv"), Path(str(stem) + ".samples")
    if force or not csv_path.exists() or not sdir.is_dir():
        return None
    try:
        rows = read_rows(csv_path)
        index = json.loads((sdir / "index.json").read_text())
        return rows, {label: np.load(sdir / f"{i}.npy") for i, label in enumerate(index)}
    except (ValueError, OSError) as e:
        log.warning("part %s unreadable (%s); recomputing", stem, e)
        return None


def _save_part(stem: Path, rows: list[Row], samples: dict[str, np.ndarray]) -> None:
    sdir = Path(str(stem) + ".samples")
    labels = list(samples)
    for i, label in enumerate(labels):
        atomic_save_npy(sdir / f"{i}.npy", np.asarray(samples[label], dtype=np.float32))
    atomic_write_json(sdir / "index.json", labels)
    write_rows(stem.with_suffix(".csv"), rows)  # written last: its presence marks the unit complete
