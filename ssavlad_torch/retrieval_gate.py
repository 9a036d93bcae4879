r"""Filter-gated retrieval: the filter's predicted position restricts the keyframes a query may match.

Where the map has poses, a prior position :math:`\mu` with covariance :math:`P` (the EKF's state at
the query's time, from measurements up to then) gives each keyframe :math:`p_j` its squared
Mahalanobis distance

.. math::  d^2_j = (p_j - \mu)^\top (P + \sigma_0^2 I)^{-1} (p_j - \mu)

(:math:`\sigma_0`: the keyframe spread the vision fix already adds), and keyframes with
:math:`d^2_j > \chi^2_2(p)` are gated out before the top-k search (:func:`mahalanobis_d2`,
:func:`gated_localize`). A query whose gate holds no keyframe at all is answered without the gate
(the prior may be wrong: a lost filter must be able to recover) and counted (``fallback``); a query
without features stays an invalid fix.

>>> import torch
>>> d2 = mahalanobis_d2(torch.tensor([[0.0, 0.0], [3.0, 0.0]]), torch.zeros(1, 2), torch.eye(2)[None])
>>> d2.tolist()
[[0.0, 9.0]]
"""

from __future__ import annotations

import torch

from ._checks import check_shape
from .ekf.gating import chi2_quantile
from .retrieval import KeyframeDatabase, VisionFix

__all__ = ["mahalanobis_d2", "gated_localize"]


def mahalanobis_d2(db_xy: torch.Tensor, prior_xy: torch.Tensor, prior_cov: torch.Tensor,
                   sigma0: float = 0.0) -> torch.Tensor:
    """(Q, M) squared Mahalanobis distances of the M keyframes ``db_xy`` (M, 2) from each prior
    ``prior_xy`` (Q, 2), ``prior_cov`` (Q, 2, 2) (plus ``sigma0² I``), float64, by one Cholesky per query."""
    mu = torch.as_tensor(prior_xy, dtype=torch.float64)
    check_shape(mu, "prior_xy", ("Q", 2))
    cov = torch.as_tensor(prior_cov, dtype=torch.float64)
    check_shape(cov, "prior_cov", ("Q", 2, 2), Q=mu.shape[0])
    p = torch.as_tensor(db_xy, dtype=torch.float64)[:, :2]
    L = torch.linalg.cholesky(cov + sigma0**2 * torch.eye(2, dtype=torch.float64))
    r = (p.unsqueeze(0) - mu.unsqueeze(1)).transpose(1, 2)  # (Q, 2, M)
    y = torch.linalg.solve_triangular(L, r, upper=False)
    return (y * y).sum(1)


@torch.no_grad()
def gated_localize(db: KeyframeDatabase, queries: torch.Tensor, prior_xy: torch.Tensor,
                   prior_cov: torch.Tensor, *, p: float = 0.99, k: int = 5, temperature: float = 0.02,
                   sigma0: float = 0.5) -> tuple[VisionFix, torch.Tensor]:
    """Vision fixes (:meth:`~ssavlad_torch.retrieval.KeyframeDatabase.localize`) from the keyframes
    inside each query's gate (module docstring).

    Args:
        db: a database with poses (M keyframes).
        queries: (Q, F) descriptors; prior_xy (Q, 2), prior_cov (Q, 2, 2): the filter's prediction.
        p: the gate's probability (threshold ``chi2_quantile(p, 2)``).
        k, temperature, sigma0: as in ``localize``.

    Returns:
        the fixes and ``fallback`` (Q,) bool: the gate held no keyframe, so the query was answered
        without it.
    """
    if db.poses is None:
        raise ValueError("gated_localize: this database has no keyframe poses")
    q = torch.as_tensor(queries)
    d = db.descriptors.to(q.device, q.dtype)
    k = min(k, d.shape[0])
    inside = mahalanobis_d2(db.poses[:, :2], prior_xy, prior_cov, sigma0).to(q.device) <= chi2_quantile(p, 2)
    fallback = ~inside.any(1)
    inside |= fallback.unsqueeze(1)
    sims, idx = [], []
    for s0 in range(0, q.shape[0], db.chunk):  # chunks bound the (chunk, M) similarity block
        s = q[s0:s0 + db.chunk] @ d.T
        s = s.masked_fill(~inside[s0:s0 + db.chunk], float("-inf"))
        v, i = s.topk(k, dim=1)
        sims.append(v)
        idx.append(i)
    sim, ix = torch.cat(sims), torch.cat(idx)
    # fewer than k keyframes inside: the -inf slots repeat the best one with zero weight
    sim = torch.where(torch.isinf(sim), torch.full_like(sim, -1e9), sim)
    valid = q.abs().sum(1) > 0
    return db.fix_from(sim, ix, valid, temperature=temperature, sigma0=sigma0), fallback
