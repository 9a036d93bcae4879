"""The UWB experiment (libRSF Labyrinth): differential drive from the real wheel velocities
(Eqs. 14-19) with range-only updates (:class:`~ssavlad_torch.wsn.range_model.RangeOnly`), against
dead reckoning and per-epoch multilateration.

Rules fitted on the calibration segment (ground truth there only):
- range bias per anchor: the mean of ``range - true distance``; the ranges are corrected by it
  everywhere; the range standard deviation: pooled over the anchors or per anchor (chosen with the
  noise scale below), R of a range = its anchor's variance;
- the odometry noise scale s (the wheel-velocity variances of the file times s, as the travel
  variance ``s var dt^2`` per step, plus Eq. 19 terms ``k = s * 1e-4``): the grid value with the
  smallest calibration RMSE of the EKF (jointly with the pooled / per-anchor range sigma).

The EKF starts at each segment's first multilateration fix (position covariance from LM) with a bank
of ``n_headings`` heading hypotheses evenly spread, all run at once (batched); its output at each
epoch is the hypothesis with the largest cumulative measurement log-likelihood so far (causal; no
ground truth). Dead reckoning is given the true start pose (the heading from the first 0.1 m of
true motion): a baseline, not a method.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from ..datasets._csv import DatasetFormatError
from ..motion import DiffDrive
from ..wsn.multilateration import multilaterate
from ..wsn.range_model import RangeOnly

__all__ = ["UwbConfig", "UwbSegment", "fit_uwb", "run_uwb", "last_ranges", "ekf_bank", "ekf_uwb"]


@dataclass
class UwbConfig:
    """``noise_scale``: the odometry-noise grid; ``n_headings``: heading hypotheses."""

    noise_scale: list[float] = field(
        default_factory=lambda: [0.3, 1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0, 3000.0])
    n_headings: int = 16


@dataclass
class UwbSegment:
    """t (T,) epochs; odometry v_r, v_l (T,) at the epochs; range r (T,), anchor index (T,) (one
    range per epoch, NaN none); gt (T, 2), gt_ok (T,); wheel base b."""

    t: torch.Tensor
    v_r: torch.Tensor
    v_l: torch.Tensor
    var_v: torch.Tensor
    r: torch.Tensor
    anchor: torch.Tensor
    gt: torch.Tensor
    gt_ok: torch.Tensor
    b: float


def last_ranges(r: torch.Tensor, anchor: torch.Tensor, n_anchors: int) -> torch.Tensor:
    """(T, A): at each epoch the latest range to every anchor (NaN before its first), batched by a
    cumulative max of row indices."""
    T = len(r)
    one = torch.nn.functional.one_hot(anchor.clamp_min(0), n_anchors).bool() & torch.isfinite(r)[:, None]
    rows = torch.arange(T, device=r.device)[:, None].expand(one.shape)
    idx = torch.where(one, rows, torch.full_like(rows, -1))
    last = idx.cummax(0).values
    return torch.where(last >= 0, r[last.clamp_min(0)], torch.full(last.shape, float("nan"), dtype=r.dtype))


def _sigma(fit: dict, n_anchors: int) -> torch.Tensor:
    """(A,) range standard deviation per anchor (``fit["sigma"]``: one pooled value or per anchor)."""
    return torch.as_tensor(fit["sigma"], dtype=torch.float64).reshape(-1).expand(n_anchors)


def per_epoch_multilateration(seg: UwbSegment, axy: torch.Tensor, sd: float | torch.Tensor):
    """Per-epoch LM fix from the last range to each anchor (no odometry): (xy (T, 2), cov, valid);
    ``sd``: the range standard deviation, pooled or (A,) per anchor."""
    R = last_ranges(seg.r, seg.anchor, len(axy))
    x0 = axy.mean(0).expand(len(seg.t), 2)
    sdv = torch.as_tensor(sd, dtype=R.dtype).reshape(-1).expand(len(axy))
    return multilaterate(axy, R, sdv.expand_as(R), x0, min_anchors=len(axy))


def fit_uwb(cal: UwbSegment, axy: torch.Tensor, cfg: UwbConfig) -> dict:
    """Range bias / sigma per anchor, then the noise scale (module docstring).

    Raises:
        DatasetFormatError: the EKF never starts on ``cal`` (no epoch with a multilateration fix).
    """
    A = len(axy)
    ok = torch.isfinite(cal.r) & cal.gt_ok
    res = cal.r[ok] - (cal.gt[ok] - axy[cal.anchor[ok]]).norm(dim=-1)
    a = cal.anchor[ok]
    n = torch.zeros(A, dtype=res.dtype).index_add_(0, a, torch.ones_like(res))
    bias = torch.zeros(A, dtype=res.dtype).index_add_(0, a, res) / n.clamp_min(1)
    r2 = (res - bias[a]) ** 2
    pooled = math.sqrt(float(r2.sum() / max(len(res) - A, 1)))
    per = torch.sqrt(torch.zeros(A, dtype=res.dtype).index_add_(0, a, r2) / (n - 1).clamp_min(1))
    per = torch.where(n >= 3, per, torch.full_like(per, pooled))  # too few ranges: the pooled value
    best: tuple = (math.inf,)
    for sigma in (pooled, per):
        for s in cfg.noise_scale:
            fit = {"bias": bias, "sigma": sigma}
            est = ekf_uwb(cal, axy, fit, s, cfg)
            e = (est - cal.gt).norm(dim=-1)[cal.gt_ok]
            rmse = float(torch.sqrt(torch.nanmean(e**2)))
            if rmse < best[0]:
                best = (rmse, sigma, s)
    if len(best) == 1:  # no finite RMSE: the EKF never started (no multilateration fix to start from)
        raise DatasetFormatError(f"UWB: no epoch of the calibration segment has a multilateration fix "
                                 f"to start the EKF from (it needs ranges to all {A} anchor(s), at least 3 "
                                 "not on one line: fewer leave the position ambiguous)")
    return {"bias": bias, "sigma": best[1], "noise_scale": best[2], "cal_rmse": best[0],
            "sigma_model": "pooled" if isinstance(best[1], float) else "per anchor"}


def _corrected(seg: UwbSegment, fit: dict) -> torch.Tensor:
    return seg.r - fit["bias"][seg.anchor.clamp_min(0)]


def ekf_uwb(seg: UwbSegment, axy: torch.Tensor, fit: dict, scale: float, cfg: UwbConfig) -> torch.Tensor:
    """The EKF over one segment: (T, 2) estimates (NaN before the first multilateration fix): at
    each epoch the hypothesis of :func:`ekf_bank` with the largest cumulative log-likelihood."""
    H = cfg.n_headings
    headings = torch.arange(H, dtype=torch.float64) * (2 * math.pi / H) - math.pi + math.pi / H
    xy, ll = ekf_bank(seg, axy, fit, scale, headings, math.pi / H)
    best = ll.argmax(-1)
    return xy[torch.arange(len(best)), best]


def ekf_bank(seg: UwbSegment, axy: torch.Tensor, fit: dict, scale: float, headings: torch.Tensor,
             heading_sd: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The differential-drive EKF with range-only updates, one filter per initial heading (H,),
    batched: started at the first multilateration fix (its LM covariance) with heading std
    ``heading_sd``. Returns ``(xy (T, H, 2), ll (T, H))``: positions (NaN before the start) and the
    cumulative measurement log-likelihood of each hypothesis."""
    T, H = len(seg.t), len(headings)
    r = _corrected(seg, fit)
    xy, cov, ok = per_epoch_multilateration(UwbSegment(**{**seg.__dict__, "r": r}), axy, fit["sigma"])
    out = torch.full((T, H, 2), float("nan"), dtype=r.dtype)
    lls = torch.zeros(T, H, dtype=r.dtype)
    start = int(torch.nonzero(ok)[0]) if bool(ok.any()) else T
    if start >= T:
        return out, lls
    model = DiffDrive(seg.b, k_x=1e-4 * scale, k_y=1e-4 * scale, k_s_theta=1e-4 * scale,
                      k_theta_theta=1e-4 * scale)
    obs = RangeOnly(axy)
    x = torch.zeros(H, 3, dtype=r.dtype)
    x[:, :2] = xy[start]
    x[:, 2] = headings.to(r.dtype)
    P = torch.zeros(H, 3, 3, dtype=r.dtype)
    P[:, :2, :2] = cov[start] + 1e-4 * torch.eye(2, dtype=r.dtype)
    P[:, 2, 2] = heading_sd**2
    ll = torch.zeros(H, dtype=r.dtype)
    R_a = _sigma(fit, len(axy)).to(r.dtype) ** 2
    out[start] = xy[start]
    for k in range(start + 1, T):  # the filter's time recursion over epochs; all hypotheses at once
        dt = float(seg.t[k] - seg.t[k - 1])
        u = torch.stack([seg.v_l[k - 1] * dt, seg.v_r[k - 1] * dt]).expand(H, 2).to(r.dtype)
        F, G = model.jacobians(x, u)
        Q = model.noise(x, u) + scale * float(seg.var_v[k - 1]) * dt**2 * (G @ G.transpose(1, 2))
        x = model.f(x, u).contiguous()
        P = F @ P @ F.transpose(1, 2) + Q
        if torch.isfinite(r[k]):
            lm = seg.anchor[k].expand(H)
            Hk = obs.jacobian(x, lm)
            y = r[k] - obs.h(x, lm)[:, 0]
            R = R_a[seg.anchor[k]]
            S = (Hk @ P @ Hk.transpose(1, 2))[:, 0, 0] + R
            K = (P @ Hk.transpose(1, 2))[:, :, 0] / S[:, None]
            x = x + K * y[:, None]
            x[:, 2] = torch.atan2(torch.sin(x[:, 2]), torch.cos(x[:, 2]))
            IKH = torch.eye(3, dtype=r.dtype) - K[:, :, None] * Hk
            P = IKH @ P @ IKH.transpose(1, 2) + R * K[:, :, None] * K[:, None, :]  # Joseph form
            ll = ll - 0.5 * (y**2 / S + torch.log(S))
        out[k] = x[:, :2]
        lls[k] = ll
    return out, lls


def dead_reckoning_uwb(seg: UwbSegment) -> torch.Tensor:
    """Wheel odometry integrated from the true start pose: (T, 2)."""
    g = seg.gt[seg.gt_ok]
    moved = torch.nonzero((g - g[0]).norm(dim=-1) > 0.1)
    d = g[int(moved[0])] - g[0] if len(moved) else torch.tensor([1.0, 0.0], dtype=g.dtype)
    dt = torch.diff(seg.t)
    u = torch.stack([seg.v_l[:-1] * dt, seg.v_r[:-1] * dt], -1)
    x0 = torch.stack([g[0, 0], g[0, 1], torch.atan2(d[1], d[0])])[None]
    model = DiffDrive(seg.b)
    traj = model.pose_trajectory(x0, u[None])
    return traj[0, :, :2]


def run_uwb(seg: UwbSegment, axy: torch.Tensor, fit: dict, cfg: UwbConfig) -> dict[str, torch.Tensor]:
    """(T, 2) estimates of ``dead-reckoning``, ``multilateration`` and ``EKF-range`` (ranges fused
    with the wheel odometry)."""
    r = _corrected(seg, fit)
    ml, _, ok = per_epoch_multilateration(UwbSegment(**{**seg.__dict__, "r": r}), axy, fit["sigma"])
    return {"dead-reckoning": dead_reckoning_uwb(seg), "multilateration": ml,
            "EKF-range": ekf_uwb(seg, axy, fit, fit["noise_scale"], cfg)}
