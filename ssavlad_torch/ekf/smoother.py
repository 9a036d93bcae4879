"""Batched Rauch-Tung-Striebel (RTS) smoother over a filter run: B trajectories at once.

A filter estimates the state at step k from the measurements up to k. A smoother uses all of them,
before and after: offline, for evaluation, or to build a map from a mapping run. The RTS smoother
is one backward pass over what the forward filter stored (Rauch, Tung and Striebel 1965; Saerkkae,
*Bayesian Filtering and Smoothing*, ch. 9; FilterPy's ``KalmanFilter.rts_smoother``).

What the forward pass must keep, per step k (shapes (B, T, n) and (B, T, n, n)):

- the filtered mean and covariance ``x_k|k``, ``P_k|k`` (after the updates of step k);
- the predicted mean and covariance ``x_k|k-1``, ``P_k|k-1`` (after the time update into k,
  Eq. 12, before any update of step k);
- the Jacobian ``F_k`` of the time update from k - 1 into k.

The backward pass starts at the last step (the smoothed estimate there *is* the filtered one) and
runs to the first::

    C_k     = P_k|k F_k+1^T P_k+1|k^-1                      (the smoother gain)
    x_k|T   = x_k|k + C_k (x_k+1|T - x_k+1|k)               (heading difference wrapped)
    P_k|T   = P_k|k + C_k (P_k+1|T - P_k+1|k) C_k^T

For a linear model this is the exact posterior given all measurements; for the EKF it is the
extended RTS smoother (linearised at the filtered estimates). It is a loop over time steps only;
every operation is batched over trajectories, and ``C_k`` comes from a Cholesky solve (no inverse).

The predicted quantities are deterministic functions of the filtered ones and the motion input:
``x_k|k-1 = f(x_k-1|k-1, u_k)``, ``F_k = df/dx`` there, ``P_k|k-1 = F_k P_k-1|k-1 F_k^T + Q_k``.
:func:`motion_priors` recomputes them, so a run that recorded its filtered poses and covariances
at every step (``run_filter(..., record_cov=True)``) has all the smoother needs: no extra storage
inside the filter. That holds when the motion model is the only process noise of the pose (a
pose-only state; a covariance inflation after a heading loss, :class:`~ssavlad_torch.fusion.Reacquire`,
is already in the recorded filtered covariance of its step). With landmark or bias columns in the
state, smoothing the pose block alone ignores their cross-covariances: it is then an approximation.

Trajectories of different lengths: steps where ``valid`` is False (padding after a trajectory's
end) are left as they are, and a trajectory's last valid step starts its backward pass.

>>> import torch
>>> # A 1-D random walk observed once, at step 0 (x = 1, P = 1), then two steps of prediction with q = 1.
>>> x = torch.tensor([[[1.0], [1.0], [1.0]]], dtype=torch.float64)
>>> P = torch.tensor([[[[1.0]], [[2.0]], [[1.0]]]], dtype=torch.float64)  # an exact fix at step 2: P = 1
>>> xs, Ps = rts_smooth(x, P, x, torch.tensor([[[[1.0]], [[2.0]], [[3.0]]]], dtype=torch.float64),
...                     torch.ones(1, 3, 1, 1, dtype=torch.float64), angle_dims=())
>>> [round(v, 6) for v in Ps.flatten().tolist()]
[0.777778, 1.111111, 1.0]
"""

from __future__ import annotations

from typing import Sequence

import torch

from .._checks import check_shape
from ..geometry import POSE_DIM, wrap_angle

__all__ = ["rts_smooth", "motion_priors", "smooth_poses"]


def _rows(F: torch.Tensor, M: torch.Tensor) -> torch.Tensor:
    """``Fbar M`` for ``Fbar = blockdiag(F, I)``: F (B, p, p) acting on the first p rows of M (B, n, k)."""
    p = F.shape[-1]
    if p == M.shape[1]:
        return F @ M
    return torch.cat([F @ M[:, :p], M[:, p:]], 1)


def _check_inputs(x, P, x_prior, P_prior, F, valid, Q) -> torch.Tensor:
    """:func:`rts_smooth`'s shapes checked; returns ``valid`` (all True where None)."""
    B, T, n = x.shape
    p = F.shape[-1]
    check_shape(P, "P", ("B", "T", "n", "n"), B=B, T=T, n=n)
    check_shape(x_prior, "x_prior", ("B", "T", "n"), B=B, T=T, n=n)
    check_shape(F, "F", ("B", "T", "p", "p"), B=B, T=T, p=p)
    if p > n:
        raise ValueError(f"F: expected (B, T, p, p) with p <= n={n}, got {tuple(F.shape)}")
    if P_prior is None:
        if Q is None:
            raise ValueError("Q: needed when P_prior is None")
        check_shape(Q, "Q", ("B", "T", "p", "p"), B=B, T=T, p=p)
    else:
        check_shape(P_prior, "P_prior", ("B", "T", "n", "n"), B=B, T=T, n=n)
    if valid is None:
        valid = torch.ones(B, T, dtype=torch.bool, device=x.device)
    check_shape(valid, "valid", ("B", "T"), B=B, T=T)
    return valid


def rts_smooth(
    x: torch.Tensor,
    P: torch.Tensor,
    x_prior: torch.Tensor,
    P_prior: torch.Tensor | None,
    F: torch.Tensor,
    valid: torch.Tensor | None = None,
    *,
    angle_dims: Sequence[int] = (2,),
    Q: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The RTS backward pass over B filter runs at once (see the module docstring).

    Args:
        x: (B, T, n) filtered means ``x_k|k``.
        P: (B, T, n, n) filtered covariances ``P_k|k``.
        x_prior: (B, T, n) predicted means ``x_k|k-1`` (step 0's is unused).
        P_prior: (B, T, n, n) predicted covariances ``P_k|k-1`` (step 0's is unused), or None:
            recomputed at each step as ``Fbar P_k-1|k-1 Fbar^T + Q_k``, which bounds the memory to
            the filtered covariances (an EKF-SLAM state of 3 + 2 L columns).
        F: (B, T, n, n) Jacobian of the time update from k - 1 into k (step 0's is unused); or
            (B, T, p, p), p < n: the Jacobian of the first p columns, the others static
            (``Fbar = blockdiag(F, I)``: EKF-SLAM's landmark columns, identity transition, no noise).
        valid: (B, T) bool, False on padding after a trajectory's end (default: all valid).
        angle_dims: state components that are angles: their differences are wrapped to
            (-pi, pi] and so are their smoothed values (default: the heading of a pose state).
        Q: (B, T, p, p) the process noise of the first p columns, with ``P_prior=None`` only.

    A column whose predicted variance is zero (a SLAM landmark not yet initialised: zeros in its
    rows of P) gets a unit variance in the factorisation, so its column of the gain is zero and
    the others are the gain of the reduced state.

    Returns:
        Smoothed means (B, T, n) and covariances (B, T, n, n) (symmetrised), in ``x``'s dtype.

    Raises:
        ValueError: on mismatched shapes, or a predicted covariance that is not positive definite.
    """
    B, T, n = x.shape
    p = F.shape[-1]
    valid = _check_inputs(x, P, x_prior, P_prior, F, valid, Q)
    angles = torch.zeros(n, dtype=torch.bool, device=x.device)
    angles[list(angle_dims)] = True
    eye = torch.eye(n, dtype=x.dtype, device=x.device)
    eye_p = torch.eye(p, dtype=x.dtype, device=x.device)
    xs = x.clone()
    Ps = P.clone()
    for k in range(T - 2, -1, -1):
        nxt = valid[:, k + 1] & valid[:, k]  # a later step to smooth from
        # Padding and the unused step-0 priors may hold anything: give them a harmless identity.
        Fk = torch.where(nxt[:, None, None], F[:, k + 1], eye_p)
        FP = _rows(Fk, P[:, k])  # Fbar P_k|k
        if P_prior is None:
            Pp = _rows(Fk, FP.transpose(1, 2)).transpose(1, 2)
            Pp = torch.cat([torch.cat([Pp[:, :p, :p] + Q[:, k + 1], Pp[:, :p, p:]], 2), Pp[:, p:]], 1)
            Pp = 0.5 * (Pp + Pp.transpose(1, 2))
        else:
            Pp = P_prior[:, k + 1]
        Pp = torch.where(nxt[:, None, None], Pp, eye)
        Pp = Pp + torch.diag_embed((Pp.diagonal(dim1=1, dim2=2) == 0).to(x.dtype))  # static, unknown
        L, info = torch.linalg.cholesky_ex(Pp)
        if bool((info[nxt] != 0).any()):
            b = int(torch.nonzero(nxt & (info != 0))[0])
            raise ValueError(f"P_prior[{b}, {k + 1}]: not positive definite")
        Ct = torch.cholesky_solve(FP, L)  # (B, n, n) = P_prior^-1 Fbar P = C^T
        C = Ct.transpose(1, 2)
        dx = xs[:, k + 1] - x_prior[:, k + 1]
        dx = torch.where(angles, wrap_angle(dx), dx)
        x_new = x[:, k] + (C @ dx[:, :, None])[:, :, 0]
        x_new = torch.where(angles, wrap_angle(x_new), x_new)
        P_new = P[:, k] + C @ (Ps[:, k + 1] - Pp) @ Ct
        P_new = 0.5 * (P_new + P_new.transpose(1, 2))
        xs[:, k] = torch.where(nxt[:, None], x_new, x[:, k])
        Ps[:, k] = torch.where(nxt[:, None, None], P_new, P[:, k])
    return xs, Ps


def motion_priors(motion, x: torch.Tensor, P: torch.Tensor, u: torch.Tensor,
                  valid: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The predicted means, covariances and Jacobians of a pose filter's run, recomputed from its
    filtered poses: ``x_k|k-1 = f(x_k-1|k-1, u_k)``, ``F_k`` and
    ``P_k|k-1 = F_k P_k-1|k-1 F_k^T + Q_k`` (Eq. 12), all steps in one batched call.

    Args:
        motion: the run's motion model (``f``, ``jacobians``, ``noise``; e.g.
            :class:`~ssavlad_torch.motion.DiffDrive`).
        x: (B, T, 3) filtered poses; P: (B, T, 3, 3) their covariances.
        u: (B, T, k) the inputs of each step (step k's moves from k - 1 into k; step 0's unused).
        valid: (B, T) bool: a step that is False was not predicted (its F is the identity, its prior
            the previous filtered state).

    Returns:
        ``(x_prior, P_prior, F)``, (B, T, 3), (B, T, 3, 3), (B, T, 3, 3); step 0 holds the filtered
        state and the identity.
    """
    B, T, n = x.shape
    if n != POSE_DIM:
        raise ValueError(f"x: expected pose states (B, T, {POSE_DIM}), got {tuple(x.shape)}")
    check_shape(P, "P", ("B", "T", 3, 3), B=B, T=T)
    check_shape(u, "u", ("B", "T", "k"), B=B, T=T)
    prev = x[:, :-1].reshape(-1, n)
    uk = u[:, 1:].reshape(B * (T - 1), -1).to(x.dtype)
    xp = motion.f(prev, uk).reshape(B, T - 1, n)
    Fk = motion.jacobians(prev, uk)[0].reshape(B, T - 1, n, n)
    Q = motion.noise(prev, uk).reshape(B, T - 1, n, n)
    Pp = Fk @ P[:, :-1] @ Fk.transpose(-1, -2) + Q
    Pp = 0.5 * (Pp + Pp.transpose(-1, -2))
    eye = torch.eye(n, dtype=x.dtype, device=x.device).expand(B, T - 1, n, n)
    if valid is not None:
        moved = valid[:, 1:]
        xp = torch.where(moved[..., None], xp, x[:, :-1])
        Fk = torch.where(moved[..., None, None], Fk, eye)
        Pp = torch.where(moved[..., None, None], Pp, P[:, :-1])
    x_prior = torch.cat([x[:, :1], xp], 1)
    P_prior = torch.cat([P[:, :1], Pp], 1)
    F = torch.cat([eye[:, :1], Fk], 1)
    return x_prior, P_prior, F


def smooth_poses(motion, x: torch.Tensor, P: torch.Tensor, u: torch.Tensor,
                 valid: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """RTS-smooth a pose filter's run: :func:`motion_priors` then :func:`rts_smooth`.

    Args:
        motion: the run's motion model.
        x: (B, T, 3) filtered poses; P: (B, T, 3, 3) (``FilterResult.x`` and ``.P`` of a run with
            ``record_cov=True``).
        u: (B, T, k) the step inputs (``TimeGrid.u``); valid: (B, T) (``TimeGrid.valid``).

    Returns:
        Smoothed poses (B, T, 3) and covariances (B, T, 3, 3).
    """
    x_prior, P_prior, F = motion_priors(motion, x, P, u, valid)
    return rts_smooth(x, P, x_prior, P_prior, F, valid, angle_dims=(2,))
