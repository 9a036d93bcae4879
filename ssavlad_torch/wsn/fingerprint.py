"""Fingerprint kNN: a radio map of (RSS vector, position) built from calibration data; a query's
fix is the mean position of its ``k`` nearest map entries in RSS space (Euclidean, dB), and its
spread covariance is the law-of-total-variance one (the neighbours' spread plus ``sigma0^2 I``).
Batched over queries and chunked (``chunk`` queries per distance matrix).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["RadioMap", "build_radio_map", "fingerprint_knn"]


@dataclass
class RadioMap:
    """``features`` (M, A) RSS (dBm, unheard = ``floor``), ``xy`` (M, 2), ``floor`` (dBm)."""

    features: torch.Tensor
    xy: torch.Tensor
    floor: float

    def encode(self, rss: torch.Tensor) -> torch.Tensor:
        """(Q, A) RSS with NaN (unheard) replaced by the map's floor."""
        return torch.nan_to_num(rss, nan=self.floor).clamp_min(self.floor)


def build_radio_map(rss: torch.Tensor, xy: torch.Tensor, valid: torch.Tensor | None = None,
                    floor: float | None = None) -> RadioMap:
    """A radio map from calibration fixes: ``rss`` (M, A) with NaN for unheard, true ``xy`` (M, 2).
    ``floor`` defaults to 5 dB under the weakest RSS in the map. Rows without any anchor heard or
    without a finite position are left out."""
    keep = torch.isfinite(rss).any(-1) & torch.isfinite(xy).all(-1)
    if valid is not None:
        keep &= valid
    if floor is None:
        floor = float(torch.nan_to_num(rss[keep], nan=0.0).min()) - 5.0
    m = RadioMap(features=rss[keep], xy=xy[keep], floor=floor)
    m.features = m.encode(m.features)
    return m


def fingerprint_knn(
    rmap: RadioMap, rss: torch.Tensor, k: int, *, sigma0: float = 0.0, chunk: int = 4096
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """kNN fixes for queries ``rss`` (Q, A) (NaN: unheard).

    Returns:
        ``(xy (Q, 2), cov (Q, 2, 2), valid (Q,))``: a query with no anchor heard has no fix.
    """
    k = min(k, rmap.features.shape[0])
    outs, covs = [], []
    for s in range(0, rss.shape[0], chunk):  # chunks of queries bound the (chunk, M) matrix
        q = rmap.encode(rss[s:s + chunk])
        d = torch.cdist(q, rmap.features)
        idx = d.topk(k, dim=-1, largest=False).indices
        pts = rmap.xy[idx]  # (q, k, 2)
        mu = pts.mean(1)
        e = pts - mu[:, None]
        covs.append(e.transpose(1, 2) @ e / k + sigma0**2 * torch.eye(2, dtype=pts.dtype, device=pts.device))
        outs.append(mu)
    xy, cov = torch.cat(outs), torch.cat(covs)
    valid = torch.isfinite(rss).any(-1)
    return torch.where(valid[:, None], xy, torch.full_like(xy, float("nan"))), cov, valid
