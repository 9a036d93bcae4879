"""Beacons to per-fix RSS: for every fix time, the mean RSS (dBm) and the beacon count of each
anchor heard in the window ``(t - window, t]``; batched over fixes by cumulative sums (no loop over
fixes or beacons).
"""

from __future__ import annotations

import torch

from .._checks import as_tensor

__all__ = ["window_rss", "check_rss"]


def check_rss(rssi: torch.Tensor, anchor: torch.Tensor, n_anchors: int) -> None:
    """Raise ``ValueError`` naming the first beacon index with a non-finite RSS or an anchor index
    outside ``[0, n_anchors)``."""
    bad = torch.nonzero(~torch.isfinite(rssi)).flatten()
    if len(bad):
        raise ValueError(f"rssi: beacon {int(bad[0])} has a non-finite RSS ({float(rssi[bad[0]])})")
    bad = torch.nonzero((anchor < 0) | (anchor >= n_anchors)).flatten()
    if len(bad):
        raise ValueError(f"anchor: beacon {int(bad[0])} names anchor {int(anchor[bad[0]])}, "
                         f"not in the {n_anchors} anchors")


def window_rss(
    t: torch.Tensor, anchor: torch.Tensor, rssi: torch.Tensor, tq: torch.Tensor, window: float,
    n_anchors: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean RSS per anchor in the window before each fix time.

    Args:
        t: (N,) beacon times (s), non-decreasing.
        anchor: (N,) anchor index of each beacon.
        rssi: (N,) RSS (dBm), finite.
        tq: (Q,) fix times.
        window: window length (s); beacons with ``tq - window < t <= tq`` count.
        n_anchors: A.

    Returns:
        ``(mean (Q, A), count (Q, A))``: mean RSS in dBm (NaN where the anchor was not heard) and
        the number of beacons.

    Example:
        >>> t = torch.tensor([0.0, 0.5, 1.0]); a = torch.tensor([0, 1, 0])
        >>> m, c = window_rss(t, a, torch.tensor([-60.0, -70.0, -50.0]), torch.tensor([1.0]), 1.0, 2)
        >>> m.tolist(), c.tolist()
        ([[-50.0, -70.0]], [[1.0, 1.0]])
    """
    t = as_tensor(t, "t", dtype=torch.float64)
    tq = as_tensor(tq, "tq", dtype=torch.float64, device=t.device)
    rssi = as_tensor(rssi, "rssi", dtype=torch.float64, device=t.device)
    anchor = as_tensor(anchor, "anchor", device=t.device).long()
    check_rss(rssi, anchor, n_anchors)
    one = torch.nn.functional.one_hot(anchor, n_anchors).to(torch.float64)  # (N, A)
    zero = torch.zeros(1, n_anchors, dtype=torch.float64, device=t.device)
    c_cnt = torch.cat([zero, one.cumsum(0)])
    c_sum = torch.cat([zero, (one * rssi[:, None]).cumsum(0)])
    hi = torch.searchsorted(t, tq, right=True)
    lo = torch.searchsorted(t, tq - window, right=True)
    cnt = c_cnt[hi] - c_cnt[lo]
    s = c_sum[hi] - c_sum[lo]
    cnt = cnt.round()  # integer counts, free of cumulative rounding
    mean = torch.where(cnt > 0, s / cnt.clamp_min(1), torch.full_like(s, float("nan")))
    return mean, cnt
