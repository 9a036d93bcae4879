r"""SSA-VLAD's sigma from the map's descriptor statistics: the "spread" rule.

The Gaussian weights of Eqs. 3-4 spread each descriptor over its attributed centers; how far depends
on sigma relative to the gaps between a descriptor's distances to its centers, which differ between
feature types (sparse DoG SIFT, dense RootSIFT). The rule fixes the spread instead of the scale:
sigma is the one at which the mean, over the map's training descriptors, of the **perplexity**

.. math::  \mathrm{PP}_n = \exp\Big(-\sum_i w_{ni} \log w_{ni}\Big)

(the effective number of centers that share descriptor ``n``'s weight: 1 for a hard assignment,
``m`` for ``m`` equal weights) equals a target written in advance. The mean grows with sigma (each
descriptor's weights are a softmax of ``-d^2 / 2\sigma^2``, whose entropy grows with the
temperature), so a bisection in log sigma finds it. No retrieval recall enters the rule.

>>> w = torch.tensor([[[1.0, 0.0, 0.0], [0.5, 0.5, 0.0], [0.0, 0.0, 0.0]]])
>>> weight_perplexity(w)                          # a zero row (in no sphere) has none: nan
tensor([[1., 2., nan]])
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Literal

import numpy as np
import torch

from ..codebook import Codebook
from .aggregation import squared_distances
from .assignment import sphere_prepare, sphere_weights

__all__ = ["weight_perplexity", "mean_perplexity", "spread_sigma_scale", "SPREAD_SAMPLE"]

SPREAD_SAMPLE = 20_000  # map descriptors the rule reads (a seeded subsample): the mean is stable to ~0.01


def weight_perplexity(W: torch.Tensor) -> torch.Tensor:
    """(B, N) perplexity ``exp(H)`` of each row of weights ``W`` (B, N, K) that sums to 1 (Eq. 4);
    ``nan`` for an all-zero row (a descriptor inside no hypersphere, dropped)."""
    ent = -torch.special.xlogy(W, W).sum(-1)
    return torch.where(W.sum(-1) > 0, ent.exp(), torch.full_like(ent, math.nan))


def _perplexity_at(x: torch.Tensor, codebook: Codebook, radius: Literal["max"] | float
                   ) -> Callable[[float], float]:
    """``sigma -> mean weight perplexity`` of descriptors ``x`` (N, D), over those inside at least one
    hypersphere (Eq. 2, the codebook's ``radius``); the distances and the attribution are computed
    once here, each call only reweights (float64)."""
    c = codebook.centers.to(torch.float64)
    d2 = squared_distances(x.to(c.device, torch.float64)[None], c)
    prep = sphere_prepare(d2, codebook.radius(radius).to(c), "drop", inplace=True)
    mask = torch.ones(d2.shape[:2], dtype=torch.bool, device=c.device)

    def at(sigma: float) -> float:
        pp = weight_perplexity(sphere_weights(prep, mask, sigma)[0])
        return float(pp[~pp.isnan()].mean()) if bool((~pp.isnan()).any()) else math.nan

    return at


def mean_perplexity(x: torch.Tensor, codebook: Codebook, sigmas: torch.Tensor | list[float], *,
                    radius: Literal["max"] | float = "max") -> torch.Tensor:
    """Mean weight perplexity of descriptors ``x`` (N, D) at each absolute ``sigma`` (S,) -> (S,),
    over the descriptors inside at least one hypersphere (Eq. 2, the codebook's ``radius``). One
    distance pass and one attribution; each sigma only reweights (float64)."""
    at = _perplexity_at(x, codebook, radius)
    sig = torch.as_tensor(sigmas, dtype=torch.float64).reshape(-1).tolist()  # (S,) sigmas, not data
    return torch.tensor([at(s) for s in sig], dtype=torch.float64)


def spread_sigma_scale(
    codebook: Codebook, descriptors: np.ndarray | torch.Tensor, target: float = 3.0, *,
    radius: Literal["max"] | float = "max", sample: int = SPREAD_SAMPLE, seed: int = 0,
    lo: float = 0.01, hi: float = 10.0, steps: int = 30,
) -> tuple[float, float]:
    """The "spread" rule (module docstring): SSA-VLAD's sigma scale (in multiples of the codebook's
    median nearest-center distance, ``stats["nn_dist_median"]``, as :class:`~.SSAVLAD`'s ``"auto"``)
    at which the map descriptors' mean weight perplexity is ``target``.

    Args:
        codebook: with Eq. 1 statistics (:meth:`~ssavlad_torch.codebook.Codebook.fit_stats`).
        descriptors: (N, D) the map's training descriptors; a seeded subsample of ``sample`` rows is
            read (all when ``N <= sample``): the memory is ``sample x K`` distances.
        target: the effective number of centers, >= 1.
        lo, hi, steps: the bisection's bracket of scales (log scale) and its number of halvings.

    Returns:
        ``(scale, mean perplexity at that scale)``.

    Raises:
        ValueError: ``target`` outside what the bracket reaches (both ends named), or no
            ``nn_dist_median``.

    >>> g = torch.Generator().manual_seed(0)
    >>> x = torch.randn(400, 4, generator=g, dtype=torch.float64)
    >>> cb = Codebook(x[:8].clone()).fit_stats(x)
    >>> s, pp = spread_sigma_scale(cb, x, 2.0)
    >>> round(pp, 3)
    2.0
    """
    med = codebook.stats.get("nn_dist_median")
    if med is None:
        raise ValueError("spread_sigma_scale: the codebook has no stats['nn_dist_median']: "
                         "call fit_stats() first")
    if not target >= 1:
        raise ValueError(f"sigma_spread: expected a number of centers >= 1, got {target}")
    x = torch.as_tensor(descriptors)
    if x.ndim != 2 or x.shape[1] != codebook.D:
        raise ValueError(f"descriptors: expected shape (N, D={codebook.D}), got {tuple(x.shape)}")
    if x.shape[0] > sample:
        pick = np.sort(np.random.default_rng(seed).choice(x.shape[0], sample, replace=False))
        x = x[torch.from_numpy(pick)]
    pp_at = _perplexity_at(x, codebook, radius)  # one distance pass for the whole bisection
    at = lambda s: pp_at(s * med)  # noqa: E731
    f_lo, f_hi = at(lo), at(hi)
    if not f_lo <= target <= f_hi:
        raise ValueError(f"sigma_spread: target {target:g} is outside the mean perplexity "
                         f"[{f_lo:.3g}, {f_hi:.3g}] reached by sigma scales [{lo:g}, {hi:g}]")
    a, b = math.log(lo), math.log(hi)
    for _ in range(steps):
        m = 0.5 * (a + b)
        if at(math.exp(m)) < target:
            a = m
        else:
            b = m
    s = math.exp(0.5 * (a + b))
    return s, at(s)
