"""The RSS-likelihood fix on a grid: the posterior of the receiver position given one fix's RSS
vector under the fitted log-distance path loss (log-normal shadowing), evaluated on a grid of
candidate positions (the area's floor plan, or the anchors' bounding box), batched over fixes and
chunked.

Per fix ``q`` and grid point ``g``, with the anchors ``a`` heard (finite RSS)::

    nll_qg = sum_a rho((rss_qa - mu_a(||g - p_a||)) / sigma_a)     mu_a: :class:`PathLossFit`

``rho(z) = z^2 / 2`` (Gaussian shadowing) or Huber's ``rho`` (``huber=c``: quadratic up to ``|z| = c``,
linear beyond; robust to an anchor behind a wall). The posterior ``w_qg ∝ exp(-nll_qg)`` (a flat
prior over the grid) gives the fix as its mean (the minimum-mean-square-error estimate, which the
mean error rewards) and its covariance (the spread of the posterior: the fix's R before the
filter's calibrated scale). Unlike least-squares multilateration there is no starting point and no
local minimum, and the fix stays inside the grid (the floor plan). A fix with no anchor heard has no
fix (``valid`` False, counted by the caller).
"""

from __future__ import annotations

import numpy as np
import torch

from .pathloss_fit import PathLossFit

__all__ = ["area_grid", "rss_posterior"]


def _inside(poly: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Even-odd rule point-in-polygon, vectorised over points (loop over the polygon's edges)."""
    x, y = pts[:, 0], pts[:, 1]
    inside = np.zeros(len(pts), bool)
    for (x1, y1), (x2, y2) in zip(poly, np.roll(poly, -1, axis=0)):  # a few dozen edges
        cross = (y1 > y) != (y2 > y)
        xi = x1 + (y - y1) * (x2 - x1) / np.where(y2 != y1, y2 - y1, 1.0)
        inside ^= cross & (x < xi)
    return inside


def area_grid(step: float, *, polygon: np.ndarray | None = None, anchor_xy: np.ndarray | None = None,
              margin: float = 1.0) -> torch.Tensor:
    """Grid points (M, 2) every ``step`` m: inside ``polygon`` (K, 2) (a floor plan), else over the
    anchors' bounding box grown by ``margin`` m.

    Example:
        >>> area_grid(1.0, polygon=np.array([[0, 0], [2, 0], [2, 1], [0, 1]], float)).tolist()
        [[0.5, 0.5], [1.5, 0.5]]
    """
    if step <= 0:
        raise ValueError(f"step: expected > 0, got {step}")
    if polygon is not None:
        poly = np.asarray(polygon, dtype=np.float64)
        if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3 or not np.isfinite(poly).all():
            raise ValueError(f"polygon: expected (K >= 3, 2) finite vertices, got {poly.shape}")
        lo, hi = poly.min(0), poly.max(0)
    elif anchor_xy is not None:
        a = np.asarray(anchor_xy, dtype=np.float64)
        lo, hi = a.min(0) - margin, a.max(0) + margin
    else:
        raise ValueError("area_grid: give a polygon or the anchor positions")
    gx = np.arange(lo[0] + step / 2, hi[0], step)
    gy = np.arange(lo[1] + step / 2, hi[1], step)
    g = np.stack(np.meshgrid(gx, gy), -1).reshape(-1, 2)
    if polygon is not None:
        g = g[_inside(poly, g)]
    if not len(g):
        raise ValueError(f"area_grid: no grid point at step {step} inside the area")
    return torch.as_tensor(g)


def rss_posterior(
    grid: torch.Tensor, anchor_xy: torch.Tensor, rss: torch.Tensor, pathloss: PathLossFit, *,
    huber: float | None = None, chunk: int = 256,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Posterior mean and covariance of each fix's position on the grid (module docstring).

    Args:
        grid: (M, 2) candidate positions. anchor_xy: (A, 2) anchors (finite).
        rss: (Q, A) mean RSS per fix (dBm, NaN: not heard).
        pathloss: the fitted path loss (per anchor ``p0``, ``n``, ``sigma``, height).
        huber: Huber's threshold on the normalised residual, or None (Gaussian).
        chunk: fixes per (chunk, M, A) block.

    Returns:
        ``(xy (Q, 2), cov (Q, 2, 2), valid (Q,))``: NaN / identity where no anchor is heard.

    Example (one anchor heard at its 1 m RSS: the posterior is the ring at 1 m, its mean the anchor):
        >>> pl = PathLossFit(torch.tensor([-40.0]).double(), torch.tensor([2.0]).double(),
        ...                  torch.tensor([1.0]).double(), 0.0, torch.ones(1).double(), True)
        >>> g = area_grid(0.1, anchor_xy=np.zeros((1, 2)), margin=3.0)
        >>> xy, cov, ok = rss_posterior(g, torch.zeros(1, 2).double(), torch.tensor([[-40.0]]).double(), pl)
        >>> [abs(round(v, 6)) for v in xy[0].tolist()], ok.tolist()
        ([0.0, 0.0], [True])
    """
    bad = torch.nonzero(~torch.isfinite(anchor_xy).all(-1)).flatten()
    if len(bad):
        raise ValueError(f"anchor_xy: anchor {int(bad[0])} has a non-finite position "
                         f"{anchor_xy[bad[0]].tolist()}")
    if torch.isinf(rss).any():
        raise ValueError("rss: infinite RSS (an unheard anchor is NaN)")
    grid = grid.to(rss)  # the fixes' device and dtype
    mu = pathloss.mean_rss((grid[:, None] - anchor_xy[None].to(rss)).norm(dim=-1)).to(rss)  # (M, A)
    sig = pathloss.sigma.to(rss)
    heard = torch.isfinite(rss)
    r = torch.nan_to_num(rss, nan=0.0)
    iv = heard.to(rss.dtype) / sig**2  # (Q, A): 1 / sigma^2 where heard, else 0
    M, A = mu.shape
    chunk = max(1, min(chunk, (1 << 22) // max(M * A, 1)))
    xs, cs = [], []
    for s in range(0, rss.shape[0], chunk):  # chunks of fixes bound the (chunk, M, A) block
        rq, ivq = r[s:s + chunk], iv[s:s + chunk]
        if huber is None:  # sum_a (r - mu)^2 / (2 sigma^2) as matrix products, no (chunk, M, A) block
            nll = 0.5 * ((ivq * rq**2).sum(-1, keepdim=True) - 2 * (ivq * rq) @ mu.T + ivq @ (mu**2).T)
        else:
            a = (rq[:, None, :] - mu[None]).abs() * ivq.sqrt()[:, None, :]
            nll = torch.where(a <= huber, 0.5 * a**2, huber * a - 0.5 * huber**2).sum(-1)
        w = torch.softmax(-nll, dim=-1)  # (c, M)
        m = w @ grid
        d = grid[None] - m[:, None]
        xs.append(m)
        cs.append(torch.einsum("qm,qmi,qmj->qij", w, d, d))
    xy, cov = torch.cat(xs), torch.cat(cs)
    valid = torch.isfinite(rss).any(-1)
    eye = torch.eye(2, dtype=rss.dtype, device=rss.device)
    return (torch.where(valid[:, None], xy, torch.full_like(xy, float("nan"))),
            torch.where(valid[:, None, None], cov, eye.expand_as(cov)), valid)
