"""Sweep, kind ``world``: the filter stage. Every pending unit's (variant, dimension) x scenario x
query traversal becomes a :class:`Job`, one trajectory of ONE batched EKF run; the errors become
tidy rows.

Scenarios: ``vision-only`` (vision + landmarks; also the "WSN off" robustness row), ``fused``
(vision + WSN + landmarks: the paper's X-R), and, with robustness on, ``vision-silent`` /
``wsn-silent`` (the source stops half way) and ``outliers`` (a fraction of both sources' fixes
corrupted). Baselines: ``odometry-only`` (EKF-SLAM with odometry and landmarks, no fix) and
``WSN-only`` (the same plus the WSN centroid; also the "vision off" row), plus ``dead-reckoning``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from .._io import stable_hash
from ..fusion import Perturbation, Reacquire, Stream, dead_reckoning, run_filter
from ..geometry import wrap_angle
from ..observation import PositionFix
from .kind_world_vision import Fixes, full_dim
from .metrics import stat_values
from .parts import Part
from .report import BASELINES
from .results import Row
from .sweep_config import SweepConfig

__all__ = ["SCENARIOS", "Job", "filter_units"]

SCENARIOS = ("vision-only", "fused", "vision-silent", "wsn-silent", "outliers")


@dataclass(frozen=True)
class Job:
    """One filter trajectory: a query traversal under one method setting and scenario, or a baseline.

    Attributes:
        method: an encoder method, or a baseline name (:data:`~ssavlad_torch.evaluation.report.BASELINES`).
        robot: index of the query traversal.
        K, seed, label, dim, sigma, scenario: the vision setting (None for baselines); ``label`` is
            the variant's label (it seeds the perturbations), ``dim`` the descriptor dimension.
    """

    method: str
    robot: int
    K: int | None = None
    seed: int | None = None
    label: str | None = None
    dim: int | None = None
    sigma: float | None = None
    scenario: str | None = None

    @property
    def baseline(self) -> bool:
        return self.K is None

    @property
    def group(self) -> tuple:
        """The jobs whose errors pool into one set of rows: all query traversals of a setting."""
        return dataclasses.astuple(dataclasses.replace(self, robot=-1))


def _scenarios(cfg: SweepConfig) -> list[str]:
    return list(SCENARIOS) if cfg.robustness.enabled else ["vision-only", "fused"]


def _vision_jobs(ctx: Any, cfg: SweepConfig, units: dict[tuple[int, int], Fixes]
                 ) -> tuple[list[Job], list[tuple], list[Perturbation | None], list[Perturbation | None]]:
    """Jobs, their vision fixes (t, z, R) and per-job perturbations of both sources. Each job's
    perturbations carry their own seed, so its numbers do not depend on the batch it shares."""
    rb = cfg.robustness
    jobs, fixes, pv, pw = [], [], [], []
    for (K, seed), per_variant in units.items():
        for (v, dim), per_robot in per_variant.items():
            for sc in _scenarios(cfg):
                for r, fx in enumerate(per_robot):
                    job_seed = int(stable_hash(seed, K, v.label, dim, sc, r, n=8), 16)
                    jobs.append(Job(v.name, r, K, seed, v.label, dim, v.sigma, sc))
                    fixes.append(fx)
                    out_v = Perturbation(outlier_rate=rb.outlier_rate, outlier_std=rb.outlier_std,
                                         seed=job_seed)
                    out_w = dataclasses.replace(out_v, seed=job_seed + 1)
                    silent = Perturbation(silent_after=ctx.t_mid[r])
                    pv.append({"vision-silent": silent, "outliers": out_v}.get(sc))
                    pw.append({"vision-only": Perturbation(enabled=False), "wsn-silent": silent,
                               "outliers": out_w}.get(sc))
    return jobs, fixes, pv, pw


def _baseline_jobs(ctx: Any) -> tuple[list[Job], list[tuple], list[None], list[Perturbation | None]]:
    """The filters without vision fixes; odometry-only also without the WSN."""
    jobs, fixes, pv, pw = [], [], [], []
    for m in BASELINES:
        for r in range(len(ctx.queries)):
            jobs.append(Job(m, r))
            fixes.append((np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2, 2))))
            pv.append(None)
            pw.append(Perturbation(enabled=False) if m == "odometry-only" else None)
    return jobs, fixes, pv, pw


def run_jobs(ctx: Any, cfg: SweepConfig, jobs: list[Job], vision: Stream, perturb: dict[str, list]) -> Any:
    """ONE batched EKF-SLAM run over every job's trajectory
    (a :class:`~ssavlad_torch.fusion.FilterResult`)."""
    idx = torch.tensor([j.robot for j in jobs])
    streams = [vision, ctx.wsn.take(idx)]
    if ctx.landmarks is not None:
        streams.append(ctx.landmarks.take(idx))
    f = cfg.filter
    reacq = Reacquire(after=f.reacquire_after) if f.reacquire_after else None
    return run_filter(ctx.grid.take(idx), ctx.motion, ctx.x0[idx], ctx.P0, streams, perturb=perturb, seed=0,
                      num_landmarks=len(ctx.landmark_xy) if ctx.landmarks is not None else 0, reacquire=reacq,
                      record_cov=False)


def pooled_errors(ctx: Any, res: Any, jobs: list[Job]) -> tuple[dict, dict, dict]:
    """Errors pooled over query traversals per :attr:`Job.group`: position error per grid step (m),
    feature error per landmark (m), absolute heading error per grid step (rad: it is what places the
    landmarks)."""
    pos: dict[tuple, list[np.ndarray]] = {}
    feat: dict[tuple, list[np.ndarray]] = {}
    head: dict[tuple, list[np.ndarray]] = {}
    est = res.x[..., :3].cpu()
    for j, job in enumerate(jobs):
        r, key = job.robot, job.group
        ok = ctx.truth_valid[r]
        pos.setdefault(key, []).append((est[j, :, :2] - ctx.truth[r, :, :2]).norm(dim=-1)[ok].numpy())
        head.setdefault(key, []).append(wrap_angle(est[j, :, 2] - ctx.truth[r, :, 2]).abs()[ok].numpy())
        if res.landmarks is not None:
            init = res.landmark_initialized[j].cpu()
            fe = (res.landmarks[j].cpu() - ctx.landmark_xy).norm(dim=-1)[init].numpy()
            feat.setdefault(key, []).append(fe)
    cat = lambda d: {k: np.concatenate(v) for k, v in d.items()}  # noqa: E731
    return cat(pos), cat(feat), cat(head)


def _error_values(pos: np.ndarray, feat: np.ndarray | None, head: np.ndarray) -> dict[str, float]:
    return {**stat_values(pos, "pos"), **stat_values(feat if feat is not None else np.zeros(0), "feat"),
            **stat_values(head, "head")}


def _baseline_part(ctx: Any, cfg: SweepConfig, name: str, pos: dict, feat: dict, head: dict) -> Part:
    """Rows of dead reckoning and of the filters without vision, repeated for every seed (the
    numbers do not depend on it) so per-seed tables line up."""
    R = len(ctx.queries)
    dr = dead_reckoning(ctx.grid, ctx.motion, ctx.x0)
    ok = ctx.truth_valid
    e_dr = np.concatenate([(dr[r, :, :2] - ctx.truth[r, :, :2]).norm(dim=-1)[ok[r]].numpy()
                           for r in range(R)])
    h_dr = np.concatenate([wrap_angle(dr[r, :, 2] - ctx.truth[r, :, 2]).abs()[ok[r]].numpy()
                           for r in range(R)])
    rows: list[Row] = []
    samples = {"dead-reckoning": e_dr}
    groups = {m: Job(m, -1).group for m in BASELINES}
    for s in cfg.seeds:
        for k, v in {**stat_values(e_dr, "pos"), **stat_values(h_dr, "head")}.items():
            rows.append(Row(name, "dead-reckoning", "-", 0, 0, math.nan, s, k, v))
        for m, g in groups.items():
            for k, v in _error_values(pos[g], feat.get(g), head[g]).items():
                rows.append(Row(name, m, "-", 0, 0, math.nan, s, k, v))
    for m, g in groups.items():
        samples[m] = pos[g]
        if g in feat:
            samples[f"feat:{m}"] = feat[g]
    return rows, samples


def filter_units(ctx: Any, cfg: SweepConfig, name: str, units: dict[tuple[int, int], Fixes], *,
                 baselines: bool = False) -> tuple[dict[tuple[int, int], Part], Part | None]:
    """ONE batched EKF run for the given (K, seed) units' jobs, plus, with ``baselines``, the
    baseline jobs.

    Returns the filter rows and CDF samples per unit, and the baselines' part (or None)."""
    jobs, fixes, pv, pw = _vision_jobs(ctx, cfg, units)
    if baselines:
        jobs_b, fixes_b, pv_b, pw_b = _baseline_jobs(ctx)
        jobs, fixes, pv, pw = jobs + jobs_b, fixes + fixes_b, pv + pv_b, pw + pw_b
    out: dict[tuple[int, int], Part] = {u: ([], {}) for u in units}
    if not jobs:
        return out, None
    vt, vz, vR = (list(c) for c in zip(*fixes))
    vision = Stream.from_lists("vision", vt, vz, vR, PositionFix(), gate=cfg.filter.vision.gate,
                               adaptive=ctx.adaptive)
    res = run_jobs(ctx, cfg, jobs, vision, {"vision": pv, "wsn": pw})
    pos, feat, head = pooled_errors(ctx, res, jobs)
    acc = res.counts["vision"]
    frac: dict[tuple, list[float]] = {}
    for j, job in enumerate(jobs):
        applied = int(acc["applied"][j])
        if applied:
            frac.setdefault(job.group, []).append(int(acc["accepted"][j]) / applied)
    for job in dict.fromkeys(j for j in jobs if not j.baseline and j.robot == 0):
        g = job.group
        vals = {**_error_values(pos[g], feat.get(g), head[g]),
                "vision_accepted": float(np.mean(frac[g])) if g in frac else math.nan}
        rows, samples = out[(job.K, job.seed)]
        sig = math.nan if job.sigma is None else job.sigma
        for kk, val in vals.items():
            rows.append(Row(name, job.method, job.scenario, job.K, job.dim, sig, job.seed, kk, val))
        if job.scenario in ("fused", "vision-only") and job.dim == full_dim(job.K, ctx.descriptor_dim):
            samples[f"{job.label}|{job.scenario}|K{job.K}|seed{job.seed}"] = pos[g]
            if g in feat:  # the feature errors (one per landmark), for the bootstrap intervals
                samples[f"feat:{job.label}|{job.scenario}|K{job.K}|seed{job.seed}"] = feat[g]
    return out, (_baseline_part(ctx, cfg, name, pos, feat, head) if baselines else None)
