"""Dense multi-scale SIFT: descriptors on a regular grid at several patch sizes (no detector).

Sparse DoG keypoints give 100-300 descriptors on a 160x120 frame and miss textureless-looking but
still informative regions; a dense grid describes every part of the image at every scale
(Lazebnik 2006; Torii et al. 2015, "denseVLAD"). Here OpenCV's SIFT describes upright keypoints
placed on the grid (``cv2.SIFT.compute``); :mod:`~ssavlad_torch.features.dense_conv` computes the
same descriptor batched over images in torch (``SIFTConfig(dense_backend="torch")``), compared in
``eval/bench_features.py`` and docs/benchmarks.md.

For each patch size ``s`` the grid step is ``max(1, round(dense_step * s))`` pixels and the first
centre sits ``s / 2`` from the border, so every patch centre lies inside the image. Keypoints are
upright (angle 0) and on octave 0, so a keypoint's descriptor does not depend on the other keypoints
of the image (tested against a per-keypoint ``compute``).

>>> import numpy as np
>>> grid_keypoints(120, 160, (8, 16), 0.5).shape      # (N, 3) rows of (x, y, size)
(1397, 3)
>>> grid_keypoints(4, 4, (8,), 0.5).shape             # an image smaller than a patch: no keypoint
(0, 3)
"""

from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

__all__ = ["grid_keypoints", "keep_evenly", "dense_sift"]

_DENSE_SIFT: list = []


def grid_keypoints(height: int, width: int, sizes: Sequence[int], step: float) -> np.ndarray:
    """Grid keypoints of a ``height`` x ``width`` image, one grid per patch size.

    Args:
        height, width: image size in pixels.
        sizes: patch sizes ``s`` in pixels (OpenCV keypoint ``size``), e.g. ``(8, 12, 16)``.
        step: grid step as a fraction of each size (0.5: patches overlap by half).

    Returns:
        (N, 3) float32 rows ``(x, y, size)``, sizes in the given order, row-major within a size.
    """
    out = []
    for s in sizes:
        st = max(1, round(step * s))
        xs = np.arange(s / 2, width - s / 2 + 1e-9, st, dtype=np.float64)
        ys = np.arange(s / 2, height - s / 2 + 1e-9, st, dtype=np.float64)
        gx, gy = np.meshgrid(xs, ys)
        out.append(np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, float(s))], 1))
    return np.concatenate(out).astype(np.float32) if out else np.zeros((0, 3), np.float32)


def keep_evenly(n: int, max_keypoints: int) -> np.ndarray:
    """Indices of at most ``max_keypoints`` of ``n`` grid points, evenly spaced over the list
    (deterministic); all of them when ``max_keypoints`` is 0 or not below ``n``."""
    if max_keypoints and n > max_keypoints:
        return np.linspace(0, n - 1, max_keypoints).round().astype(np.int64)
    return np.arange(n, dtype=np.int64)


def _describer() -> cv2.SIFT:
    """One OpenCV SIFT used only to describe (no detection), created once per process."""
    if not _DENSE_SIFT:
        _DENSE_SIFT.append(cv2.SIFT_create())
    return _DENSE_SIFT[0]


def dense_sift(gray: np.ndarray, sizes: Sequence[int], step: float,
               max_keypoints: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Dense SIFT of one 8-bit gray image.

    Args:
        gray: (H, W) uint8.
        sizes, step: the grid (:func:`grid_keypoints`).
        max_keypoints: keep at most this many, evenly spaced over the grid list (deterministic);
            ``0`` keeps all.

    Returns:
        descriptors (N, 128) float32 (plain SIFT; RootSIFT is applied by the caller) and the
        keypoints (N, 4) float32 rows (x, y, size, 0). ``(0, 128)`` when the image is smaller than
        every patch.
    """
    kp = grid_keypoints(gray.shape[0], gray.shape[1], sizes, step)
    kp = kp[keep_evenly(len(kp), max_keypoints)]
    if len(kp) == 0:
        return np.zeros((0, 128), np.float32), np.zeros((0, 4), np.float32)
    kps = [cv2.KeyPoint(float(x), float(y), float(s), 0.0) for x, y, s in kp]
    kps_out, des = _describer().compute(gray, kps)
    if des is None or len(kps_out) != len(kps):
        raise RuntimeError(f"dense SIFT: OpenCV kept {0 if des is None else len(kps_out)} of {len(kps)} "
                           f"grid keypoints on a {gray.shape} image")
    return np.ascontiguousarray(des, np.float32), np.concatenate([kp, np.zeros((len(kp), 1), np.float32)], 1)
