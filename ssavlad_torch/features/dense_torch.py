"""Dense multi-scale SIFT in batched torch (kornia's ``DenseSIFTDescriptor``), CPU or GPU.

The alternative to :mod:`~ssavlad_torch.features.dense` (OpenCV ``compute`` at grid keypoints),
kept for the measurement that chose between them (``eval/bench_features.py``, docs/benchmarks.md).
It is not OpenCV's descriptor: the cells are not weighted by a Gaussian window and the channel order
is kornia's. Its reference is kornia's per-patch ``SIFTDescriptor`` convention; what is matched to
OpenCV is the geometry: for an OpenCV keypoint size ``s`` a cell is ``1.5 s`` pixels wide (OpenCV's
``SIFT_DESCR_SCL_FCTR * s / 2``), the image is pre-smoothed as OpenCV's first pyramid level
(sigma 1.6 over an assumed blur of 0.5), the grid step is ``round(step * s)`` and the first centre
sits near ``s / 2`` from the border.

Needs the optional dependency ``kornia`` (imported when called).
"""

from __future__ import annotations

import math
from typing import Sequence

import torch

__all__ = ["dense_sift_torch"]

_PRE_SIGMA = math.sqrt(1.6**2 - 0.5**2)


@torch.no_grad()
def dense_sift_torch(gray: torch.Tensor, sizes: Sequence[int], step: float, *,
                     root_sift: bool = True) -> torch.Tensor:
    """Dense SIFT of a batch of same-size gray images.

    Args:
        gray: (B, 1, H, W) float in [0, 1] (or (B, H, W)), any device and float dtype.
        sizes: OpenCV-equivalent keypoint sizes in pixels (:func:`~.dense.grid_keypoints`).
        step: grid step as a fraction of each size.
        root_sift: RootSIFT (kornia's, L1 then sqrt) instead of L2-normalised SIFT.

    Returns:
        (B, N, 128) descriptors, the grids of every size concatenated (N is the same for every image).
    """
    import kornia

    if gray.ndim == 3:
        gray = gray.unsqueeze(1)
    if gray.ndim != 4 or gray.shape[1] != 1:
        raise ValueError(f"gray: expected (B, 1, H, W) or (B, H, W), got {tuple(gray.shape)}")
    k = 2 * math.ceil(3 * _PRE_SIGMA) + 1
    img = kornia.filters.gaussian_blur2d(gray, (k, k), (_PRE_SIGMA, _PRE_SIGMA), border_type="replicate")
    out = []
    for s in sizes:
        b = max(1, round(1.5 * s))
        e = 1 if b % 2 == 0 else 0
        pad = max(0, round(1.5 * b - e / 2 - s / 2))
        dsift = kornia.feature.DenseSIFTDescriptor(spatial_bin_size=b, stride=max(1, round(step * s)),
                                                   padding=pad, rootsift=root_sift).to(img)
        d = dsift(img)  # (B, 128, H', W')
        out.append(d.flatten(2).transpose(1, 2))
    return torch.cat(out, 1)
