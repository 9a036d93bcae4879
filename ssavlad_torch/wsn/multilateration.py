"""Batched least-squares multilateration (Levenberg-Marquardt) from ranges to known anchors.

Per fix ``q``: minimise ``sum_a w_qa (||x_q - p_a|| - r_qa)^2`` over the anchors ``a`` with a range
(``w = 1 / sigma_r^2``), all fixes at once: ``J`` (Q, A, 2), the 2x2 normal equations solved in
closed form, a per-fix damping ``lambda`` (divided by 10 on an accepted step, multiplied by 10 on a
rejected one). With ``huber=c`` the squared residuals become Huber's loss of the normalised residual
``z = sqrt(w) res`` (quadratic up to ``|z| = c``, linear beyond: an anchor behind a wall pulls less),
solved by iteratively reweighted least squares inside the same LM steps (weight ``min(1, c / |z|)``).
The fix covariance is the Gauss-Newton ``(J^T W J)^{-1}`` at the solution (ranges
assumed independent), the R the EKF takes (times a calibrated factor, see ``radio_calibration``).
"""

from __future__ import annotations

import torch

__all__ = ["multilaterate"]


def _normal(x, anchor_xy, r, w, huber=None):
    diff = x[:, None, :] - anchor_xy[None]  # (Q, A, 2)
    dist = diff.norm(dim=-1).clamp_min(1e-9)
    J = diff / dist[..., None]
    res = dist - r
    if huber is None:
        cost = (w * res**2).sum(-1)
    else:
        a = (w.sqrt() * res).abs()
        cost = 2 * torch.where(a <= huber, 0.5 * a**2, huber * a - 0.5 * huber**2).sum(-1)
        w = w * (huber / a.clamp_min(1e-12)).clamp_max(1.0)  # IRLS weight
    JtJ = torch.einsum("qa,qai,qaj->qij", w, J, J)
    Jtr = torch.einsum("qa,qai,qa->qi", w, J, res)
    return cost, JtJ, Jtr


def _solve2(M: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    det = M[:, 0, 0] * M[:, 1, 1] - M[:, 0, 1] * M[:, 1, 0]
    inv = torch.stack([torch.stack([M[:, 1, 1], -M[:, 0, 1]], -1),
                       torch.stack([-M[:, 1, 0], M[:, 0, 0]], -1)], -2) / det[:, None, None]
    return (inv @ b[..., None])[..., 0]


def multilaterate(
    anchor_xy: torch.Tensor, ranges: torch.Tensor, sd: torch.Tensor, x0: torch.Tensor, *,
    min_anchors: int = 3, n_iter: int = 30, lam0: float = 1e-3, huber: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Multilaterate every fix.

    Args:
        anchor_xy: (A, 2) anchor positions (finite).
        ranges: (Q, A) ranges (m), NaN where an anchor has none.
        sd: (Q, A) range standard deviations (m).
        x0: (Q, 2) starting points (e.g. the weighted centroid).
        min_anchors: fixes with fewer ranges are not solved (``valid`` False).
        n_iter: LM iterations; lam0: the initial damping.
        huber: Huber's threshold on the normalised residual, or None (least squares).

    Returns:
        ``(xy (Q, 2), cov (Q, 2, 2), valid (Q,))``.

    Example:
        >>> a = torch.tensor([[0.0, 0.0], [4.0, 0.0], [0.0, 3.0]], dtype=torch.float64)
        >>> r = torch.tensor([[5.0, 3.0, 4.0]], dtype=torch.float64)
        >>> xy, cov, ok = multilaterate(a, r, torch.ones_like(r), torch.tensor([[1.0, 1.0]]).double())
        >>> [round(v, 6) for v in xy[0].tolist()], ok.tolist()
        ([4.0, 3.0], [True])
    """
    bad = torch.nonzero(~torch.isfinite(anchor_xy).all(-1)).flatten()
    if len(bad):
        raise ValueError(f"anchor_xy: anchor {int(bad[0])} has a non-finite position")
    have = torch.isfinite(ranges) & torch.isfinite(sd) & (sd > 0)
    w = torch.where(have, 1.0 / torch.where(have, sd, torch.ones_like(sd)) ** 2, torch.zeros_like(sd))
    r = torch.nan_to_num(ranges, nan=0.0)
    valid = (have.sum(-1) >= min_anchors) & torch.isfinite(x0).all(-1)
    x = torch.nan_to_num(x0.to(ranges.dtype), nan=0.0).clone()
    lam = torch.full((x.shape[0],), lam0, dtype=x.dtype, device=x.device)
    eye = torch.eye(2, dtype=x.dtype, device=x.device)
    cost, JtJ, Jtr = _normal(x, anchor_xy, r, w, huber)
    for _ in range(n_iter):  # iterations of the solver; every fix in each
        diag = torch.diagonal(JtJ, dim1=-2, dim2=-1)
        M = JtJ + lam[:, None, None] * (eye * diag[:, None, :] + 1e-12 * eye)
        x_new = x - _solve2(M, Jtr)
        c_new, JtJ_n, Jtr_n = _normal(x_new, anchor_xy, r, w, huber)
        acc = torch.isfinite(c_new) & (c_new <= cost)
        x = torch.where(acc[:, None], x_new, x)
        cost = torch.where(acc, c_new, cost)
        JtJ = torch.where(acc[:, None, None], JtJ_n, JtJ)
        Jtr = torch.where(acc[:, None], Jtr_n, Jtr)
        lam = torch.where(acc, lam / 10, lam * 10).clamp(1e-9, 1e9)
    det = JtJ[:, 0, 0] * JtJ[:, 1, 1] - JtJ[:, 0, 1] ** 2
    valid = valid & (det > 0) & torch.isfinite(x).all(-1)
    # inv_ex: a J^T W J that is singular to LAPACK although det > 0 in rounding (near-collinear
    # anchors) is a fix not solved, not an exception; the other fixes' covariances are inv's.
    cov, info = torch.linalg.inv_ex(torch.where(valid[:, None, None], JtJ, eye.expand_as(JtJ)))
    valid = valid & (info == 0)
    cov = torch.where(valid[:, None, None], cov, eye.expand_as(cov))
    nan = torch.full_like(x, float("nan"))
    return torch.where(valid[:, None], x, nan), cov, valid
