"""Range-only observation of a known anchor: ``h(x) = ||(x, y) - a||`` (UWB ranges), with its
analytic Jacobian ``dh/d(x, y) = ((x, y) - a) / h``, ``dh/dtheta = 0``."""

from __future__ import annotations

import torch

from ..observation import ObservationModel

__all__ = ["RangeOnly"]


class RangeOnly(ObservationModel):
    """Range to anchor ``landmark[b]`` of ``anchor_xy`` (A, 2) for each trajectory b.

    Example:
        >>> m = RangeOnly(torch.tensor([[3.0, 4.0]], dtype=torch.float64))
        >>> x = torch.zeros(1, 3, dtype=torch.float64)
        >>> m.h(x, torch.tensor([0])).tolist(), m.jacobian(x, torch.tensor([0]))[0, 0].tolist()
        ([[5.0]], [-0.6, -0.8, 0.0])
    """

    dim = 1
    uses_landmark = True

    def __init__(self, anchor_xy: torch.Tensor) -> None:
        if not torch.isfinite(anchor_xy).all():
            bad = int(torch.nonzero(~torch.isfinite(anchor_xy).all(-1))[0])
            raise ValueError(f"anchor_xy: anchor {bad} has a non-finite position")
        self.anchor_xy = anchor_xy

    def h(self, x: torch.Tensor, landmark: torch.Tensor | None = None) -> torch.Tensor:
        d = x[:, :2] - self.anchor_xy.to(x)[landmark]
        return d.norm(dim=-1, keepdim=True)

    def jacobian(self, x: torch.Tensor, landmark: torch.Tensor | None = None) -> torch.Tensor:
        d = x[:, :2] - self.anchor_xy.to(x)[landmark]
        r = d.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        H = torch.zeros(x.shape[0], 1, x.shape[1], dtype=x.dtype, device=x.device)
        H[:, 0, :2] = d / r
        return H
