"""Sweep, kind ``world``: bootstrap confidence intervals of one world's filter errors, as rows of
``results.csv`` (:mod:`.bootstrap`: seeds and time-step blocks resampled).

At Table 1's point (``report.table_k``, the full dimension, SSA-VLAD at ``report.table_sigma``),
for every variant's ``fused`` and ``vision-only`` filter and the baselines ``odometry-only`` and
``WSN-only``, the rows (seed ``-1``: pooled over the seeds)

- ``pos_{mean,std,rmse}_ci95_lo`` / ``_hi``: the seed mean of the statistic of the per-step
  position errors, 95 % interval (steps in blocks of ``report.bootstrap_block``);
- ``feat_{mean,std}_ci95_lo`` / ``_hi``: the same of the per-landmark feature errors (block 1);
- on the ``fused`` rows, ``pos_{stat}_minus_vision_ci95_lo`` / ``_hi`` and ``..._minus_wsn_...``:
  the interval of fused minus vision only (same variant) and fused minus WSN only, paired (every
  filter of a world is drawn with the same seeds and steps). An interval wholly below 0 says the
  fused filter is lower beyond the resampling noise.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from .bootstrap import BootstrapPlan, percentiles
from .report import BASELINES
from .results import Row
from .sweep_config import SweepConfig
from .vision import Variant

__all__ = ["interval_rows"]

POS_STATS = ("mean", "std", "rmse")
FEAT_STATS = ("mean", "std")


def _per_seed(samples: Sequence[dict[str, np.ndarray]], key: str) -> list[np.ndarray]:
    """Each unit's array under ``key`` (one per seed, in unit order), skipping units without it;
    rounded to float32 as the parts store them, so a resumed run gives the same intervals."""
    return [_stored(s[key]) for s in samples if key in s]


def _stored(a: np.ndarray) -> np.ndarray:
    return np.asarray(a, dtype=np.float32).astype(np.float64)


def _collect(variants: list[Variant], cfg: SweepConfig, K: int, sig: float,
             base: dict[str, np.ndarray], units: Sequence[dict[str, np.ndarray]]) -> dict[tuple, dict]:
    """(row method, scenario, sigma) -> {"pos": per-seed arrays, "feat": per-seed arrays}."""
    groups: dict[tuple, dict] = {}
    for m in BASELINES:
        if m in base:
            groups[(m, "-", math.nan)] = {"pos": [_stored(base[m])], "feat": [_stored(base[f"feat:{m}"])]
                                         if f"feat:{m}" in base else []}
    at_k = [u for u in units if any(f"|K{K}|" in k for k in u)]
    for v in variants:
        if v.sigma is not None and not math.isclose(v.sigma, sig):
            continue
        for sc in ("fused", "vision-only"):
            pos = [a for sd in cfg.seeds for a in _per_seed(at_k, f"{v.label}|{sc}|K{K}|seed{sd}")]
            feat = [a for sd in cfg.seeds for a in _per_seed(at_k, f"feat:{v.label}|{sc}|K{K}|seed{sd}")]
            if pos:
                groups[(v.name, sc, math.nan if v.sigma is None else v.sigma)] = {"pos": pos, "feat": feat}
    return groups


def _replicates(groups: dict[tuple, dict], kind: str, stats: Sequence[str], n_boot: int, block: int
                ) -> dict[tuple, dict[str, np.ndarray]]:
    """Replicates per group and statistic, every group drawn with ONE plan (paired); groups whose
    arrays differ in length from the first (or hold under 2 values) are drawn with their own."""
    out: dict[tuple, dict[str, np.ndarray]] = {}
    plans: dict[tuple[int, int], BootstrapPlan] = {}
    S = max((len(g[kind]) for g in groups.values()), default=0)
    for key, g in groups.items():
        arrs = g[kind]
        if not arrs or len({len(a) for a in arrs}) != 1 or len(arrs[0]) < 2:
            continue
        x = np.stack(arrs).astype(np.float64)
        if len(x) == 1 and S > 1:  # a baseline: the same errors for every seed
            x = np.repeat(x, S, 0)
        shape = (len(x), x.shape[1])
        if shape not in plans:
            plans[shape] = BootstrapPlan(*shape, n_boot=n_boot, block=block if kind == "pos" else 1, seed=0)
        out[key] = {st: plans[shape].replicates(x, st) for st in stats}
    return out


def _same(a: tuple, b: tuple) -> bool:
    """Group keys equal, NaN sigma equal to NaN sigma."""
    return a[:2] == b[:2] and (a[2] == b[2] or (math.isnan(a[2]) and math.isnan(b[2])))


def interval_rows(name: str, cfg: SweepConfig, variants: list[Variant], full_dim: int,
                  base: dict[str, np.ndarray], units: Sequence[dict[str, np.ndarray]]) -> list[Row]:
    """The interval rows of one world (see the module docstring); ``full_dim``: the descriptor
    dimension without PCA at Table 1's K; ``base``: the baselines' samples, ``units``: each
    (K, seed) unit's. None with ``report.bootstrap: 0``."""
    n_boot = cfg.report.bootstrap
    if not n_boot:
        return []
    K = cfg.report.table_k or max(cfg.ks)
    sig = cfg.report.table_sigma if cfg.report.table_sigma is not None else cfg.sigma_scales[0]
    groups = _collect(variants, cfg, K, sig, base, units)
    pos = _replicates(groups, "pos", POS_STATS, n_boot, cfg.report.bootstrap_block)
    feat = _replicates(groups, "feat", FEAT_STATS, n_boot, 1)
    rows: list[Row] = []

    def add(key: tuple, metric: str, rep: np.ndarray) -> None:
        method, sc, sigma = key
        kk, dd = (0, 0) if sc == "-" else (K, full_dim)
        lo, hi = percentiles(rep)
        rows.extend([Row(name, method, sc, kk, dd, sigma, -1, f"{metric}_ci95_lo", lo),
                     Row(name, method, sc, kk, dd, sigma, -1, f"{metric}_ci95_hi", hi)])

    for key, reps in pos.items():
        for st, rep in reps.items():
            add(key, f"pos_{st}", rep)
        if key[1] != "fused":
            continue
        pairs = (("vision", (key[0], "vision-only", key[2])), ("wsn", ("WSN-only", "-", math.nan)))
        for what, other in pairs:
            o = next((r for k, r in pos.items() if _same(k, other)), None)
            if o is not None:
                for st in POS_STATS:
                    add(key, f"pos_{st}_minus_{what}", reps[st] - o[st])
    for key, reps in feat.items():
        for st, rep in reps.items():
            add(key, f"feat_{st}", rep)
    return rows
