"""Chi-square gating of measurements by their normalised innovation squared (NIS).

An update whose NIS ``y^T S^{-1} y`` exceeds the ``gate`` quantile of the chi-square distribution
with as many degrees of freedom as present measurement components is rejected: the state keeps its
value. With a Gaussian innovation, ``1 - gate`` is the probability of rejecting a true measurement.

>>> round(chi2_quantile(0.999, 2), 6)  # 2 ln 1000, exact for two degrees of freedom
13.815511
>>> [round(t, 3) for t in gate_table(0.95, 2)]  # index: number of present components
[inf, 3.841, 5.991]
"""

from __future__ import annotations

import functools

import torch

__all__ = ["chi2_quantile", "gate_table", "gate_thresholds"]


@functools.lru_cache(maxsize=256)
def chi2_quantile(p: float, dof: int) -> float:
    """Quantile of the chi-square distribution (the Mahalanobis gate threshold), without scipy.

    Bisection on the CDF ``P(dof/2, q/2)`` (``torch.special.gammainc``, the regularised lower
    incomplete gamma function) in float64, to a relative width of 1e-15.

    Args:
        p: probability in (0, 1), e.g. 0.999.
        dof: degrees of freedom >= 1.
    """
    if not 0.0 < p < 1.0:
        raise ValueError(f"gate: expected a probability in (0, 1), got {p}")
    if int(dof) < 1:
        raise ValueError(f"dof: expected >= 1, got {dof}")
    k = torch.tensor(0.5 * int(dof), dtype=torch.float64)

    def cdf(q: float) -> float:
        return float(torch.special.gammainc(k, torch.tensor(0.5 * q, dtype=torch.float64)))

    lo, hi = 0.0, max(1.0, 2.0 * dof)
    while cdf(hi) < p:
        lo, hi = hi, 2.0 * hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if cdf(mid) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-15 * hi:
            break
    return 0.5 * (lo + hi)


@functools.lru_cache(maxsize=64)
def gate_table(gate: float, m: int) -> tuple[float, ...]:
    """Gate thresholds (m + 1,) indexed by the number of present components (index 0: nothing
    present, an infinite threshold: such a trajectory is inactive anyway)."""
    return (float("inf"),) + tuple(chi2_quantile(gate, k) for k in range(1, m + 1))


@functools.lru_cache(maxsize=64)
def gate_thresholds(gate: float, m: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """:func:`gate_table` as a (m + 1,) tensor, for indexing by the present count inside kernels."""
    return torch.tensor(gate_table(gate, m), dtype=dtype, device=device)
