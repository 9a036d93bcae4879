"""First-estimates Jacobians for EKF-SLAM (FEJ-EKF; Huang, Mourikis and Roumeliotis, ISER 2008 and
IJRR 2010): the linearisation points that keep the linearised SLAM system's unobservable directions
(global translation and rotation) those of the true one, so the filter gains no spurious
information about its absolute heading.

The filter keeps a linearisation state ``x_lin`` (B, n) beside its estimate: the pose part is the
**prior** pose of the current step (after its prediction, before any update), each landmark's part
its **first estimate** (its value when initialised). Then

- a sighting's Jacobian ``H`` (Eq. 13) is the model's Jacobian at ``x_lin`` (its residual stays at
  the current estimate);
- the time update's Jacobian (Eq. 12) ``Phi = [[I, J d], [0, 1]]`` with ``d = p_{k+1|k} - p_{k|k}``
  the predicted translation becomes ``d = p_{k+1|k} - p_{k|k-1}``: :func:`shift_transition` adds
  ``J (p_{k|k} - p_{k|k-1})``, ``J = [[0, -1], [1, 0]]`` (exact for any motion of the form
  ``p' = p + Rot(theta) s(u)``, composite windows included: the shifts of consecutive steps add).

Batched: every trajectory has its own linearisation state; shapes B first.
"""

from __future__ import annotations

import torch

from ..geometry import POSE_DIM, landmark_columns

__all__ = ["shift_transition", "advance_prior", "place_landmarks"]


def shift_transition(F: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """``F`` (B, 3, 3) with ``J shift`` added to its translation-heading column ``F[:, :2, 2]``.

    Args:
        F: the time update's Jacobian (one step or a composite window), (B, 3, 3).
        shift: (B, 2) ``p_{k|k} - p_{k|k-1}``, the posterior minus the prior position of the step
            the prediction starts from.

    >>> F = torch.eye(3, dtype=torch.float64)[None]
    >>> shift_transition(F, torch.tensor([[1.0, 2.0]], dtype=torch.float64))[0, :2, 2].tolist()
    [-2.0, 1.0]
    """
    F = F.clone()
    F[:, 0, 2] = F[:, 0, 2] - shift[:, 1]
    F[:, 1, 2] = F[:, 1, 2] + shift[:, 0]
    return F


def advance_prior(x_lin: torch.Tensor, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """After a prediction: the linearisation state (B, n) with its pose set to the predicted pose of
    ``x`` (B, n) where ``mask`` (B,) is True (None: every trajectory)."""
    pose = x[:, :POSE_DIM]
    if mask is not None:
        pose = torch.where(mask[:, None], pose, x_lin[:, :POSE_DIM])
    return torch.cat([pose, x_lin[:, POSE_DIM:]], 1)


def place_landmarks(x_lin: torch.Tensor, x: torch.Tensor, landmark: torch.Tensor,
                    init: torch.Tensor) -> torch.Tensor:
    """After an initialisation: the linearisation state with landmark ``landmark`` (B,)'s columns set
    to its first estimate in ``x`` (B, n) where ``init`` (B,) is True."""
    cols = landmark_columns(landmark)  # (B, 2)
    first = torch.where(init[:, None], x.gather(1, cols), x_lin.gather(1, cols))
    return x_lin.scatter(1, cols, first)
