"""Log-distance path loss fitted on calibration data: global, per anchor, or per-anchor offsets
(one intercept per anchor, a common slope: the anchors' gain differences).

Model: ``rss = p0 - 10 n log10(d / 1 m) + e``, ``e ~ N(0, sigma^2)`` (log-normal shadowing), with
``d = sqrt(d_xy^2 + h^2)``: ``h`` the anchors' height above the receiver. ``p0`` and ``n`` by least
squares (closed-form normal equations, batched over anchors by scatter sums); ``h`` by the rule: the
value of ``heights`` with the smallest residual variance of the global fit. The inversion
(:meth:`PathLossFit.ranges`) gives ranges and their standard deviations
``sigma_r = d ln(10) sigma / (10 n)`` (first-order propagation of the shadowing), the weights of
multilateration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch

__all__ = ["PathLossFit", "fit_path_loss"]


@dataclass
class PathLossFit:
    """Fitted parameters. ``p0``, ``n``, ``sigma``: (A,) per anchor (equal entries for a global
    fit); ``height`` (m); ``count`` (A,) calibration samples per anchor; ``per_anchor`` which fit
    (``"offset"``: an intercept per anchor, one common slope)."""

    p0: torch.Tensor
    n: torch.Tensor
    sigma: torch.Tensor
    height: float
    count: torch.Tensor
    per_anchor: bool | str

    def mean_rss(self, d_xy: torch.Tensor) -> torch.Tensor:
        """Expected RSS (dBm) (Q, A) at horizontal distances ``d_xy`` (Q, A)."""
        d = torch.sqrt(d_xy**2 + self.height**2).clamp_min(0.1)
        return self.p0.to(d) - 10 * self.n.to(d) * torch.log10(d)

    def distance(self, rss: torch.Tensor) -> torch.Tensor:
        """Slant ranges (m) from RSS (Q, A): the model inverted, ``10^((p0 - rss) / (10 n))`` (NaN
        stays NaN)."""
        return 10 ** ((self.p0.to(rss) - rss) / (10 * self.n.to(rss)))

    def ranges(self, rss: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Horizontal ranges (m) and their standard deviations from RSS (Q, A) (NaN stays NaN)."""
        n, sigma = self.n.to(rss), self.sigma.to(rss)
        d = self.distance(rss)
        sd = d * math.log(10) * sigma / (10 * n)
        d_xy = torch.sqrt((d**2 - self.height**2).clamp_min(0.0))
        return d_xy, sd * d / d_xy.clamp_min(0.25)


def _lsq(x: torch.Tensor, y: torch.Tensor, group: torch.Tensor, n_groups: int):
    """Per-group least squares ``y = a + b x``: (a, b, residual std, count), each (G,)."""
    def s(v: torch.Tensor) -> torch.Tensor:
        return torch.zeros(n_groups, dtype=v.dtype, device=v.device).index_add_(0, group, v)
    n, sx, sy, sxx, sxy = s(torch.ones_like(x)), s(x), s(y), s(x * x), s(x * y)
    det = n * sxx - sx * sx
    b = (n * sxy - sx * sy) / det
    a = (sy - b * sx) / n
    r = y - a[group] - b[group] * x
    dof = (n - 2).clamp_min(1)
    return a, b, torch.sqrt(s(r * r) / dof), n


def fit_path_loss(
    d_xy: torch.Tensor, rss: torch.Tensor, anchor: torch.Tensor, n_anchors: int, *,
    per_anchor: bool | str = True, heights: Sequence[float] = (0.0,), min_samples: int = 30,
) -> PathLossFit:
    """Fit the log-distance model on calibration samples.

    Args:
        d_xy: (N,) horizontal distances (m) between the true receiver position and the anchor.
        rss: (N,) measured RSS (dBm), finite.
        anchor: (N,) anchor index of each sample.
        n_anchors: A.
        per_anchor: fit ``p0``, ``n``, ``sigma`` per anchor (anchors with fewer than ``min_samples``
            samples, or a non-physical slope ``n <= 0``, take the global values), ``"offset"``: an
            intercept ``p0`` per anchor with one common slope ``n`` and ``sigma`` (the anchors' gain
            differences: least squares with one dummy per anchor; anchors with fewer than
            ``min_samples`` samples take the global intercept), or ``False``: one global fit.
        heights: candidate anchor heights ``h`` (m); the global fit's smallest residual wins.
        min_samples: the least samples for a per-anchor fit.

    Returns:
        :class:`PathLossFit`.

    Example:
        >>> d = torch.tensor([1.0, 10.0, 100.0, 1.0, 10.0, 100.0], dtype=torch.float64)
        >>> fit = fit_path_loss(d, -40 - 20 * torch.log10(d), torch.zeros(6, dtype=torch.long), 1)
        >>> round(float(fit.p0[0]), 6), round(float(fit.n[0]), 6)
        (-40.0, 2.0)
    """
    d_xy, rss = d_xy.to(torch.float64), rss.to(torch.float64)
    if not torch.isfinite(rss).all():
        i = int(torch.nonzero(~torch.isfinite(rss))[0])
        raise ValueError(f"rss: sample {i} is not finite ({float(rss[i])})")
    zero = torch.zeros_like(anchor)
    best = None
    for h in heights:  # a handful of candidates: the loop is over settings, not samples
        x = -10 * torch.log10(torch.sqrt(d_xy**2 + h**2).clamp_min(0.1))
        a, b, sd, n = _lsq(x, rss, zero, 1)
        if best is None or float(sd[0]) < best[0]:
            best = (float(sd[0]), float(h), x, a, b, sd)
    _, h, x, a_g, b_g, sd_g = best
    A = n_anchors
    p0, slope, sigma = a_g.expand(A).clone(), b_g.expand(A).clone(), sd_g.expand(A).clone()
    count = torch.zeros(A, dtype=torch.float64, device=rss.device).index_add_(0, anchor, torch.ones_like(rss))
    if per_anchor == "offset":
        return _offset_fit(x, rss, anchor, A, h, (p0, slope, sigma), count, min_samples)
    if per_anchor:
        a, b, sd, n = _lsq(x, rss, anchor, A)
        ok = (n >= min_samples) & (b > 0) & torch.isfinite(a) & torch.isfinite(b)
        p0, slope, sigma = torch.where(ok, a, p0), torch.where(ok, b, slope), torch.where(ok, sd, sigma)
    return PathLossFit(p0=p0, n=slope, sigma=sigma, height=h, count=count, per_anchor=per_anchor)


def _offset_fit(x: torch.Tensor, y: torch.Tensor, anchor: torch.Tensor, A: int, h: float, glob: tuple,
                count: torch.Tensor, min_samples: int) -> PathLossFit:
    """``y = p0_a + b x``: one slope from the anchor-centred sums (the within-group regression),
    then each anchor's intercept; anchors with too few samples keep the global intercept, and a
    non-physical common slope (``<= 0``) the global fit ``glob`` = (p0, n, sigma)."""
    def s(v: torch.Tensor) -> torch.Tensor:
        return torch.zeros(A, dtype=v.dtype, device=v.device).index_add_(0, anchor, v)
    n = s(torch.ones_like(x))
    mx, my = s(x) / n.clamp_min(1), s(y) / n.clamp_min(1)
    xc, yc = x - mx[anchor], y - my[anchor]
    b = (xc * yc).sum() / (xc * xc).sum()
    if not (torch.isfinite(b) and b > 0):
        return PathLossFit(*glob, height=h, count=count, per_anchor="offset")
    ok = n >= min_samples
    p0 = torch.where(ok, my - b * mx, glob[0])
    r = y - p0[anchor] - b * x
    sigma = torch.sqrt((r * r).sum() / max(len(y) - int(ok.sum()) - 1, 1))
    return PathLossFit(p0=p0, n=b.expand(A).clone(), sigma=sigma.expand(A).clone(), height=h, count=count,
                       per_anchor="offset")
