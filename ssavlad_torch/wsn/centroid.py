"""WSN centroid localizer: connectivity over a sliding time window and the (weighted) centroid of
the connected anchors (Eq. 7).

The robot counts the beacons it received from each anchor in a sliding time window; anchors with at
least ``threshold`` beacons are *connected* and the position fix is the centroid of their positions
(Eq. 7), optionally weighted by count or RSSI. With fewer than ``min_anchors`` connected anchors there
is no fix (masked), never a wild one.

The same localizer runs on real sighting logs (MRCLAM: landmarks stand in as anchors, "received" means
"sighted", optionally only within a range, as a radio would behave).

Conventions: metres, seconds, dBm. A window at query time ``t`` holds the events with
``t - window < time <= t``.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .._checks import as_tensor, check_choice, check_shape

__all__ = ["CentroidFix", "CentroidLocalizer", "centroid_localize"]


class CentroidFix(NamedTuple):
    """Result of :meth:`CentroidLocalizer.localize`.

    Attributes:
        xy: (R, T, 2) position fixes, NaN where ``valid`` is False.
        valid: (R, T) True where at least ``min_anchors`` anchors were connected.
        connected: (R, T, A) the anchors connected at each query time.
    """

    xy: torch.Tensor
    valid: torch.Tensor
    connected: torch.Tensor


def _window_sums(
    times: torch.Tensor,
    anchor: torch.Tensor,
    ok: torch.Tensor,
    values: torch.Tensor | None,
    query: torch.Tensor,
    n_anchors: int,
    window: float,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Count (and sum ``values`` of) the ok events of each (robot, anchor) in ``(q - window, q]``.

    Events are scattered into one time-sorted row per (robot, anchor) group, padded with +inf; the
    window counts are differences of two ``searchsorted`` calls (cumulative counts), and value sums
    are differences of a cumulative sum at the same positions. Returns counts (R, T, A) and sums.
    """
    R, E = times.shape
    T = query.shape[1]
    G = R * n_anchors
    dev = times.device
    group = (torch.arange(R, device=dev)[:, None] * n_anchors + anchor).reshape(-1)[ok.reshape(-1)]
    t = times.reshape(-1)[ok.reshape(-1)]
    v = values.reshape(-1)[ok.reshape(-1)] if values is not None else None
    # Sort by time, then (stably) by group: each group's events end up contiguous and time-ordered.
    o1 = torch.argsort(t, stable=True)
    o2 = torch.argsort(group[o1], stable=True)
    order = o1[o2]
    group, t = group[order], t[order]
    counts = torch.bincount(group, minlength=G)
    width = max(int(counts.max()) if counts.numel() else 0, 1)
    start = torch.cumsum(counts, 0) - counts
    pos = torch.arange(group.numel(), device=dev) - start[group]
    seq = torch.full((G, width), float("inf"), dtype=torch.float64, device=dev)
    seq[group, pos] = t
    q = query.to(torch.float64)[:, None, :].expand(R, n_anchors, T).reshape(G, T).contiguous()
    hi = torch.searchsorted(seq, q, right=True)
    lo = torch.searchsorted(seq, q - window, right=True)
    count = (hi - lo).reshape(R, n_anchors, T).permute(0, 2, 1)
    sums = None
    if v is not None:
        vals = torch.zeros((G, width + 1), dtype=torch.float64, device=dev)
        vals[group, pos + 1] = v[order].to(torch.float64)
        cs = torch.cumsum(vals, dim=1)
        sums = (cs.gather(1, hi) - cs.gather(1, lo)).reshape(R, n_anchors, T).permute(0, 2, 1)
    return count, sums


def _weights(
    connected: torch.Tensor,
    count: torch.Tensor,
    rsum: torch.Tensor | None,
    weighting: str,
    rssi_scale_db: float,
    dtype: torch.dtype,
) -> torch.Tensor:
    """The weights ``w_a c_a`` of Eq. 7's centroid, (R, T, A) in ``dtype``, zero where not connected.

    ``connected`` and ``count`` are (R, T, A); ``rsum`` (R, T, A) is the window's RSSI sum, needed
    for ``"rssi"`` only. RSSI weights are taken relative to the strongest connected anchor so the
    powers never overflow (the ratio cancels in the centroid).

    >>> c = torch.tensor([[[True, True, False]]])
    >>> _weights(c, torch.tensor([[[1, 3, 5]]]), None, "count", 30.0, torch.float64)
    tensor([[[1., 3., 0.]]], dtype=torch.float64)
    """
    if weighting == "none":
        return connected.to(dtype)
    if weighting == "count":
        return torch.where(connected, count.to(dtype), torch.zeros((), dtype=dtype, device=count.device))
    assert rsum is not None
    mean = torch.where(connected, rsum / count.clamp_min(1), torch.full_like(rsum, -torch.inf))
    ref = mean.amax(dim=-1, keepdim=True)
    ref = torch.where(torch.isfinite(ref), ref, torch.zeros_like(ref))
    return torch.where(connected, 10.0 ** ((mean - ref) / rssi_scale_db), torch.zeros_like(mean)).to(dtype)


def check_anchors(anchors_xy: torch.Tensor) -> None:
    """Raise unless every anchor position (A, 2) is finite, naming the first bad anchor.

    >>> check_anchors(torch.tensor([[0.0, 0.0], [float("nan"), 1.0]]))
    Traceback (most recent call last):
    ...
    ValueError: anchors_xy: anchor 1 has a non-finite position [nan, 1.0] (1 of 2 anchors)
    """
    bad = ~torch.isfinite(anchors_xy).all(-1) if anchors_xy.is_floating_point() else None
    if bad is not None and bool(bad.any()):
        a = int(bad.nonzero()[0, 0])
        raise ValueError(f"anchors_xy: anchor {a} has a non-finite position {anchors_xy[a].tolist()} "
                         f"({int(bad.sum())} of {bad.numel()} anchors)")


def _refuse_bad_rssi(rssi: torch.Tensor, counted: torch.Tensor) -> None:
    """Raise if an RSS value (R, E) of a counted event is NaN or inf, naming robot and event."""
    bad = counted & ~torch.isfinite(rssi)
    if bool(bad.any()):
        r, e = bad.nonzero()[0].tolist()
        raise ValueError(f"rssi: non-finite value {float(rssi[r, e])} at robot {r}, event {e} "
                         f"({int(bad.sum())} such events; mark unreceived events with valid=False)")


def _checked_events(
    anchors_xy, times, anchor, query_times, valid, ranges, max_range: float | None, rssi, need_rssi: bool,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """:func:`centroid_localize`'s inputs as tensors on the anchors' device, shapes checked, and
    ``ok`` (R, E): the events that count (finite time, valid, in range). Raises naming the input."""
    anchors_xy = as_tensor(anchors_xy, "anchors_xy")
    A = check_shape(anchors_xy, "anchors_xy", ("A", 2))["A"]
    check_anchors(anchors_xy)
    dev = anchors_xy.device
    times = as_tensor(times, "times", device=dev)
    s = check_shape(times, "times", ("R", "E"))
    anchor = as_tensor(anchor, "anchor", device=dev)
    check_shape(anchor, "anchor", ("R", "E"), **s)
    if anchor.is_floating_point() or anchor.dtype == torch.bool:
        raise ValueError(f"anchor: expected an integer tensor, got {anchor.dtype}")
    anchor = anchor.long()
    query_times = as_tensor(query_times, "query_times", device=dev)
    check_shape(query_times, "query_times", ("R", "T"), R=s["R"])
    ok = torch.isfinite(times)
    if valid is not None:
        valid = as_tensor(valid, "valid", device=dev)
        check_shape(valid, "valid", ("R", "E"), **s)
        ok = ok & valid.bool()
    bad = ok & ((anchor < 0) | (anchor >= A))
    if bool(bad.any()):
        raise ValueError(f"anchor: {int(bad.sum())} valid events have an index outside [0, {A})")
    if max_range is not None:
        if ranges is None:
            raise ValueError("ranges: required when max_range is given")
        ranges = as_tensor(ranges, "ranges", device=dev)
        check_shape(ranges, "ranges", ("R", "E"), **s)
        ok = ok & (ranges <= max_range)
    if need_rssi:
        if rssi is None:
            raise ValueError("rssi: required for weighting='rssi'")
        rssi = as_tensor(rssi, "rssi", device=dev)
        check_shape(rssi, "rssi", ("R", "E"), **s)
        _refuse_bad_rssi(rssi, ok)
    return anchors_xy, times, anchor, query_times, ok, rssi


def centroid_localize(
    anchors_xy: torch.Tensor,
    times: torch.Tensor,
    anchor: torch.Tensor,
    query_times: torch.Tensor,
    *,
    window: float,
    threshold: int,
    min_anchors: int,
    weighting: str = "none",
    rssi: torch.Tensor | None = None,
    valid: torch.Tensor | None = None,
    ranges: torch.Tensor | None = None,
    max_range: float | None = None,
    rssi_scale_db: float = 30.0,
) -> CentroidFix:
    """Centroid of the connected anchors (Eq. 7), batched over robots x query times x anchors.

    An anchor is connected at query time ``q`` when at least ``threshold`` valid reception events
    from it have times in ``(q - window, q]``. The fix is

    .. math::  \\hat p = \\sum_a w_a c_a p_a / \\sum_a w_a c_a

    with ``c_a`` the connection indicator and the weights ``w_a``: 1 (``"none"``, Eq. 7), the window
    count (``"count"``), or ``10^(mean_rssi_a / rssi_scale_db)`` (``"rssi"``; with the path-loss
    model this is ``1 / d_hat^(10 n / rssi_scale_db)``, i.e. inverse estimated distance for the
    default 30 dB and an exponent of 3).

    Args:
        anchors_xy: (A, 2) anchor positions, finite (else a ``ValueError`` naming the anchor).
        times: (R, E) event times (s), padded; any order.
        anchor: (R, E) anchor index of each event.
        query_times: (R, T) times to localize at (non-finite -> no fix).
        window: window length (s), > 0.
        threshold: beacons needed in the window to be connected, >= 1.
        min_anchors: connected anchors needed for a fix, >= 1.
        weighting: ``"none"`` | ``"count"`` | ``"rssi"``.
        rssi: (R, E) dBm, required for ``"rssi"`` weighting; must be finite on every event that
            counts (valid, finite time, within ``max_range``): a NaN or inf there is a
            ``ValueError`` naming the robot and event.
        valid: (R, E) bool, False for padding / not received. Non-finite times are invalid too.
        ranges: (R, E) measured range of each event (m), required with ``max_range``.
        max_range: range gate: events with a range above it do not count as received.
        rssi_scale_db: dB per decade of weight for ``"rssi"`` weighting.

    Returns:
        :class:`CentroidFix` with xy (R, T, 2), valid (R, T), connected (R, T, A).
    """
    check_choice(weighting, "weighting", ("none", "count", "rssi"))
    if not window > 0:
        raise ValueError(f"window: expected > 0, got {window}")
    if int(threshold) < 1:
        raise ValueError(f"threshold: expected >= 1, got {threshold}")
    if int(min_anchors) < 1:
        raise ValueError(f"min_anchors: expected >= 1, got {min_anchors}")
    anchors_xy, times, anchor, query_times, ok, rssi = _checked_events(
        anchors_xy, times, anchor, query_times, valid, ranges, max_range,
        rssi if weighting == "rssi" else None, weighting == "rssi")
    A = anchors_xy.shape[0]
    count, rsum = _window_sums(
        times.to(torch.float64), anchor.clamp(0, A - 1), ok, rssi,
        query_times, A, float(window),
    )
    dtype = anchors_xy.dtype if anchors_xy.is_floating_point() else torch.float64
    connected = (count >= int(threshold)) & torch.isfinite(query_times)[..., None]
    w = _weights(connected, count, rsum, weighting, rssi_scale_db, dtype)
    n_conn = connected.sum(-1)
    ok_fix = n_conn >= int(min_anchors)
    wsum = w.sum(-1, keepdim=True)
    xy = (w @ anchors_xy.to(dtype)) / torch.where(wsum > 0, wsum, torch.ones_like(wsum))
    xy = torch.where(ok_fix[..., None], xy, torch.full_like(xy, float("nan")))
    return CentroidFix(xy=xy, valid=ok_fix, connected=connected)


class CentroidLocalizer:
    """The WSN centroid localizer (Eq. 7): holds the anchors and the connectivity rule.

    Args:
        anchors_xy: (A, 2) anchor positions (m); their device and float dtype are those of the fixes.
        window: sliding window (s); an anchor's beacons count when ``q - window < t <= q``.
        threshold: beacons within the window needed for a connection.
        min_anchors: connected anchors needed for a fix; fewer gives no fix (masked).
        weighting: ``"none"`` (plain centroid, Eq. 7), ``"count"`` or ``"rssi"``.
        max_range: optional range gate for logs that carry a range per event (real sighting logs):
            an event beyond it is not "received".
        rssi_scale_db: see :func:`centroid_localize`.

    Example:
        >>> anchors = torch.tensor([[0., 0.], [4., 0.]])
        >>> loc = CentroidLocalizer(anchors, window=1.0, threshold=1, min_anchors=2)
        >>> fix = loc.localize(torch.tensor([[0.5, 0.6]]), torch.tensor([[0, 1]]), torch.tensor([[1.0]]))
        >>> fix.xy
        tensor([[[2., 0.]]])
    """

    def __init__(
        self,
        anchors_xy: torch.Tensor,
        window: float = 2.0,
        threshold: int = 2,
        min_anchors: int = 1,
        weighting: str = "none",
        *,
        max_range: float | None = None,
        rssi_scale_db: float = 30.0,
    ) -> None:
        anchors_xy = as_tensor(anchors_xy, "anchors_xy")
        check_shape(anchors_xy, "anchors_xy", ("A", 2))
        check_anchors(anchors_xy)
        check_choice(weighting, "weighting", ("none", "count", "rssi"))
        if not anchors_xy.is_floating_point():
            anchors_xy = anchors_xy.to(torch.float64)
        self.anchors_xy = anchors_xy
        self.window = float(window)
        self.threshold = int(threshold)
        self.min_anchors = int(min_anchors)
        self.weighting = weighting
        self.max_range = max_range
        self.rssi_scale_db = float(rssi_scale_db)

    def __repr__(self) -> str:
        return (
            f"CentroidLocalizer(A={self.anchors_xy.shape[0]}, window={self.window}, "
            f"threshold={self.threshold}, min_anchors={self.min_anchors}, weighting={self.weighting!r}, "
            f"max_range={self.max_range})"
        )

    def localize(
        self,
        times: torch.Tensor,
        anchor: torch.Tensor,
        query_times: torch.Tensor,
        *,
        rssi: torch.Tensor | None = None,
        valid: torch.Tensor | None = None,
        ranges: torch.Tensor | None = None,
    ) -> CentroidFix:
        """Fixes at ``query_times`` (R, T) from reception events ``times``/``anchor`` (R, E).

        See :func:`centroid_localize` for the arguments; returns xy (R, T, 2), valid (R, T),
        connected (R, T, A).
        """
        return centroid_localize(
            self.anchors_xy, times, anchor, query_times, window=self.window, threshold=self.threshold,
            min_anchors=self.min_anchors, weighting=self.weighting, rssi=rssi, valid=valid,
            ranges=ranges, max_range=self.max_range, rssi_scale_db=self.rssi_scale_db,
        )
