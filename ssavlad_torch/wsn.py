"""Wireless sensor network: beacon reception and the (weighted) centroid localizer (Eq. 7).

Anchors at known positions broadcast beacons; each beacon slot is received or not according to a
log-distance path-loss model with log-normal shadowing, a receiver sensitivity and a packet-loss rate.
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

import math
from dataclasses import dataclass
from typing import Any, NamedTuple, Sequence

import torch

from ._checks import as_tensor, check_choice, check_shape

__all__ = [
    "PathLoss",
    "simulate_beacons",
    "events_from_rssi",
    "CentroidFix",
    "CentroidLocalizer",
    "centroid_localize",
    "fix_covariance",
    "correlation_time",
    "calibrate_fix_covariance",
]


@dataclass(frozen=True)
class PathLoss:
    """Log-distance path-loss model with shadowing:
    ``RSSI(d) = p0_dbm - 10 exponent log10(d / d0) + N(0, shadowing_db^2)``.

    A beacon is received when its RSSI reaches ``sensitivity_dbm`` and it is not lost (independently,
    with probability ``packet_loss``). Distances below ``d0`` are treated as ``d0`` (near field: the
    RSSI saturates at ``p0_dbm``).

    The defaults describe a low-power indoor radio (2.4 GHz, 0 dBm transmitter, walls and furniture):
    -45 dBm at 1 m, exponent 3, 4 dB shadowing, -72 dBm sensitivity, 5 % packet loss. The mean RSSI
    meets the sensitivity at ``d0 10^((p0 - sensitivity) / (10 exponent)) = 7.9 m``; reception
    probability is 0.94 at 4 m, 0.63 at 7 m and 0.22 at 10 m (see :meth:`connection_range`).

    Attributes:
        p0_dbm: mean RSSI at the reference distance ``d0`` (dBm).
        d0: reference distance (m).
        exponent: path-loss exponent (2 in free space, 2.5-4 indoors).
        shadowing_db: standard deviation of the log-normal shadowing (dB), i.i.d. per beacon.
        sensitivity_dbm: the weakest RSSI the receiver decodes (dBm).
        packet_loss: probability that a beacon above sensitivity is still lost (collisions, CRC).
    """

    p0_dbm: float = -45.0
    d0: float = 1.0
    exponent: float = 3.0
    shadowing_db: float = 4.0
    sensitivity_dbm: float = -72.0
    packet_loss: float = 0.05

    def __post_init__(self) -> None:
        if not self.d0 > 0:
            raise ValueError(f"PathLoss.d0: expected > 0, got {self.d0}")
        if not self.exponent > 0:
            raise ValueError(f"PathLoss.exponent: expected > 0, got {self.exponent}")
        if not self.shadowing_db >= 0:
            raise ValueError(f"PathLoss.shadowing_db: expected >= 0, got {self.shadowing_db}")
        if not 0.0 <= self.packet_loss < 1.0:
            raise ValueError(f"PathLoss.packet_loss: expected in [0, 1), got {self.packet_loss}")
        for name in ("p0_dbm", "sensitivity_dbm"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"PathLoss.{name}: expected a finite number, got {getattr(self, name)}")

    def mean_rssi(self, d: torch.Tensor) -> torch.Tensor:
        """Mean RSSI (dBm) at distance ``d`` (m), any shape."""
        d = torch.as_tensor(d)
        d = d.to(torch.promote_types(d.dtype, torch.float32))
        return self.p0_dbm - 10.0 * self.exponent * torch.log10(d.clamp_min(self.d0) / self.d0)

    def reception_probability(self, d: torch.Tensor, extra_loss_db: torch.Tensor | float = 0.0) -> torch.Tensor:
        """Probability that one beacon sent from distance ``d`` (m) is received, any shape.

        ``(1 - packet_loss) * P(mean_rssi(d) - extra_loss_db + shadowing >= sensitivity)``.
        """
        margin = self.mean_rssi(d) - extra_loss_db - self.sensitivity_dbm
        if self.shadowing_db == 0:
            p = (margin >= 0).to(margin.dtype)
        else:
            p = torch.special.ndtr(margin / self.shadowing_db)
        return (1.0 - self.packet_loss) * p

    def connection_range(self) -> float:
        """Distance (m) where the mean RSSI equals the sensitivity (the median reception range
        without packet loss)."""
        return self.d0 * 10.0 ** ((self.p0_dbm - self.sensitivity_dbm) / (10.0 * self.exponent))


def simulate_beacons(
    anchors_xy: torch.Tensor,
    robot_xy: torch.Tensor,
    path_loss: PathLoss,
    *,
    generator: torch.Generator,
    extra_loss_db: torch.Tensor | None = None,
) -> torch.Tensor:
    """Simulate one beacon slot per anchor per time step and return the received RSSI.

    The caller picks the slot times (e.g. from the beacon rate); shadowing and packet loss are drawn
    i.i.d. per slot from ``generator`` (which fixes the device of the draws), so a seed gives the
    same receptions.

    Args:
        anchors_xy: anchor positions (A, 2), m.
        robot_xy: receiver positions at each slot (R, T, 2), m.
        path_loss: the channel model.
        generator: the random source (its device is used for the draws).
        extra_loss_db: additional attenuation per link (R, T, A) in dB, e.g. walls crossed.

    Returns:
        rssi (R, T, A) in dBm, NaN where the beacon was not received. Float dtype of ``robot_xy``
        (float64 for integer input), on ``robot_xy``'s device.
    """
    anchors_xy = as_tensor(anchors_xy, "anchors_xy")
    robot_xy = as_tensor(robot_xy, "robot_xy")
    sizes = check_shape(anchors_xy, "anchors_xy", ("A", 2))
    s2 = check_shape(robot_xy, "robot_xy", ("R", "T", 2))
    dtype = robot_xy.dtype if robot_xy.is_floating_point() else torch.float64
    dev = robot_xy.device
    robot_xy = robot_xy.to(dtype)
    anchors_xy = anchors_xy.to(device=dev, dtype=dtype)
    shape = (s2["R"], s2["T"], sizes["A"])
    d = torch.linalg.vector_norm(robot_xy[:, :, None, :] - anchors_xy[None, None], dim=-1)
    rssi = path_loss.mean_rssi(d)
    if extra_loss_db is not None:
        extra_loss_db = as_tensor(extra_loss_db, "extra_loss_db", dtype=dtype, device=dev)
        check_shape(extra_loss_db, "extra_loss_db", ("R", "T", "A"), **s2, A=sizes["A"])
        rssi = rssi - extra_loss_db
    gdev = generator.device
    shadow = torch.randn(shape, generator=generator, device=gdev, dtype=dtype).to(dev)
    lost = torch.rand(shape, generator=generator, device=gdev, dtype=dtype).to(dev) < path_loss.packet_loss
    rssi = rssi + path_loss.shadowing_db * shadow
    received = (rssi >= path_loss.sensitivity_dbm) & ~lost
    return torch.where(received, rssi, torch.full_like(rssi, float("nan")))


def events_from_rssi(slot_times: torch.Tensor, rssi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Turn a slot grid of receptions (:func:`simulate_beacons`) into padded reception events.

    Args:
        slot_times: (R, T) time of each slot (s); the slots of all anchors share a time step.
        rssi: (R, T, A) dBm, NaN where not received.

    Returns:
        ``(times, anchor, rssi, valid)``, each (R, T*A): event times, anchor indices, RSSI and
        the validity mask (False where nothing was received), ready for
        :meth:`CentroidLocalizer.localize`.
    """
    rssi = as_tensor(rssi, "rssi")
    s = check_shape(rssi, "rssi", ("R", "T", "A"))
    slot_times = as_tensor(slot_times, "slot_times", device=rssi.device)
    check_shape(slot_times, "slot_times", ("R", "T"), R=s["R"], T=s["T"])
    R, T, A = s["R"], s["T"], s["A"]
    times = slot_times[:, :, None].expand(R, T, A).reshape(R, T * A)
    anchor = torch.arange(A, device=rssi.device).expand(R, T, A).reshape(R, T * A)
    flat = rssi.reshape(R, T * A)
    return times, anchor, flat, ~torch.isnan(flat)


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
        anchors_xy: (A, 2) anchor positions.
        times: (R, E) event times (s), padded; any order.
        anchor: (R, E) anchor index of each event.
        query_times: (R, T) times to localize at (non-finite -> no fix).
        window: window length (s), > 0.
        threshold: beacons needed in the window to be connected, >= 1.
        min_anchors: connected anchors needed for a fix, >= 1.
        weighting: ``"none"`` | ``"count"`` | ``"rssi"``.
        rssi: (R, E) dBm, required for ``"rssi"`` weighting.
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
    anchors_xy = as_tensor(anchors_xy, "anchors_xy")
    A = check_shape(anchors_xy, "anchors_xy", ("A", 2))["A"]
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
    if weighting == "rssi":
        if rssi is None:
            raise ValueError("rssi: required for weighting='rssi'")
        rssi = as_tensor(rssi, "rssi", device=dev)
        check_shape(rssi, "rssi", ("R", "E"), **s)
        ok = ok & torch.isfinite(rssi)
    count, rsum = _window_sums(
        times.to(torch.float64), anchor.clamp(0, A - 1), ok, rssi if weighting == "rssi" else None,
        query_times, A, float(window),
    )
    dtype = anchors_xy.dtype if anchors_xy.is_floating_point() else torch.float64
    connected = (count >= int(threshold)) & torch.isfinite(query_times)[..., None]
    if weighting == "none":
        w = connected.to(dtype)
    elif weighting == "count":
        w = torch.where(connected, count.to(dtype), torch.zeros((), dtype=dtype, device=dev))
    else:
        mean = torch.where(connected, rsum / count.clamp_min(1), torch.full_like(rsum, -torch.inf))
        # Relative to the strongest connected anchor so the powers never overflow; the ratio cancels.
        ref = mean.amax(dim=-1, keepdim=True)
        ref = torch.where(torch.isfinite(ref), ref, torch.zeros_like(ref))
        w = torch.where(connected, 10.0 ** ((mean - ref) / rssi_scale_db), torch.zeros_like(mean)).to(dtype)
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
        >>> loc = CentroidLocalizer(torch.tensor([[0., 0.], [4., 0.]]), window=1.0, threshold=1, min_anchors=2)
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
            f"CentroidLocalizer(A={self.anchors_xy.shape[0]}, window={self.window}, threshold={self.threshold}, "
            f"min_anchors={self.min_anchors}, weighting={self.weighting!r}, max_range={self.max_range})"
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


def fix_covariance(
    fixes: torch.Tensor, truth: torch.Tensor, valid: torch.Tensor, *, center: bool = True
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Empirical (calibrated) covariance of position fixes against ground truth.

    Use it on a simulation (or a calibration run) to set the measurement covariance ``R`` of the
    fixes in the EKF. The errors of centroid fixes are biased and correlated in time, so an EKF fed
    every step at this covariance is over-confident; inflate it or subsample the fixes.

    Args:
        fixes: (..., 2) estimated positions.
        truth: (..., 2) true positions.
        valid: (...) bool, the samples to use (also requires finite fixes and truth).
        center: subtract the mean error (covariance) or not (second moment about zero).

    Returns:
        ``(cov (2, 2), bias (2,), n)``: the covariance, the mean error and the sample count.
    """
    fixes = as_tensor(fixes, "fixes")
    truth = as_tensor(truth, "truth", device=fixes.device)
    valid = as_tensor(valid, "valid", device=fixes.device).bool()
    if fixes.shape != truth.shape or fixes.shape[-1:] != (2,):
        raise ValueError(f"fixes/truth: expected the same shape (..., 2), got {tuple(fixes.shape)} and {tuple(truth.shape)}")
    if valid.shape != fixes.shape[:-1]:
        raise ValueError(f"valid: expected shape {tuple(fixes.shape[:-1])}, got {tuple(valid.shape)}")
    dtype = fixes.dtype if fixes.is_floating_point() else torch.float64
    err = (fixes.to(dtype) - truth.to(dtype)).reshape(-1, 2)
    use = valid.reshape(-1) & torch.isfinite(err).all(-1)
    e = err[use]
    n = int(e.shape[0])
    if n < 2:
        raise ValueError(f"fix_covariance: need at least 2 valid samples, got {n}")
    bias = e.mean(0)
    d = e - bias if center else e
    cov = d.T @ d / (n - 1 if center else n)
    return cov, bias, n


def correlation_time(errors: torch.Tensor, *, max_lag: int = 60, cutoff: float = 0.05) -> float:
    """Integrated autocorrelation time of a sequence of fix errors, in samples.

    ``tau = 1 + 2 sum_k rho_k`` over lags k = 1.. until the autocorrelation (averaged over the
    components) first drops below ``cutoff``. The mean of n correlated fixes carries the information
    of n / tau independent ones, so an EKF fed every sample should use ``tau * cov`` as R (the centroid
    of slowly changing connected anchors is strongly correlated in time: tau ~ 10 s at 1 Hz).

    Args:
        errors: (N, m) consecutive errors of one source (fix minus truth), evenly spaced in time.

    Returns:
        tau >= 1.
    """
    e = as_tensor(errors, "errors").to(torch.float64)
    if e.ndim != 2 or e.shape[0] < 3:
        raise ValueError(f"errors: expected shape (N >= 3, m), got {tuple(e.shape)}")
    e = e - e.mean(0)
    var = (e * e).mean(0)
    if bool((var <= 0).all()):
        return 1.0
    tau = 1.0
    for k in range(1, min(max_lag, e.shape[0] - 1) + 1):
        rho = float(((e[:-k] * e[k:]).mean(0) / var.clamp_min(1e-300)).mean())
        if rho < cutoff:
            break
        tau += 2.0 * rho
    return tau



def calibrate_fix_covariance(errors: Sequence[torch.Tensor]) -> tuple[torch.Tensor, dict[str, Any]]:
    """The EKF's R for a fix source from its errors on calibration runs with known poses.

    ``R = tau * cov``: the errors' covariance (pooled over the runs, :func:`fix_covariance`) times
    their integrated autocorrelation time (:func:`correlation_time`, averaged over the runs
    weighted by their length): n correlated fixes carry the information of n / tau independent ones.

    Args:
        errors: one (N_i, 2) tensor per calibration run of consecutive fix errors (fix minus the
            point the filter compares it with), N_i >= 3.

    Returns:
        ``(R (2, 2), info)`` with info ``cov`` (2 x 2 list), ``bias`` (2,), ``tau_samples``, ``n``.
    """
    if not errors:
        raise ValueError("calibrate_fix_covariance: no calibration errors")
    taus = [(correlation_time(e), len(e)) for e in errors]
    e = torch.cat([as_tensor(x, "errors").to(torch.float64) for x in errors])
    cov, bias, n = fix_covariance(e, torch.zeros_like(e), torch.ones(len(e), dtype=torch.bool))
    tau = sum(t * m for t, m in taus) / sum(m for _, m in taus)
    return cov * tau, {"cov": cov.tolist(), "bias": bias.tolist(), "tau_samples": tau, "n": n}
