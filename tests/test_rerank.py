"""Spatial verification re-ranking (ssavlad_torch.rerank)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from ssavlad_torch.rerank import RerankConfig, inlier_count, local_features, order_by_inliers, rerank


def _texture(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.integers(0, 256, (120, 160)).astype(np.uint8), (0, 0), 1.5)
    return cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX)


def test_rerank_recovers_a_match_planted_at_rank_5() -> None:
    db_imgs = [_texture(s) for s in range(8)]
    # the query: database image 6 seen from a slightly different viewpoint (a homography)
    H = np.array([[1.05, 0.03, -4.0], [-0.02, 1.04, 3.0], [1e-4, 0.0, 1.0]])
    query = cv2.warpPerspective(db_imgs[6], H, (160, 120), borderMode=cv2.BORDER_REFLECT)
    cfg = RerankConfig(k=6)
    db = [local_features(im, cfg) for im in db_imgs]
    q = local_features(query, cfg)
    assert inlier_count(q, db[6], cfg) >= 20 and inlier_count(q, db[2], cfg) == 0
    shortlist = np.array([[0, 1, 2, 3, 6, 4, 5, 7]])          # the right one at rank 5
    out, inl = rerank(shortlist, [q], db, cfg)
    assert out[0, 0] == 6 and inl.shape == (1, 6)
    assert out[0, 1:5].tolist() == [0, 1, 2, 3] and out[0, 6:].tolist() == [5, 7]   # the rest keep order
    with pytest.raises(ValueError, match=r"index: expected shape \(Q=1, n\)"):
        rerank(shortlist[0], [q], db, cfg)


def test_no_features_means_no_verification() -> None:
    flat = local_features(np.zeros((120, 160), np.uint8))
    assert len(flat.des) == 0 and inlier_count(flat, local_features(_texture(0))) == 0
    assert order_by_inliers(np.array([[4, 5, 6]]), np.zeros((1, 3))).tolist() == [[4, 5, 6]]


@pytest.mark.parametrize("model,threshold", [("homography", 3.0), ("similarity", 3.0)])
@pytest.mark.parametrize("mutual", [False, True])
def test_other_models_verify_the_right_image(model: str, threshold: float, mutual: bool) -> None:
    db_imgs = [_texture(s) for s in range(3)]
    A = np.array([[1.02, 0.0, -3.0], [0.0, 1.02, 2.0], [0.0, 0.0, 1.0]])   # a small zoom and shift
    query = cv2.warpPerspective(db_imgs[1], A, (160, 120), borderMode=cv2.BORDER_REFLECT)
    cfg = RerankConfig(k=3, model=model, threshold=threshold, mutual=mutual)
    db = [local_features(im, cfg) for im in db_imgs]
    q = local_features(query, cfg)
    counts = [inlier_count(q, d, cfg) for d in db]
    assert counts[1] >= 20 and counts[0] == counts[2] == 0, counts
    z = np.array([[2.0, 1.0, 0.5]])
    out, _ = rerank(np.array([[0, 1, 2]]), [q], db, RerankConfig(k=3, model=model, weight=0.5), z=z)
    assert out[0].tolist() == [1, 0, 2]
    with pytest.raises(ValueError, match="z: weight=0.5 fuses scores and needs z of shape"):
        rerank(np.array([[0, 1, 2]]), [q], db, RerankConfig(k=3, weight=0.5))
    with pytest.raises(ValueError, match="model: expected"):
        inlier_count(q, db[1], RerankConfig(model="affine"))  # type: ignore[arg-type]
