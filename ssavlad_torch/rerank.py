"""Re-ranking a retrieval shortlist by spatial verification: local features matched between the query
and each of its top-k keyframes, RANSAC inliers of a fundamental matrix counted (OpenCV USAC,
``cv2.findFundamentalMat`` with ``USAC_MAGSAC``), the shortlist re-sorted by inlier count.

RANSAC runs per (query, candidate) pair: it is OpenCV's compiled loop, one call per pair; the
features are extracted once per image (:func:`local_features`). Candidates with fewer than
``min_inliers`` inliers count as 0; ties keep the retrieval order (a stable sort), so a query no
candidate verifies keeps its shortlist unchanged.

>>> import numpy as np
>>> idx = np.array([[3, 1, 2]])
>>> order_by_inliers(idx, np.array([[0, 40, 0]])).tolist()     # the verified one moves to the top
[[1, 3, 2]]
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from .features import SIFTConfig, extract_sift

__all__ = ["RerankConfig", "LocalFeatures", "local_features", "inlier_count", "order_by_inliers", "rerank"]


@dataclass(frozen=True)
class RerankConfig:
    """Spatial verification settings.

    Attributes:
        k: shortlist length re-ranked.
        ratio: Lowe's ratio test on the two nearest neighbours.
        threshold: RANSAC inlier threshold in pixels (Sampson distance).
        confidence, max_iters: RANSAC confidence and iteration cap.
        min_inliers: fewer inliers than this count as no verification (0).
        upscale: image scale factor before DoG SIFT (small frames give few keypoints).
    """

    k: int = 10
    ratio: float = 0.8
    threshold: float = 1.0
    confidence: float = 0.999
    max_iters: int = 2000
    min_inliers: int = 12
    upscale: float = 2.0


@dataclass
class LocalFeatures:
    """Keypoint positions ``xy`` (N, 2) float32 (in the input image's pixels) and descriptors (N, 128)."""

    xy: np.ndarray
    des: np.ndarray


def local_features(image: str | os.PathLike | np.ndarray,
                   config: RerankConfig | None = None) -> LocalFeatures:
    """DoG RootSIFT keypoints and descriptors of one image, for :func:`inlier_count`."""
    config = config or RerankConfig()
    if isinstance(image, (str, os.PathLike)):
        from .features import read_image, to_gray_uint8

        image = to_gray_uint8(read_image(image), color_order="bgr")
    img = np.asarray(image)
    if config.upscale != 1.0:
        img = cv2.resize(img, None, fx=config.upscale, fy=config.upscale, interpolation=cv2.INTER_LINEAR)
    des, kp = extract_sift(img, SIFTConfig(root_sift=True), return_keypoints=True)
    return LocalFeatures(kp[:, :2] / config.upscale, des)


def inlier_count(a: LocalFeatures, b: LocalFeatures, config: RerankConfig | None = None) -> int:
    """RANSAC inliers of the fundamental matrix between two images' ratio-test matches (0 when
    fewer than 8 matches, fewer than ``min_inliers`` inliers, or a degenerate set OpenCV's USAC
    rejects with an error)."""
    config = config or RerankConfig()
    if len(a.des) < 8 or len(b.des) < 8:
        return 0
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(a.des, b.des, k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < config.ratio * m[1].distance]
    if len(good) < 8:
        return 0
    pa = np.float32([a.xy[m.queryIdx] for m in good])
    pb = np.float32([b.xy[m.trainIdx] for m in good])
    try:
        F, mask = cv2.findFundamentalMat(pa, pb, cv2.USAC_MAGSAC, config.threshold, config.confidence,
                                         config.max_iters)
    except cv2.error:  # USAC asserts on some degenerate match sets (seen with OpenCV 5.1): no model
        return 0
    n = 0 if F is None or mask is None else int(mask.sum())
    return n if n >= config.min_inliers else 0


def order_by_inliers(index: np.ndarray, inliers: np.ndarray) -> np.ndarray:
    """Re-sort each row of a shortlist ``index`` (Q, k) by ``inliers`` (Q, k), descending, stable."""
    order = np.argsort(-np.asarray(inliers), axis=1, kind="stable")
    return np.take_along_axis(np.asarray(index), order, axis=1)


def rerank(index: np.ndarray, queries: Sequence[LocalFeatures], database: Sequence[LocalFeatures],
           config: RerankConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Spatially verify the first ``config.k`` entries of each query's shortlist and re-sort them.

    Args:
        index: (Q, n) shortlist, best first (n >= 1; only the first ``k`` are verified).
        queries, database: local features of every query and every database image.

    Returns:
        the re-ranked index (Q, n) (entries after ``k`` unchanged) and the inlier counts (Q, min(k, n)).
    """
    config = config or RerankConfig()
    index = np.asarray(index)
    if index.ndim != 2 or len(index) != len(queries):
        raise ValueError(f"index: expected shape (Q={len(queries)}, n), got {index.shape}")
    k = min(config.k, index.shape[1])
    inl = np.array([[inlier_count(queries[i], database[int(j)], config) for j in index[i, :k]]
                    for i in range(len(index))], dtype=np.int64).reshape(len(index), k)
    out = index.copy()
    out[:, :k] = order_by_inliers(index[:, :k], inl)
    return out, inl
