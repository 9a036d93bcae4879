"""Pose and state conventions shared by the motion model, the observation models and the EKF.

A pose is ``(x, y, theta)`` in metres and radians, theta counter-clockwise and kept in (-pi, pi].
The filter state starts with the pose (``POSE_DIM`` columns); in EKF-SLAM mode landmark ``i`` then
occupies columns ``3 + 2 i`` and ``4 + 2 i`` (:func:`landmark_columns`).

>>> import torch
>>> wrap_angle(torch.tensor([3.5, -3.5, math.pi])).tolist()  # doctest: +ELLIPSIS
[-2.78..., 2.78..., 3.14...]
>>> landmark_columns(torch.tensor([0, 2])).tolist()
[[3, 4], [7, 8]]
"""

from __future__ import annotations

import math

import numpy as np
import torch

__all__ = ["POSE_DIM", "wrap_angle", "wrap_angle_np", "landmark_columns"]

POSE_DIM = 3  # (x, y, theta): the first state columns of every filter


def wrap_angle(a: torch.Tensor) -> torch.Tensor:
    """Wrap angles to (-pi, pi], any shape (pi stays pi, -pi becomes pi)."""
    return math.pi - torch.remainder(math.pi - a, 2.0 * math.pi)


def wrap_angle_np(a: np.ndarray) -> np.ndarray:
    """:func:`wrap_angle` for numpy arrays read from files: values already inside (-pi, pi] are
    returned bit for bit (a loader must not perturb what it reads); NaN stays NaN."""
    a = np.asarray(a, dtype=np.float64)
    inside = (a > -math.pi) & (a <= math.pi)
    wrapped = math.pi - np.mod(math.pi - a, 2 * math.pi)
    return np.where(inside | np.isnan(a), a, wrapped)


def landmark_columns(index: torch.Tensor) -> torch.Tensor:
    """State columns (B, 2) of landmark ``index`` (B,) in the EKF-SLAM state: ``3 + 2 i + (0, 1)``."""
    base = POSE_DIM + 2 * index.long()
    return torch.stack([base, base + 1], dim=-1)
