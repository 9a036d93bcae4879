"""Centroid fixes from per-fix RSS, batched over fixes: Eq. 7's centroid of the connected anchors
and the weighted centroid of the ``k`` strongest with weights ``P_mW^p``.

Connectivity ("the anchors the robot is connected to"): the anchor's mean RSS in the window is at
least ``threshold`` dBm. A fix with no connected anchor has no fix (``valid`` False, counted).
"""

from __future__ import annotations

import torch

__all__ = ["connected", "centroid", "weighted_centroid"]


def connected(rss: torch.Tensor, threshold: float) -> torch.Tensor:
    """(Q, A) bool: heard (finite RSS) and mean RSS >= ``threshold`` (dBm)."""
    return torch.isfinite(rss) & (torch.nan_to_num(rss, nan=-1e9) >= threshold)


def _check_anchors(anchor_xy: torch.Tensor) -> None:
    bad = torch.nonzero(~torch.isfinite(anchor_xy).all(-1)).flatten()
    if len(bad):
        raise ValueError(f"anchor_xy: anchor {int(bad[0])} has a non-finite position "
                         f"{anchor_xy[bad[0]].tolist()}")


def centroid(anchor_xy: torch.Tensor, conn: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 7: the mean position of the connected anchors.

    Args:
        anchor_xy: (A, 2).
        conn: (Q, A) bool.

    Returns:
        ``(xy (Q, 2), valid (Q,))``; xy NaN where no anchor is connected.

    Example:
        >>> conn = torch.tensor([[True, True], [False, False]])
        >>> xy, ok = centroid(torch.tensor([[0.0, 0.0], [2.0, 0.0]]), conn)
        >>> xy[0].tolist(), ok.tolist()
        ([1.0, 0.0], [True, False])
    """
    _check_anchors(anchor_xy)
    w = conn.to(anchor_xy.dtype)
    n = w.sum(-1, keepdim=True)
    xy = (w @ anchor_xy) / n
    valid = n[:, 0] > 0
    return torch.where(valid[:, None], xy, torch.full_like(xy, float("nan"))), valid


def weighted_centroid(
    anchor_xy: torch.Tensor, rss: torch.Tensor, conn: torch.Tensor, *, k: int, power: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """The weighted centroid of the ``k`` strongest connected anchors, weights ``(10^(rss/10))^power``
    (received power in mW to the ``power``); computed relative to each fix's strongest anchor so
    the weights never underflow.

    Args:
        anchor_xy: (A, 2); rss: (Q, A) dBm (NaN: not heard); conn: (Q, A) bool.
        k: anchors used (the strongest); power: the exponent p.

    Returns:
        ``(xy (Q, 2), valid (Q,))``.
    """
    _check_anchors(anchor_xy)
    r = torch.where(conn, torch.nan_to_num(rss, nan=-1e9), torch.full_like(rss, -1e9))
    k = min(k, r.shape[-1])
    top, idx = r.topk(k, dim=-1)
    use = top > -1e8
    rel = (top - top[:, :1]) / 10 * power
    w = torch.where(use, 10**rel, torch.zeros_like(rel))
    xy = (w[..., None] * anchor_xy[idx]).sum(1) / w.sum(-1, keepdim=True).clamp_min(1e-300)
    valid = use.any(-1)
    return torch.where(valid[:, None], xy, torch.full_like(xy, float("nan"))), valid
