"""Kernels on batch-first storage, any state size: ``x`` (B, n), ``P`` (B, n, n).

Batched matmuls and LAPACK Cholesky: fewer, larger operations than the unrolled batch-last kernels
(:mod:`.batch_last`), so less per-call overhead for a small batch or a large (EKF-SLAM) state. Pure
functions of tensors; the caller keeps the old state where an update is not accepted. Only the pose
block moves in a time update: landmark and bias columns are static, so their cross terms with the
pose become ``F P_p*`` and their own block is unchanged.
"""

from __future__ import annotations

import torch

from ..geometry import POSE_DIM, wrap_angle
from . import _smallmat as sm
from .first_estimates import shift_transition
from .motion_adapter import transition_grids

__all__ = ["sym", "add_pose_noise", "predict", "compose", "update"]


def sym(P: torch.Tensor) -> torch.Tensor:
    """``(P + P^T) / 2`` over the last two dimensions."""
    return 0.5 * (P + P.transpose(-1, -2))


def add_pose_noise(P: torch.Tensor, Q: torch.Tensor) -> torch.Tensor:
    """``P`` (B, n, n) with ``Q`` (B, 3, 3) added to its pose block."""
    P = P.clone()
    P[:, :POSE_DIM, :POSE_DIM] += Q
    return P


def _with_pose_block(x: torch.Tensor, P: torch.Tensor, pose: torch.Tensor, Ppp: torch.Tensor,
                     F: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The state with pose ``pose`` (B, 3), pose covariance ``Ppp`` (B, 3, 3) and pose cross terms
    ``F P_p*``, the rest unchanged."""
    if x.shape[1] == POSE_DIM:
        return pose, Ppp
    cross = F @ P[:, :POSE_DIM, POSE_DIM:]
    top = torch.cat([Ppp, cross], dim=2)
    bottom = torch.cat([cross.transpose(1, 2), P[:, POSE_DIM:, POSE_DIM:]], dim=2)
    return torch.cat([pose, x[:, POSE_DIM:]], dim=1), torch.cat([top, bottom], dim=1)


def predict(motion, x: torch.Tensor, P: torch.Tensor, u: torch.Tensor,
            Q_add: torch.Tensor | None,
            shift: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Time update (Eq. 12): ``x <- f(x, u)``, ``P_pp <- F P_pp F^T + Q (+ Q_add)``, ``P_p* <- F P_p*``.

    Args:
        x: (B, n), P: (B, n, n), u: (B, k).
        Q_add: (3, 3) or (B, 3, 3) extra process noise, or None.
        shift: (B, 2) first-estimates shift of ``F`` (:func:`.first_estimates.shift_transition`), or None.
    """
    pose, Fe, Qe = transition_grids(motion, x, u)
    like = x[:, 0]
    F, Q = sm.batch_matrix(Fe, like), sm.batch_matrix(Qe, like)
    if shift is not None:
        F = shift_transition(F, shift)
    if Q_add is not None:
        Q = Q + Q_add
    Ppp = sym(F @ P[:, :POSE_DIM, :POSE_DIM] @ F.transpose(1, 2) + Q)
    return _with_pose_block(x, P, torch.stack(pose, 1), Ppp, F)


def compose(x: torch.Tensor, P: torch.Tensor, pose: torch.Tensor, Phi: torch.Tensor,
            Qc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """W time updates as one: the pose after them (B, 3), their composite Jacobian ``Phi`` and
    accumulated noise ``Qc`` (B, 3, 3) (:meth:`~ssavlad_torch.motion.DiffDrive.propagate`)."""
    Ppp = sym(Phi @ P[:, :POSE_DIM, :POSE_DIM] @ Phi.transpose(1, 2) + Qc)
    x_new = x.clone()
    x_new[:, :POSE_DIM] = pose
    P_new = P.clone()
    P_new[:, :POSE_DIM, :POSE_DIM] = Ppp
    if x.shape[1] > POSE_DIM:
        cross = Phi @ P[:, :POSE_DIM, POSE_DIM:]
        P_new[:, :POSE_DIM, POSE_DIM:] = cross
        P_new[:, POSE_DIM:, :POSE_DIM] = cross.transpose(1, 2)
    return x_new, P_new


def update(model, aux, x: torch.Tensor, P: torch.Tensor, z: torch.Tensor, R: torch.Tensor,
           a: torch.Tensor | None, x_lin: torch.Tensor | None = None):
    """Measurement update (Eq. 13) in Joseph form.

    Args:
        model, aux: the observation model and the second argument of its ``h`` / ``jacobian``.
        x: (B, n), P: (B, n, n), z: (B, m), R: (m, m) or (B, m, m).
        a: (B, m) presence weights (1 present, 0 missing), or None when every component is present.
            Missing components get zero rows of ``H`` and of the residual and a unit block of R.
        x_lin: (B, n) where ``H`` is evaluated (first-estimates Jacobians, :mod:`.first_estimates`);
            None: at ``x``. The residual is always at ``x``.

    Returns:
        new x, new P, innovation y (B, m), nis (B,), Cholesky ok (B,), S and its factor L (B, m, m)
        (L is the identity where ``ok`` is False).
    """
    B, n = x.shape
    m = model.dim
    R = R.expand(B, m, m) if R.ndim == 2 else R
    zhat = model.h(x, aux)
    H = model.jacobian(x if x_lin is None else x_lin, aux)
    if a is None:
        y = model.residual(z, zhat)
        Rm = R
    else:
        y = model.residual(torch.where(a > 0, z, zhat), zhat) * a
        Rm = R * (a[:, :, None] * a[:, None, :]) + torch.diag_embed(1.0 - a)
        H = H * a[:, :, None]
    PHt = P @ H.transpose(1, 2)
    S = sym(H @ PHt + Rm)
    L, info = torch.linalg.cholesky_ex(S)
    ok = info == 0
    L = torch.where(ok[:, None, None], L, torch.eye(m, dtype=x.dtype, device=x.device))
    HP = PHt.transpose(1, 2)
    Kt = torch.cholesky_solve(HP, L)  # (B, m, n) = S^-1 H P = K^T
    w = torch.linalg.solve_triangular(L, y[:, :, None], upper=False)[:, :, 0]
    nis = (w * w).sum(-1)
    K = Kt.transpose(1, 2)
    x_new = x + (K @ y[:, :, None])[:, :, 0]
    x_new[:, 2] = wrap_angle(x_new[:, 2])
    AP = P - K @ HP  # Joseph form, factored as in the batch-last kernel
    P_new = sym(torch.baddbmm(AP, AP @ H.transpose(1, 2) - K @ Rm, Kt, alpha=-1.0))
    return x_new, P_new, y, nis, ok, S, L
