"""The filter state: its initial value and the time update of its bias states.

Columns: the pose ``(x, y, theta)``, then ``2 L`` landmark columns (EKF-SLAM), then ``E`` bias
columns. Landmarks and biases start uncorrelated with the pose; landmark columns start at zero with
zero covariance and are filled on first sighting (:mod:`.slam`).
"""

from __future__ import annotations

import torch

from .._checks import as_tensor, check_finite, check_shape
from ..geometry import POSE_DIM, wrap_angle
from .batch_first import sym
from .inputs import check_covariance

__all__ = ["initial_state", "bias_columns", "markov_step"]


def _batched_cov(M, name: str, B: int, m: int | None, dtype: torch.dtype, device: torch.device,
                 validate: bool) -> torch.Tensor:
    """An (m, m) covariance shared by the batch, or (B, m, m), as (B, m, m); ``m`` None: its own
    size. With ``validate``, symmetric positive definite."""
    M = as_tensor(M, name, dtype=dtype, device=device)
    m = M.shape[-1] if m is None else m
    if M.ndim == 2:
        check_shape(M, name, (m, m))
        M = M.expand(B, m, m)
    else:
        check_shape(M, name, (B, m, m))
    if validate:
        check_covariance(M, name)
    return M


def initial_state(x0, P0, num_landmarks: int, bias_cov, dtype: torch.dtype,
                  device: torch.device | str | None,
                  validate: bool = True) -> tuple[torch.Tensor, torch.Tensor, int]:
    """``x`` (B, n), ``P`` (B, n, n) and the first bias column, from the arguments of
    :class:`~ssavlad_torch.ekf.BatchedEKF` (checked here; with ``validate``, also that ``x0`` is
    finite and ``P0`` and ``bias_cov`` are symmetric positive definite)."""
    x0 = as_tensor(x0, "x0")
    device = torch.device(device) if device is not None else x0.device
    x0 = x0.to(device=device, dtype=dtype)
    if x0.ndim != 2 or x0.shape[1] < POSE_DIM:
        raise ValueError(f"x0: expected shape (B, n>={POSE_DIM}), got {tuple(x0.shape)}")
    B, n0 = x0.shape
    if validate:
        check_finite(x0, "x0")
    P0 = _batched_cov(P0, "P0", B, n0, dtype, device, validate)
    if int(num_landmarks) < 0:
        raise ValueError(f"num_landmarks: expected >= 0, got {num_landmarks}")
    if num_landmarks and n0 != POSE_DIM:
        raise ValueError(f"x0: in SLAM mode expected shape (B, {POSE_DIM}), got {tuple(x0.shape)}")
    E = 0
    if bias_cov is not None:
        bias_cov = _batched_cov(bias_cov, "bias_cov", B, None, dtype, device, validate)
        E = bias_cov.shape[-1]
    n = n0 + 2 * int(num_landmarks) + E
    x = torch.zeros(B, n, dtype=dtype, device=device)
    x[:, :n0] = x0
    x[:, 2] = wrap_angle(x[:, 2])
    P = torch.zeros(B, n, n, dtype=dtype, device=device)
    P[:, :n0, :n0] = sym(P0)
    if E:
        P[:, n - E:, n - E:] = sym(bias_cov)
    return x, P, n - E


def bias_columns(columns: slice | None, bias_start: int, n: int) -> slice:
    """``columns`` (default: every bias column), checked to be bias columns of an n-column state."""
    if bias_start == n:
        raise ValueError("markov_step: the filter has no bias columns (give bias_cov)")
    c = slice(bias_start, n) if columns is None else columns
    if c.start is None or c.start < bias_start or (c.stop or n) > n:
        raise ValueError(f"columns: expected bias columns within [{bias_start}, {n}), got {c}")
    return c


def markov_step(x: torch.Tensor, P: torch.Tensor, phi: torch.Tensor, q: torch.Tensor,
                columns: slice) -> tuple[torch.Tensor, torch.Tensor]:
    """First-order Gauss-Markov time update of the state ``columns``: ``b <- phi b + w``,
    ``w ~ N(0, q I)``. The transition ``diag(1, .., phi, .., 1)`` scales their entries of x and
    their rows and columns of P by ``phi`` (B,); ``P_cc += q`` (B,).

    >>> f64 = torch.float64
    >>> x, P = markov_step(torch.ones(1, 4, dtype=f64), torch.eye(4, dtype=f64)[None],
    ...                    torch.tensor([0.5], dtype=f64), torch.tensor([0.1], dtype=f64), slice(3, 4))
    >>> x.tolist(), P[0].diagonal().tolist()
    ([[1.0, 1.0, 1.0, 0.5]], [1.0, 1.0, 1.0, 0.35])
    """
    x, P = x.clone(), P.clone()
    x[:, columns] *= phi[:, None]
    P[:, columns, :] *= phi[:, None, None]
    P[:, :, columns] *= phi[:, None, None]
    idx = torch.arange(x.shape[1], device=x.device)[columns]
    P[:, idx, idx] += q[:, None]
    return x, P
