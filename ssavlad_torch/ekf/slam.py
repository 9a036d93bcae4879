"""EKF-SLAM: landmarks appended to the state on first sighting, and read back.

Landmark ``i`` occupies state columns ``3 + 2 i`` and ``4 + 2 i``
(:func:`~ssavlad_torch.geometry.landmark_columns`). A sighting of a landmark not yet initialised
initialises it from the inverse observation ``m = g(pose, z)`` instead of updating the state:

``P_mm = G_x P_pp G_x^T + G_z R G_z^T``, ``P_m* = G_x P_p*``

with ``G_x``, ``G_z`` the Jacobians of ``g`` (the model's ``inverse_jacobians``). Batched: every
trajectory initialises its own landmark; the others keep their state.
"""

from __future__ import annotations

import torch

from ..geometry import POSE_DIM, landmark_columns
from .batch_first import sym

__all__ = ["first_sightings", "initialize", "landmark_estimates"]


def first_sightings(initialized: torch.Tensor, landmark: torch.Tensor,
                    present: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Which sightings initialise their landmark, and which components may update the state.

    Args:
        initialized: (B, L) bool, landmarks already in each trajectory's state.
        landmark: (B,) long, the sighted landmark (in range).
        present: (B, m) bool, the measurement components present.

    Returns:
        ``(init, present)``: (B,) sightings of an uninitialised landmark with both position
        components present (they initialise it), and the presence (B, m) with every sighting of an
        uninitialised landmark removed (it does not update the state).

    >>> seen = torch.tensor([[True, False], [True, False]])  # landmark 0 known, 1 not yet
    >>> init, act = first_sightings(seen, torch.tensor([0, 1]), torch.ones(2, 2, dtype=torch.bool))
    >>> init.tolist(), act.tolist()
    ([False, True], [[True, True], [False, False]])
    """
    known = initialized.gather(1, landmark[:, None])[:, 0]
    init = present.any(-1) & ~known & present[:, :2].all(-1)
    return init, present & known[:, None]


def initialize(model, x: torch.Tensor, P: torch.Tensor, z: torch.Tensor, R: torch.Tensor,
               landmark: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The state with landmark ``landmark`` (B,) placed where ``z`` (B, m) sees it.

    Args:
        model: a SLAM-mode landmark model (``inverse`` and ``inverse_jacobians``).
        x: (B, n), P: (B, n, n), R: (B, m, m).

    Returns:
        new x (B, n) and P (B, n, n), for every trajectory (the caller keeps the old state of those
        that do not initialise).
    """
    B, n = x.shape
    zz = torch.where(torch.isnan(z), torch.zeros_like(z), z)
    m_xy = model.inverse(x, zz)
    Gx, Gz = model.inverse_jacobians(x, zz)
    rows = Gx @ P[:, :POSE_DIM, :]  # (B, 2, n)
    Pmm = sym(Gx @ P[:, :POSE_DIM, :POSE_DIM] @ Gx.transpose(1, 2) + Gz @ R @ Gz.transpose(1, 2))
    cols = landmark_columns(landmark)  # (B, 2)
    rows = rows.scatter(2, cols[:, None, :].expand(B, 2, 2), Pmm)
    P_new = P.scatter(1, cols[:, :, None].expand(B, 2, n), rows)
    P_new = P_new.scatter(2, cols[:, None, :].expand(B, n, 2), rows.transpose(1, 2))
    return x.scatter(1, cols, m_xy), P_new


def landmark_estimates(x: torch.Tensor, P: torch.Tensor,
                       initialized: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Landmark positions (B, L, 2) and covariances (B, L, 2, 2) from the state ``x`` (B, n),
    ``P`` (B, n, n); NaN where ``initialized`` (B, L) is False."""
    B, L = initialized.shape
    xy = x[:, POSE_DIM:POSE_DIM + 2 * L].reshape(B, L, 2)
    cols = landmark_columns(torch.arange(L, device=x.device))  # (L, 2)
    cov = P[:, cols[:, :, None], cols[:, None, :]]  # (B, L, 2, 2)
    nan = torch.full((), float("nan"), dtype=x.dtype, device=x.device)
    return torch.where(initialized[..., None], xy, nan), torch.where(initialized[..., None, None], cov, nan)
