"""Re-ranking a retrieval shortlist by spatial verification: local features matched between the query
and each of its top-k keyframes, RANSAC inliers of a geometric model counted (OpenCV USAC: a
fundamental matrix, ``cv2.findFundamentalMat`` with ``USAC_MAGSAC``; or a homography,
``cv2.findHomography``; or a 4-dof similarity, ``cv2.estimateAffinePartial2D``), and the shortlist
re-sorted.

Two ways to re-sort (``RerankConfig.weight``):

- ``None``: by inlier count alone (:func:`order_by_inliers`);
- a float ``w``: by the fused score ``z + w log(1 + inliers)`` (:func:`fuse_order`), ``z`` the
  retrieval similarity normalised by its query's own mean and std over the map (as in
  :mod:`~ssavlad_torch.sequence`): a candidate overtakes a better-retrieved one only with clearly more
  inliers. ``w`` is fitted on map-only pseudo-queries (:func:`~ssavlad_torch.evaluation.map_split.
  map_split_rerank`), never on test queries.

RANSAC runs per (query, candidate) pair: it is OpenCV's compiled loop, one call per pair; the
features are extracted once per image (:func:`local_features`). Candidates with fewer than
``min_inliers`` inliers count as 0; ties keep the retrieval order (a stable sort), so a query no
candidate verifies keeps its shortlist unchanged.

>>> import numpy as np
>>> idx = np.array([[3, 1, 2]])
>>> order_by_inliers(idx, np.array([[0, 40, 0]])).tolist()     # the verified one moves to the top
[[1, 3, 2]]
>>> z = np.array([[3.0, 2.0, 1.9]])                             # normalised retrieval similarities
>>> fuse_order(idx, z, np.array([[0, 12, 0]]), 0.1).tolist()   # 12 inliers: not enough to overtake
[[3, 1, 2]]
>>> fuse_order(idx, z, np.array([[0, 40, 0]]), 0.5).tolist()
[[1, 3, 2]]
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Literal, Sequence

import cv2
import numpy as np

from .features import SIFTConfig, extract_sift

__all__ = ["RerankConfig", "LocalFeatures", "local_features", "inlier_count", "order_by_inliers",
           "fuse_order", "rerank"]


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
        model: the geometric model whose inliers count: ``"fundamental"`` (7 dof, a point-to-line
            test), ``"homography"`` (8 dof, point-to-point) or ``"similarity"`` (4 dof).
        mutual: keep only mutual nearest neighbours (on top of the ratio test).
        weight: ``None`` re-sorts by inliers alone; a float fuses them with the retrieval score
            (module docstring).
    """

    k: int = 10
    ratio: float = 0.8
    threshold: float = 1.0
    confidence: float = 0.999
    max_iters: int = 2000
    min_inliers: int = 12
    upscale: float = 2.0
    model: Literal["fundamental", "homography", "similarity"] = "fundamental"
    mutual: bool = False
    weight: float | None = None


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


def _matches(a: LocalFeatures, b: LocalFeatures, config: RerankConfig) -> tuple[np.ndarray, np.ndarray]:
    """Matched point pairs (M, 2), (M, 2): ratio test, and mutual nearest neighbours if asked."""
    bf = cv2.BFMatcher(cv2.NORM_L2)
    knn = bf.knnMatch(a.des, b.des, k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < config.ratio * m[1].distance]
    if config.mutual and good:
        back = {m.queryIdx: m.trainIdx for m in bf.match(b.des, a.des)}
        good = [m for m in good if back.get(m.trainIdx) == m.queryIdx]
    return (np.float32([a.xy[m.queryIdx] for m in good]).reshape(-1, 2),
            np.float32([b.xy[m.trainIdx] for m in good]).reshape(-1, 2))


def inlier_count(a: LocalFeatures, b: LocalFeatures, config: RerankConfig | None = None) -> int:
    """RANSAC inliers of ``config.model`` between two images' matches (0 when fewer than 8 matches,
    fewer than ``min_inliers`` inliers, or a degenerate set OpenCV's USAC rejects with an error)."""
    config = config or RerankConfig()
    if len(a.des) < 8 or len(b.des) < 8:
        return 0
    pa, pb = _matches(a, b, config)
    if len(pa) < 8:
        return 0
    try:
        if config.model == "fundamental":
            M, mask = cv2.findFundamentalMat(pa, pb, cv2.USAC_MAGSAC, config.threshold, config.confidence,
                                             config.max_iters)
        elif config.model == "homography":
            M, mask = cv2.findHomography(pa, pb, cv2.USAC_MAGSAC, config.threshold, maxIters=config.max_iters,
                                         confidence=config.confidence)
        elif config.model == "similarity":
            M, mask = cv2.estimateAffinePartial2D(pa, pb, method=cv2.RANSAC,
                                                  ransacReprojThreshold=config.threshold,
                                                  maxIters=config.max_iters, confidence=config.confidence)
        else:
            raise ValueError(f"model: expected 'fundamental', 'homography' or 'similarity', "
                             f"got {config.model!r}")
    except cv2.error:  # USAC asserts on some degenerate match sets (seen with OpenCV 5.1): no model
        return 0
    n = 0 if M is None or mask is None else int(mask.sum())
    return n if n >= config.min_inliers else 0


def order_by_inliers(index: np.ndarray, inliers: np.ndarray) -> np.ndarray:
    """Re-sort each row of a shortlist ``index`` (Q, k) by ``inliers`` (Q, k), descending, stable."""
    order = np.argsort(-np.asarray(inliers), axis=1, kind="stable")
    return np.take_along_axis(np.asarray(index), order, axis=1)


def fuse_order(index: np.ndarray, z: np.ndarray, inliers: np.ndarray, weight: float) -> np.ndarray:
    """Re-sort each row of a shortlist ``index`` (Q, k) by ``z + weight * log(1 + inliers)``,
    descending, stable; ``z`` (Q, k) the candidates' normalised retrieval similarities."""
    score = np.asarray(z, dtype=np.float64) + weight * np.log1p(np.asarray(inliers, dtype=np.float64))
    order = np.argsort(-score, axis=1, kind="stable")
    return np.take_along_axis(np.asarray(index), order, axis=1)


def rerank(index: np.ndarray, queries: Sequence[LocalFeatures], database: Sequence[LocalFeatures],
           config: RerankConfig | None = None, z: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Spatially verify the first ``config.k`` entries of each query's shortlist and re-sort them.

    Args:
        index: (Q, n) shortlist, best first (n >= 1; only the first ``k`` are verified).
        queries, database: local features of every query and every database image.
        z: (Q, n) normalised retrieval similarities of the shortlist, needed when ``config.weight``
            is set (:func:`fuse_order`).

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
    if config.weight is None:
        out[:, :k] = order_by_inliers(index[:, :k], inl)
    elif z is None or np.shape(z) != index.shape:
        raise ValueError(f"z: weight={config.weight} fuses scores and needs z of shape {index.shape}, "
                         f"got {None if z is None else np.shape(z)}")
    else:
        out[:, :k] = fuse_order(index[:, :k], np.asarray(z)[:, :k], inl, config.weight)
    return out, inl
