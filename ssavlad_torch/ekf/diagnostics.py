"""What one measurement update saw, per trajectory: innovation, NIS, likelihood, acceptance."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = ["UpdateDiagnostics", "diagnose"]


@dataclass
class UpdateDiagnostics:
    """What one :meth:`~ssavlad_torch.ekf.BatchedEKF.update` saw, per trajectory.

    Attributes:
        innovation: (B, m) residual ``z - h(x)`` (angles wrapped), NaN on missing components.
        S: (B, m, m) innovation covariance over the present components (identity rows elsewhere).
        nis: (B,) normalised innovation squared ``y^T S^{-1} y``; NaN where nothing was present.
        dof: (B,) number of present components.
        active: (B,) a measurement was present (and its landmark initialised, in SLAM mode).
        accepted: (B,) active and within the gate: the state was updated.
        log_likelihood: (B,) ``-0.5 (nis + log det S + dof log 2 pi)``; NaN where not active.
        n_nan: (B,) measurement components that were NaN (counted as missing).
        initialized: (B,) a landmark was initialised from this measurement (SLAM mode).
    """

    innovation: torch.Tensor
    S: torch.Tensor
    nis: torch.Tensor
    dof: torch.Tensor
    active: torch.Tensor
    accepted: torch.Tensor
    log_likelihood: torch.Tensor
    n_nan: torch.Tensor
    initialized: torch.Tensor


def diagnose(y: torch.Tensor, nis: torch.Tensor, ok: torch.Tensor, act: torch.Tensor, accepted: torch.Tensor,
             n_nan: torch.Tensor, S: torch.Tensor, L: torch.Tensor,
             init: torch.Tensor | None) -> UpdateDiagnostics:
    """Diagnostics from a kernel's outputs: innovation y (B, m), nis, Cholesky ok (B,), presence
    act (B, m), accepted (B,), NaN count (B,), S and its Cholesky factor L (B, m, m), and the
    landmark initialisations (B,) or None."""
    nan = torch.full((), float("nan"), dtype=y.dtype, device=y.device)
    dof = act.sum(-1)
    act_any = act.any(-1)
    logdet = 2.0 * torch.log(torch.diagonal(L, dim1=1, dim2=2)).sum(-1)
    ll = -0.5 * (nis + logdet + dof.to(y.dtype) * math.log(2.0 * math.pi))
    good = act_any & ok
    return UpdateDiagnostics(
        innovation=torch.where(act, y, nan),
        S=S,
        nis=torch.where(good, nis, nan),
        dof=dof,
        active=act_any,
        accepted=accepted,
        log_likelihood=torch.where(good, ll, nan),
        n_nan=n_nan,
        initialized=init if init is not None else torch.zeros_like(act_any),
    )
