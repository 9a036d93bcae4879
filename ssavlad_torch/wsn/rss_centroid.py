"""Centroid fixes from per-fix RSS, batched over fixes: Eq. 7's centroid of the connected anchors,
the weighted centroid of the ``k`` strongest with weights ``P_mW^p``, and the weighted centroid of
the ``k`` nearest by a path-loss range with weights ``d^-p``.

Connectivity ("the anchors the robot is connected to"): the anchor's mean RSS in the window is at
least ``threshold`` dBm. A fix with no connected anchor has no fix (``valid`` False, counted).
"""

from __future__ import annotations

import math

import torch

__all__ = ["connected", "centroid", "weighted_centroid", "range_weighted_centroid"]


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


def _top_k_centroid(anchor_xy: torch.Tensor, key: torch.Tensor, log_w: torch.Tensor, use: torch.Tensor,
                    k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The centroid of the ``k`` anchors of largest ``key`` among ``use`` (Q, A), weights
    ``exp(log_w)`` taken relative to each fix's largest (so they never underflow)."""
    _check_anchors(anchor_xy)
    key = torch.where(use, key, torch.full_like(key, -torch.inf))
    k = min(k, key.shape[-1])
    top, idx = key.topk(k, dim=-1)
    sel = torch.isfinite(top)
    lw = torch.where(sel, torch.gather(log_w, 1, idx), torch.full_like(top, -torch.inf))
    w = torch.exp(lw - lw.max(-1, keepdim=True).values.nan_to_num(0.0, neginf=0.0))
    xy = (w[..., None] * anchor_xy[idx]).sum(1) / w.sum(-1, keepdim=True).clamp_min(1e-300)
    valid = sel.any(-1)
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
    use = conn & torch.isfinite(rss)
    r = torch.nan_to_num(rss, nan=0.0)
    return _top_k_centroid(anchor_xy, r, r * (power * math.log(10) / 10), use, k)


def range_weighted_centroid(
    anchor_xy: torch.Tensor, ranges: torch.Tensor, *, k: int, power: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """The weighted centroid of the ``k`` anchors of shortest (estimated) range, weights
    ``range^-power``: the range weights of the weighted-centroid literature, with the ranges from a
    fitted path loss (:meth:`~ssavlad_torch.wsn.pathloss_fit.PathLossFit.distance`).

    Args:
        anchor_xy: (A, 2); ranges: (Q, A) m, > 0 (NaN: not heard); k: anchors used; power: g.

    Returns:
        ``(xy (Q, 2), valid (Q,))``.

    Example:
        >>> axy = torch.tensor([[0.0, 0.0], [3.0, 0.0], [9.0, 0.0]])
        >>> xy, ok = range_weighted_centroid(axy, torch.tensor([[1.0, 2.0, 5.0]]), k=2, power=1.0)
        >>> xy.tolist()
        [[1.0, 0.0]]
    """
    if bool((ranges <= 0).any()):
        q, a = (int(v) for v in torch.nonzero(ranges <= 0)[0])
        raise ValueError(f"ranges: fix {q}, anchor {a} has a non-positive range {float(ranges[q, a])}")
    use = torch.isfinite(ranges)
    lr = torch.log(torch.nan_to_num(ranges, nan=1.0))
    return _top_k_centroid(anchor_xy, -lr, -power * lr, use, k)
