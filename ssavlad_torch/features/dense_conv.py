"""Dense upright SIFT as OpenCV computes it, batched: orientation soft-binning and strided 1-D convolutions.

OpenCV's ``SIFT.compute`` at an upright keypoint of size ``s`` on octave 0 (what
:mod:`~ssavlad_torch.features.dense` asks it for) does, per keypoint (``calcSIFTDescriptor``):

1. the image: pyramid octave 0, layer 0, i.e. the 8-bit gray image blurred by a Gaussian of sigma
   ``sqrt(1.6^2 - 0.5^2)`` (the 1.6 of the first level over an assumed camera blur of 0.5), kernel
   ``round(8 sigma + 1) | 1`` = 13 taps, border ``reflect-101``;
2. the keypoint centre rounded to a pixel ``(cx, cy)``; a cell is ``hw = 3 * s / 2`` pixels wide;
3. at every pixel ``(cx + j, cy + i)`` strictly inside the image: the gradient
   ``dx = I[r, c+1] - I[r, c-1]``, ``dy = I[r-1, c] - I[r+1, c]`` (y up), its magnitude and its angle
   in degrees, and the Gaussian window ``exp(-(i^2 + j^2) / (8 hw^2))`` (sigma = 2 cells = half the
   4-cell descriptor width); OpenCV's square window of radius ``round(2.5 sqrt(2) hw)`` (room for
   any rotation) is wider than the ``|i|, |j| < 2.5 hw`` an upright keypoint's cells reach, so its
   integer rounding changes nothing at angle 0;
4. trilinear interpolation into 4 x 4 cells x 8 orientations: the sample's row coordinate
   ``i / hw + 1.5`` (cell centres at 0..3) spreads over the two nearest rows with weights
   ``1 - |distance|``, the same for columns (``j``), and the angle ``/ 45`` over two neighbouring
   orientation bins (circular; bin ``k`` centred at ``45 k`` degrees);
5. the order ``(row * 4 + column) * 8 + orientation``; L2 norm, clipping at 0.2 of it,
   renormalisation to 512 and rounding to integers in [0, 255].

With angle 0 the window and the spatial interpolation are fixed kernels in ``i`` and ``j``
relative to the centre, both separable: the descriptor of cell row ``a``, column ``b`` and
orientation ``k`` at ``(cx, cy)`` is ``sum_ij K_a(i) K_b(j) F_k(cy + i, cx + j)`` with the 1-D
kernels ``K_a(i) = exp(-i^2 / (8 hw^2)) max(0, 1 - |i / hw + 1.5 - a|)`` and the soft-binned
gradient maps ``F_k`` (magnitude times orientation weight; zero on the border and outside the
image). So the whole grid is 8 channels, a strided 1-D convolution along x with 4 kernels and one
along y with 4 kernels, batched over images: no loop over keypoints (:func:`dense_sift_conv`).

The reference is a per-keypoint loop written from the steps above (``tests/test_dense_conv.py``,
equal at 1e-6 in float64) and ``cv2.SIFT.compute`` itself on Corridor images (a few descriptor
entries differ by about 1 of 255, from OpenCV's approximations: ``fastAtan2``'s polynomial angle,
``exp32f``, its Gaussian blur's and float32 summation order; see docs/benchmarks.md).

>>> import torch
>>> g = torch.rand(2, 48, 64, generator=torch.Generator().manual_seed(0)) * 255
>>> dense_sift_conv(g, (8, 16), 0.5).shape   # (B, N, 128), N = len(grid_keypoints(48, 64, (8, 16), 0.5))
torch.Size([2, 200, 128])
>>> r = dense_sift_conv(g, (8,), 0.5, root_sift=True)          # RootSIFT: unit L2 norms
>>> bool(torch.allclose(r.square().sum(-1), torch.ones(r.shape[:2]), atol=1e-5))
True
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from .dense import grid_keypoints

__all__ = ["dense_sift_conv", "cell_kernels", "presmooth", "oriented_gradients", "normalize_sift"]

_D, _N = 4, 8  # OpenCV's SIFT_DESCR_WIDTH (cells per side) and SIFT_DESCR_HIST_BINS (orientations)
_SIGMA, _INIT_SIGMA = 1.6, 0.5  # the first pyramid level's blur, the assumed camera blur
_SCL_FCTR, _MAG_THR, _INT_FCTR = 3.0, 0.2, 512.0  # cell width / scale, clipping, integer scale


def cell_kernels(size: float, *, dtype: torch.dtype = torch.float64,
                 device: torch.device | str | None = None) -> torch.Tensor:
    """The 4 separable window-times-interpolation kernels of a keypoint of size ``size``.

    Returns:
        (4, 2R + 1) tensor, row ``a`` = ``K_a(i)`` for offsets ``i = -R..R`` (``R = floor(2.5 hw)``,
        the half-width of the 4 cells, ``hw = 1.5 size``), the Gaussian window of sigma ``2 hw``
        times the triangle of half-width ``hw`` around cell ``a``'s centre ``(a - 1.5) hw``.
    """
    hw = _SCL_FCTR * size / 2
    r = math.floor((_D / 2 + 0.5) * hw)  # samples with |i| >= 2.5 hw get zero weight
    u = torch.arange(-r, r + 1, dtype=torch.float64) / hw  # offset in cell widths
    a = torch.arange(_D, dtype=torch.float64).unsqueeze(1)
    tri = (1 - (u + _D / 2 - 0.5 - a).abs()).clamp(min=0)
    k = torch.exp(-u.square() / (_D * _D * 0.5)) * tri
    return k.to(dtype=dtype, device=device)


_DENSE_MAX = 512  # axes up to this long use one banded matrix; longer ones tiles of _TILE pixels
_TILE = 128


def _band(kern: torch.Tensor, lead: int, step: int, n: int, length: int) -> torch.Tensor:
    """(length, n * K) matrix of the K kernels (K, L) placed at windows starting at
    ``m * step - lead`` (m < n), the part outside ``[0, length)`` dropped (zero padding)."""
    k, ln = kern.shape
    c = torch.arange(n, device=kern.device)[:, None] * step - lead + torch.arange(ln, device=kern.device)
    ok = (c >= 0) & (c < length)
    m = torch.arange(n, device=kern.device)[:, None].expand(n, ln)
    band = kern.new_zeros(length, n, k)
    band[c[ok], m[ok]] = kern.t().expand(n, ln, k)[ok]
    return band.view(length, n * k)


def _windows(x: torch.Tensor, kern: torch.Tensor, lead: int, step: int, n: int, *,
             left: bool = False) -> torch.Tensor:
    """Correlate an axis of ``x`` with each of the ``K`` rows of ``kern`` (K, L) at the ``n``
    positions whose windows start at ``m * step - lead`` (zeros outside ``x``): the last axis,
    or with ``left`` the last but one (as a left matrix product, so nothing is transposed).

    Banded matrix products (GEMMs, any device), not single-channel convolutions, which CPUs run
    far slower; an axis longer than ``_DENSE_MAX`` is cut into overlapping tiles of ``_TILE`` pixels.

    Returns:
        (..., n, K) for the last axis; (..., n * K, W) with ``left`` (index ``m * K + k``).
    """
    k, ln = kern.shape
    length = x.shape[-2] if left else x.shape[-1]
    if length <= _DENSE_MAX:
        a = _band(kern, lead, step, n, length)
        return a.t() @ x if left else (x @ a).unflatten(-1, (n, k))
    if left:
        return _windows(x.transpose(-1, -2), kern, lead, step, n).flatten(-2).transpose(-1, -2)
    t = max(1, min(n, _TILE // step))  # outputs per tile
    span, ntiles = (t - 1) * step + ln, -(-n // t)
    x = F.pad(x, (lead, (ntiles - 1) * t * step + span - length - lead))  # negative pads crop
    tiles = x.unfold(-1, span, t * step)  # (..., ntiles, span), overlapping views
    out = tiles.reshape(-1, span) @ _band(kern, 0, step, t, span)
    return out.view(*tiles.shape[:-2], ntiles * t, k)[..., :n, :]


def presmooth(gray: torch.Tensor) -> torch.Tensor:
    """OpenCV's octave-0 base image of (B, H, W) 8-bit-range gray images: Gaussian of sigma
    ``sqrt(1.6^2 - 0.5^2)``, 13 taps, ``reflect-101`` border, in floating point."""
    sig = math.sqrt(_SIGMA**2 - _INIT_SIGMA**2)
    ks = int(np.rint(sig * 8 + 1)) | 1
    t = torch.arange(ks, dtype=torch.float64) - (ks - 1) / 2
    g = torch.exp(-t.square() / (2 * sig * sig))
    g = (g / g.sum()).to(gray).view(1, ks)
    p = ks // 2
    b, h, w = gray.shape
    # reflect-101 needs the image at least p + 1 pixels wide; narrower images repeat the border
    mode = "reflect" if min(h, w) > p else "replicate"
    x = F.pad(gray.unsqueeze(1), (p, p, p, p), mode=mode).squeeze(1)  # (B, H + 2p, W + 2p)
    x = _windows(x, g, 0, 1, w)[..., 0]                # along x: (B, H + 2p, W)
    return _windows(x, g, 0, 1, h, left=True)           # along y: (B, H, W)


def oriented_gradients(img: torch.Tensor) -> torch.Tensor:
    """Gradient magnitude soft-binned into 8 orientations (bin ``k`` centred at ``45 k`` degrees,
    linear between neighbours, circular), zero on the 1-pixel border where OpenCV takes no sample.

    Args:
        img: (B, H, W) smoothed images.

    Returns:
        (B, 8, H, W).
    """
    dx = F.pad(img[:, 1:-1, 2:] - img[:, 1:-1, :-2], (1, 1, 1, 1))
    dy = F.pad(img[:, :-2, 1:-1] - img[:, 2:, 1:-1], (1, 1, 1, 1))
    mag = torch.hypot(dx, dy).unsqueeze(1)
    t = (torch.atan2(dy, dx) * (_N / (2 * math.pi))).unsqueeze(1)  # angle in bins, [-4, 4]
    o0 = t.floor()
    f = t - o0
    o0 = o0.long() & (_N - 1)  # bins mod 8 (also for negative angles)
    out = torch.zeros(img.shape[0], _N, *img.shape[1:], dtype=img.dtype, device=img.device)
    out.scatter_(1, o0, mag * (1 - f))  # o0 and o0 + 1 differ: no addition needed
    return out.scatter_(1, (o0 + 1) & (_N - 1), mag * f)


def _conv_axis(x: torch.Tensor, kern: torch.Tensor, centres: np.ndarray, *,
               left: bool = False) -> torch.Tensor:
    """The 4 cell kernels along the last axis of ``x`` (or the last but one with ``left``, see
    :func:`_windows`), evaluated at the integer ``centres`` only."""
    r = (kern.shape[1] - 1) // 2
    d = np.diff(centres)
    if len(centres) == 1 or (d[0] > 0 and (d == d[0]).all()):
        return _windows(x, kern, r - int(centres[0]), int(d[0]) if len(d) else 1, len(centres), left=left)
    # e.g. odd sizes with an odd step: rounded centres are not evenly spaced; all, then pick
    n = x.shape[-2] if left else x.shape[-1]
    idx = torch.as_tensor(centres, dtype=torch.long, device=x.device)
    y = _windows(x, kern, r, 1, n, left=left)
    if left:
        return y.unflatten(-2, (n, _D))[..., idx, :, :].flatten(-3, -2)
    return y[..., idx, :]


def normalize_sift(h: torch.Tensor, *, quantize: bool = True) -> torch.Tensor:
    """OpenCV's descriptor normalisation of raw (..., 128) histograms: clip at 0.2 of the L2 norm,
    rescale to norm 512 and, with ``quantize``, round to integers in [0, 255] (OpenCV's output)."""
    nrm = h.norm(dim=-1, keepdim=True)
    h = torch.minimum(h, nrm * _MAG_THR)
    eps = torch.finfo(torch.float32).eps
    h = h * (_INT_FCTR / h.norm(dim=-1, keepdim=True).clamp(min=eps))
    return torch.round(h).clamp(0, 255) if quantize else h


def _size_grid(feat: torch.Tensor, size: int, xs: np.ndarray, ys: np.ndarray) -> torch.Tensor:
    """Raw (B, len(ys) * len(xs), 128) histograms of one patch size from (B, 8, H, W) maps."""
    b = feat.shape[0]
    kern = cell_kernels(size, dtype=feat.dtype, device=feat.device)
    x = _conv_axis(feat, kern, xs).flatten(-2)                       # (B, 8, H, nx * 4 cols)
    y = _conv_axis(x, kern, ys, left=True)                           # (B, 8, ny * 4 rows, nx * 4)
    y = y.reshape(b, _N, len(ys), _D, len(xs), _D)                   # (B, k, y, row, x, col)
    return y.permute(0, 2, 4, 3, 5, 1).reshape(b, len(ys) * len(xs), _D * _D * _N)


@torch.no_grad()
def dense_sift_conv(gray: torch.Tensor, sizes: Sequence[int], step: float, *, root_sift: bool = False,
                    quantize: bool = True) -> torch.Tensor:
    """Dense upright SIFT of a batch of same-size gray images, OpenCV's descriptor (module docstring).

    Args:
        gray: (B, H, W) or (B, 1, H, W) grey levels in [0, 255] (an 8-bit image as float), any
            device; its float dtype is the compute dtype (float64 for reference checks).
        sizes, step: the grid, exactly :func:`~ssavlad_torch.features.dense.grid_keypoints`'s.
        root_sift: RootSIFT (L1-normalise, then square root) instead of OpenCV's integer SIFT.
        quantize: round to integers in [0, 255] as OpenCV does (before RootSIFT).

    Returns:
        (B, N, 128) descriptors in ``grid_keypoints(H, W, sizes, step)`` order (sizes in order,
        row-major within a size); N = 0 when the image is smaller than every patch.
    """
    if gray.ndim == 4 and gray.shape[1] == 1:
        gray = gray[:, 0]
    if gray.ndim != 3:
        raise ValueError(f"gray: expected (B, H, W) or (B, 1, H, W), got {tuple(gray.shape)}")
    if not gray.is_floating_point():
        gray = gray.float()
    b, h, w = gray.shape
    kp = grid_keypoints(h, w, sizes, step)
    if len(kp) == 0 or b == 0:
        return gray.new_zeros(b, 0, _D * _D * _N)
    feat = oriented_gradients(presmooth(gray))
    out = []
    for s in sizes:  # a handful of patch sizes, not keypoints
        sel = kp[:, 2] == s
        if not sel.any():
            continue
        # OpenCV rounds the keypoint centre to a pixel (cvRound: half to even, as np.rint)
        xs = np.rint(np.unique(kp[sel, 0])).astype(np.int64)
        ys = np.rint(np.unique(kp[sel, 1])).astype(np.int64)
        out.append(_size_grid(feat, int(s), xs, ys))
    d = normalize_sift(torch.cat(out, 1), quantize=quantize)
    if root_sift:
        d = torch.sqrt(d / d.sum(-1, keepdim=True).clamp(min=1e-12))
    return d
