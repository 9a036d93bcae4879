"""Sweep, kind ``world``: the vision stage of one (K, seed) unit. A codebook; every method and
sigma encoded through the public encoders from ONE distance pass; PCA dimensions; retrieval against
the database traversal (recall@k, the vision fix and its calibrated covariance).
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any

import numpy as np
import torch

from ..retrieval import KeyframeDatabase, calibrate_fix_scale, correct_by_distance, recall_at_k
from .metrics import stat_values
from .results import Row
from .sweep_config import SweepConfig
from .vision import Variant, cached_codebook, encode_variants, project_pca, variant_encoders

__all__ = ["Fixes", "variants", "world_variants", "full_dim", "uncovered_fraction", "vision_unit"]

log = logging.getLogger(__name__)

Fixes = dict[tuple[Variant, int], list[tuple[np.ndarray, np.ndarray, np.ndarray]]]
"""Per (variant, descriptor dimension), each query traversal's fixes: times (E,), xy (E, 2), R (E, 2, 2)."""


def variants(cfg: SweepConfig) -> list[Variant]:
    """Every encoder setting of the sweep: each method, SSA-VLAD once per sigma scale."""
    out = []
    for m in cfg.methods:
        out += [Variant(m, s) for s in cfg.sigma_scales] if m == "SSA-VLAD" else [Variant(m)]
    return out


def world_variants(cfg: SweepConfig) -> list[Variant]:
    """:func:`variants` plus each extra RNN-VLAD reading (``encoder.rnn_readings``) other than the
    section's own (``rnn_r``, ``rnn_decay``)."""
    e = cfg.encoder
    own = (e.rnn_r, float(e.rnn_decay))
    extra = dict.fromkeys((rd.r, float(rd.decay)) for rd in e.rnn_readings if (rd.r, float(rd.decay)) != own)
    return variants(cfg) + [Variant("RNN-VLAD", rnn=rd) for rd in extra]


def full_dim(K: int, D: int) -> int:
    """The descriptor dimension without PCA: K centers of D-dimensional local features."""
    return K * D


def uncovered_fraction(coverage: dict[str, tuple[int, int]], names: list[str]) -> float:
    """The share of the local descriptors of the sets ``names`` (the query traversals) that lie
    inside no hypersphere (Eq. 2): SSA-VLAD drops them (``no_sphere: drop``).

    >>> uncovered_fraction({"query0": (3, 100), "query1": (1, 100), "db": (0, 50)}, ["query0", "query1"])
    0.02
    """
    miss = sum(coverage[n][0] for n in names)
    total = sum(coverage[n][1] for n in names)
    return miss / total if total else math.nan


def _fix_scale(db: KeyframeDatabase, vecs: dict[str, torch.Tensor], ctx: Any, cfg: SweepConfig) -> float:
    """``filter.vision.r_scale`` if set, else calibrated on the calibration traversals
    (:func:`~ssavlad_torch.retrieval.calibrate_fix_scale`)."""
    if cfg.filter.vision.r_scale is not None:
        return float(cfg.filter.vision.r_scale)
    if not ctx.cal:
        raise ValueError("filter.vision.r_scale is null (calibrate) but the dataset has no 'cal' traversal; "
                         "add calibration runs to the world or set filter.vision.r_scale")
    runs = [(vecs[n], torch.from_numpy(ctx.sets[n].frames.pose[:, :2])) for n in ctx.cal]
    r = cfg.retrieval
    return calibrate_fix_scale(db, runs, k=r.k, temperature=r.temperature, sigma0=r.sigma0)


def _retrieval(ctx: Any, cfg: SweepConfig, name: str, K: int, seed: int, v: Variant, dim: int,
               vecs: dict[str, torch.Tensor]) -> tuple[list[Row], list[tuple]]:
    """Recall and fix-error rows of one (variant, dimension), and each query traversal's fixes."""
    db_pose = torch.from_numpy(ctx.sets[ctx.db].frames.pose)
    db = KeyframeDatabase(vecs[ctx.db], db_pose, backend=cfg.retrieval.backend)
    factor = _fix_scale(db, vecs, ctx, cfg)
    r = cfg.retrieval
    idx_all, true_all, fix_err, per_robot = [], [], [], []
    for q in ctx.queries:
        fr = ctx.sets[q].frames
        fix = db.localize(vecs[q], k=r.k, temperature=r.temperature, sigma0=r.sigma0)
        ok = fix.valid.numpy()
        per_robot.append((fr.t[ok], fix.xy.numpy()[ok], fix.cov.numpy()[ok] * factor))
        idx_all.append(fix.index)
        true_all.append(torch.from_numpy(fr.pose))
        fix_err.append(np.where(ok, np.linalg.norm(fix.xy.numpy() - fr.pose[:, :2], axis=1), np.nan))
    idx, true = torch.cat(idx_all), torch.cat(true_all)
    sig = math.nan if v.sigma is None else v.sigma
    row = lambda metric, val: Row(name, v.name, "retrieval", K, dim, sig, seed, metric, val)  # noqa: E731
    rows = []
    for th in r.thresholds:
        rec = recall_at_k(correct_by_distance(idx, db_pose, true, th), (1, min(5, r.k)))
        rows += [row(f"recall@{kk}_{th:g}m", val) for kk, val in rec.items()]
    rows += [row(kk, val) for kk, val in stat_values(np.concatenate(fix_err), "fix").items()]
    rows.append(row("vision_r_factor", factor))
    return rows, per_robot


def vision_unit(ctx: Any, cfg: SweepConfig, name: str, K: int, seed: int, cache: Any, timer: Any
                ) -> tuple[list[Row], Fixes]:
    """Codebook, encodings, retrieval rows and vision fixes of one (K, seed) unit."""
    t0 = time.perf_counter()
    cb = cached_codebook(ctx.train_descriptors, K, seed, cfg.codebook, cache_dir=cache,
                         key={"dataset": ctx.fingerprint, "train_on": ctx.train_on,
                              "sift": cfg.sift.as_dict()},
                         feature_type=cfg.sift.feature_type)
    timer.add("codebook", t0)
    t0 = time.perf_counter()
    vs = world_variants(cfg)
    encoders = variant_encoders(cb, vs, cfg.encoder)
    coverage: list[dict[str, tuple[int, int]]] = []
    raw = encode_variants(encoders, ctx.sets, coverage=coverage)
    timer.add("encode", t0)
    t0 = time.perf_counter()
    train_names = [n for n, s in ctx.sets.items() if set(s.frames.traversal) & set(ctx.train_on)]
    n_train = sum(len(ctx.sets[n].frames) for n in train_names)
    rows: list[Row] = []
    fixes: Fixes = {}
    for v, enc, vecs, cov in zip(vs, encoders, raw, coverage):
        if v.method == "SSA-VLAD":
            rows.append(Row(name, v.name, "retrieval", K, full_dim(K, cb.D), v.sigma, seed,
                            "uncovered_fraction", uncovered_fraction(cov, ctx.queries)))
        for dim in [None, *cfg.pca_dims]:
            if dim is not None and dim >= n_train:
                log.warning("%s: PCA dimension %d needs more than %d training images; skipped", name, dim,
                            n_train)
                continue
            vv = vecs if dim is None else project_pca(enc, vecs, train_names, dim,
                                                      whiten=cfg.encoder.pca_whiten, reg=cfg.encoder.pca_reg)
            d = full_dim(K, cb.D) if dim is None else dim
            r, fixes[(v, d)] = _retrieval(ctx, cfg, name, K, seed, v, d, vv)
            rows += r
    timer.add("retrieval", t0)
    return rows, fixes
