"""Bootstrap confidence intervals of the sweep's error statistics, one implementation for every table.

**What is resampled.** A statistic of the per-step errors (mean, sample std, RMSE) is computed per
codebook seed and averaged over the seeds, as Table 1 does. A replicate draws the seeds with
replacement and, for each drawn seed, the time steps by a circular moving-block bootstrap (blocks
of ``block`` consecutive steps: the errors are correlated over seconds, so single steps would
understate the spread). Feature errors (one per landmark) are resampled with ``block=1``. The
interval is the 2.5 / 97.5 percentile of the replicates.

**Paired differences.** Every filter of a world is evaluated on the same grid steps, so two
methods' errors line up step for step: :func:`paired_interval` applies the SAME draws to both and
gives the interval of the difference of their statistics (e.g. fused minus vision only).

**Across worlds.** :func:`across_worlds` takes one number per world (e.g. the difference of two
methods' seed means) and resamples the worlds: methods are compared across worlds, not only across
the codebook seeds of one world.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

__all__ = ["STATS", "BootstrapPlan", "percentiles", "interval", "paired_interval", "across_worlds"]

STATS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "mean": lambda e: e.mean(-1),
    "std": lambda e: e.std(-1, ddof=1),
    "rmse": lambda e: np.sqrt((e * e).mean(-1)),
}
"""Statistics over the last axis, named as the suffix of the results' metrics (``pos_mean``, ...)."""

_CHUNK = 1 << 22  # gathered entries alive at once


class BootstrapPlan:
    """The draws of ``n_boot`` replicates for ``n_seeds`` seeds of ``n`` steps each: seed indices
    (n_boot, S) and block starts (n_boot, S, ceil(n / block)), from one seeded generator.

    >>> plan = BootstrapPlan(n_seeds=2, n=5, n_boot=3, block=2, seed=0)
    >>> plan.steps(slice(0, 3)).shape          # (replicates, seeds, steps)
    (3, 2, 5)
    """

    def __init__(self, n_seeds: int, n: int, *, n_boot: int = 1000, block: int = 100, seed: int = 0) -> None:
        if n_seeds < 1 or n < 2 or n_boot < 1 or block < 1:
            raise ValueError(f"BootstrapPlan: expected n_seeds >= 1, n >= 2, n_boot >= 1, block >= 1; got "
                             f"{n_seeds}, {n}, {n_boot}, {block}")
        rng = np.random.default_rng(seed)
        self.n, self.n_boot, self.block = n, n_boot, min(block, n)
        self.seed_idx = rng.integers(0, n_seeds, (n_boot, n_seeds))
        self.starts = rng.integers(0, n, (n_boot, n_seeds, -(-n // self.block)))

    def steps(self, rows: slice) -> np.ndarray:
        """Step indices (b, S, n) of the replicates ``rows``: each block continues circularly."""
        off = np.arange(self.block)
        idx = (self.starts[rows][..., None] + off).reshape(*self.starts[rows].shape[:2], -1)[..., : self.n]
        return idx % self.n

    def replicates(self, values: np.ndarray, stat: str) -> np.ndarray:
        """(n_boot,) replicates of ``stat`` averaged over the drawn seeds; ``values`` (S, n)."""
        values = np.asarray(values, dtype=np.float64)
        if values.shape[1] != self.n:
            raise ValueError(f"values: expected (S, {self.n}), got {values.shape}")
        f = STATS[stat]
        out = np.empty(self.n_boot)
        step = max(1, _CHUNK // values.size)
        for a in range(0, self.n_boot, step):
            rows = slice(a, min(a + step, self.n_boot))
            x = values[self.seed_idx[rows][..., None], self.steps(rows)]  # (b, S, n)
            out[rows] = f(x).mean(-1)
        return out


def percentiles(replicates: np.ndarray) -> tuple[float, float]:
    """The 95 % percentile interval (2.5 %, 97.5 %) of bootstrap replicates."""
    lo, hi = np.percentile(replicates, [2.5, 97.5])
    return float(lo), float(hi)


def _stack(per_seed: Sequence[np.ndarray]) -> np.ndarray:
    lens = {len(e) for e in per_seed}
    if len(lens) != 1:
        raise ValueError(f"per-seed errors differ in length {sorted(lens)}: they must share the grid steps")
    return np.stack([np.asarray(e, dtype=np.float64) for e in per_seed])


def interval(per_seed: Sequence[np.ndarray], stat: str, *, n_boot: int = 1000, block: int = 100,
             seed: int = 0) -> tuple[float, float, float]:
    """The seed mean of ``stat`` over ``per_seed`` error arrays (S of (n,)) and its 95 % interval.

    >>> e = [np.linspace(0.0, 1.0, 400), np.linspace(0.1, 1.1, 400)]
    >>> v, lo, hi = interval(e, "mean", block=20)
    >>> round(v, 3), lo < v < hi
    (0.55, True)
    """
    x = _stack(per_seed)
    rep = BootstrapPlan(len(x), x.shape[1], n_boot=n_boot, block=block, seed=seed).replicates(x, stat)
    return (float(STATS[stat](x).mean()), *percentiles(rep))


def paired_interval(a: Sequence[np.ndarray], b: Sequence[np.ndarray], stat: str, *, n_boot: int = 1000,
                    block: int = 100, seed: int = 0) -> tuple[float, float, float]:
    """``stat(a) - stat(b)`` (seed means) and its 95 % interval, both resampled with the SAME draws
    (seeds and steps). ``b`` may hold one array (a baseline that does not depend on the seed): it
    is then paired with every seed of ``a``.

    >>> rng = np.random.default_rng(0)
    >>> base = rng.random(500)
    >>> d, lo, hi = paired_interval([base + 0.1, base + 0.1], [base], "mean", block=10)
    >>> round(d, 6), round(lo, 6), round(hi, 6)   # a constant shift: no spread at all
    (0.1, 0.1, 0.1)
    """
    xa, xb = _stack(a), _stack(b)
    if len(xb) == 1:
        xb = np.repeat(xb, len(xa), 0)
    if xa.shape != xb.shape:
        raise ValueError(f"paired_interval: shapes differ, {xa.shape} and {xb.shape}")
    plan = BootstrapPlan(len(xa), xa.shape[1], n_boot=n_boot, block=block, seed=seed)
    rep = plan.replicates(xa, stat) - plan.replicates(xb, stat)
    return (float(STATS[stat](xa).mean() - STATS[stat](xb).mean()), *percentiles(rep))


def across_worlds(values: Sequence[float], *, n_boot: int = 10000,
                  seed: int = 0) -> tuple[float, float, float]:
    """The mean over worlds of one number per world and its 95 % interval, the worlds resampled.

    >>> across_worlds([1.0, 1.0, 1.0])
    (1.0, 1.0, 1.0)
    """
    v = np.asarray([x for x in values if np.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return float("nan"), float("nan"), float("nan")
    rep = v[np.random.default_rng(seed).integers(0, v.size, (n_boot, v.size))].mean(1)
    return (float(v.mean()), *percentiles(rep))
