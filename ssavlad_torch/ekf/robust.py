"""Robust and iterated measurement updates (batch-first, any state size): Huber M-estimation by
iteratively reweighted R, the iterated EKF (Gauss-Newton on the measurement), and both.

The standard update (Eq. 13) linearises ``h`` once, at the prior ``x0``, and weighs every
innovation by ``R`` however large it is. With ``x0``, ``P``, ``z``, ``R`` and the measurement's own
innovation std ``s_j = sqrt(S_jj)``, ``S = H P H^T + R`` at ``x0``, the methods of
:class:`UpdateMethod` minimise

    J(x) = 1/2 |x - x0|^2_{P^-1} + sum_j c_j rho(r_j(x) / s_j),     r(x) = z - h(x),

- ``"iekf"``: ``rho(e) = e^2 / 2``, ``c_j = s_j^2 / R_jj`` (the least-squares MAP cost), by
  Gauss-Newton: at iterate ``x_i`` (``x_0 = x0``) with ``H_i = dh/dx (x_i)``,
  ``K_i = P H_i^T (H_i P H_i^T + R)^-1`` and
  ``x_{i+1} = x0 + K_i (z - h(x_i) - H_i (x0 - x_i))`` (Bell and Cathey 1993). One iteration is
  the standard EKF update.
- ``"huber"``: Huber's ``rho`` with threshold ``k`` (in units of ``s_j``), on ``h`` linearised at
  ``x0`` (``r(x) ~ y - H (x - x0)``), by iteratively reweighted least squares: weights
  ``w_j = min(1, k / |r_j(x_i) / s_j|)``, ``R_w = W^-1/2 R W^-1/2``, then the standard update from
  ``x0`` with ``R_w``. Its fixed point is the minimiser of ``J`` (convex) when ``R`` is diagonal.
  The first iteration weighs the innovation itself (``r(x0) = y``).
- ``"iekf-huber"``: both: Gauss-Newton steps on the weighted cost, the weights from the nonlinear
  residual ``z - h(x_i)`` at each iterate.

The covariance after the update is the Joseph form (Eq. 13) with the last iteration's ``K``, ``H``
and (weighted) ``R``: a down-weighted measurement informs the covariance less, too.

The gate and the diagnostics (innovation, NIS, ``S``, its factor) are the standard update's, at
the prior: a gated update rejects what the standard one rejects.

>>> import torch
>>> from ssavlad_torch.observation import PositionFix
>>> x, P = torch.zeros(1, 3, dtype=torch.float64), torch.eye(3, dtype=torch.float64)[None]
>>> z, R = torch.tensor([[10.0, 0.0]], dtype=torch.float64), torch.eye(2, dtype=torch.float64)
>>> round(float(update(PositionFix(), None, x, P, z, R, None, UpdateMethod("standard"))[0][0, 0]), 3)
5.0
>>> round(float(update(PositionFix(), None, x, P, z, R, None, UpdateMethod("huber"))[0][0, 0]), 3)
1.892
>>> huber = UpdateMethod("huber", iterations=30)  # its fixed point: x = c psi(e) / s = k s
>>> round(float(update(PositionFix(), None, x, P, z, R, None, huber)[0][0, 0]), 4), round(1.345 * 2**0.5, 4)
(1.9021, 1.9021)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch

from .._checks import check_choice
from ..geometry import wrap_angle
from .batch_first import sym

__all__ = ["METHODS", "UpdateMethod", "update"]

METHODS = ("standard", "huber", "iekf", "iekf-huber")


@dataclass(frozen=True)
class UpdateMethod:
    """How a measurement update treats its innovation (module docstring).

    Attributes:
        kind: ``"standard"`` (Eq. 13), ``"huber"``, ``"iekf"`` or ``"iekf-huber"``.
        huber_k: Huber's threshold in units of the innovation's own std (1.345: 95 % efficiency
            under Gaussian noise).
        iterations: IRLS / Gauss-Newton iterations (>= 1; one ``"iekf"`` iteration is Eq. 13).
    """

    kind: Literal["standard", "huber", "iekf", "iekf-huber"] = "standard"
    huber_k: float = 1.345
    iterations: int = 3

    def __post_init__(self) -> None:
        check_choice(self.kind, "update", METHODS)
        if not float(self.huber_k) > 0.0:
            raise ValueError(f"huber_k: expected > 0, got {self.huber_k}")
        if int(self.iterations) != self.iterations or int(self.iterations) < 1:
            raise ValueError(f"update_iterations: expected an integer >= 1, got {self.iterations}")

    @property
    def standard(self) -> bool:
        return self.kind == "standard"

    @property
    def huber(self) -> bool:
        return self.kind in ("huber", "iekf-huber")

    @property
    def relinearise(self) -> bool:
        return self.kind in ("iekf", "iekf-huber")


def _state_diff(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a - b`` (B, n), the heading (column 2) wrapped."""
    d = a - b
    return torch.cat([d[:, :2], wrap_angle(d[:, 2:3]), d[:, 3:]], 1)


def _cholesky(S: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Lower factor of S (B, m, m), the identity where it fails, and the (B,) success flags."""
    L, info = torch.linalg.cholesky_ex(S)
    ok = info == 0
    eye = torch.eye(S.shape[-1], dtype=S.dtype, device=S.device)
    return torch.where(ok[:, None, None], L, eye), ok


def update(model, aux, x: torch.Tensor, P: torch.Tensor, z: torch.Tensor, R: torch.Tensor,
           a: torch.Tensor | None, method: UpdateMethod):
    """The measurement update of ``method`` (module docstring), batched over B trajectories.

    Args:
        model, aux: the observation model and the second argument of its ``h`` / ``jacobian``.
        x: (B, n) prior state, P: (B, n, n), z: (B, m), R: (m, m) or (B, m, m).
        a: (B, m) presence weights (1 present, 0 missing) or None (all present): missing
            components get zero rows of ``H`` and of the residual and a unit block of R.
        method: the :class:`UpdateMethod`.

    Returns:
        As :func:`.batch_first.update`: new x, new P, and the standard update's innovation y
        (B, m), nis (B,), Cholesky ok (B,, False if any iteration's factor failed), S and L.
    """
    B, n = x.shape
    m = model.dim
    R = R.expand(B, m, m) if R.ndim == 2 else R
    present = None if a is None else a > 0

    def linearise(xl: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        zhat, H = model.h(xl, aux), model.jacobian(xl, aux)
        if a is None:
            return model.residual(z, zhat), H
        return model.residual(torch.where(present, z, zhat), zhat) * a, H * a[:, :, None]

    def masked(Rw: torch.Tensor) -> torch.Tensor:
        return Rw if a is None else Rw * (a[:, :, None] * a[:, None, :]) + torch.diag_embed(1.0 - a)

    y0, H0 = linearise(x)
    S0 = sym(H0 @ P @ H0.transpose(1, 2) + masked(R))
    L0, ok = _cholesky(S0)
    w0 = torch.linalg.solve_triangular(L0, y0[:, :, None], upper=False)[:, :, 0]
    nis = (w0 * w0).sum(-1)
    scale = torch.diagonal(S0, dim1=1, dim2=2).sqrt()  # each component's innovation std
    xi, y, H = x, y0, H0
    for it in range(int(method.iterations)):
        if method.relinearise:
            if it:
                y, H = linearise(xi)
            r, shift = y, y - (H @ _state_diff(x, xi)[:, :, None])[:, :, 0]
        else:
            r, shift = y0 - (H0 @ _state_diff(xi, x)[:, :, None])[:, :, 0], y0
        Rw = R
        if method.huber:
            e = (r / scale).abs()
            wt = torch.where(e > method.huber_k, method.huber_k / e.clamp_min(method.huber_k), 1.0)
            sw = wt.rsqrt()
            Rw = R * (sw[:, :, None] * sw[:, None, :])
        Rw = masked(Rw)
        HP = H @ P
        L, ok_i = _cholesky(sym(HP @ H.transpose(1, 2) + Rw))
        ok = ok & ok_i
        K = torch.cholesky_solve(HP, L).transpose(1, 2)  # (B, n, m) = P H^T S^-1
        xi = x + (K @ shift[:, :, None])[:, :, 0]
        xi = torch.cat([xi[:, :2], wrap_angle(xi[:, 2:3]), xi[:, 3:]], 1)
    AP = P - K @ HP  # Joseph form, factored as in batch_first.update
    P_new = sym(torch.baddbmm(AP, AP @ H.transpose(1, 2) - K @ Rw, K.transpose(1, 2), alpha=-1.0))
    return xi, P_new, y0, nis, ok, S0, L0
