"""The map-only selection split (evaluation.map_split): indices, scoring, the tie rule."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ssavlad_torch.evaluation.map_split import map_split_recall, pick, split_indices


def test_split_indices_and_errors() -> None:
    m, q = split_indices(111, 4)
    assert m[0] == 0 and np.all(np.diff(m) == 4) and m[-1] == 108
    assert np.array_equal(q, m[:-1] + 2)                     # each pseudo-query between two map frames
    assert not set(m) & set(q)
    m2, q2 = split_indices(6, 2)
    assert m2.tolist() == [0, 2, 4] and q2.tolist() == [1, 3]
    with pytest.raises(ValueError, match="gap"):
        split_indices(10, 3)


def _sequence(n: int, rng: np.random.Generator, smooth: bool) -> list[np.ndarray]:
    """Per-frame descriptor sets: 40 scene points that drift slowly along the route (``smooth``: a
    frame looks like its neighbours) or are drawn afresh for every frame, plus noise."""
    if smooth:
        pts = np.cumsum(rng.normal(0, 0.15, (n, 40, 8)), 0) + rng.random((1, 40, 8)) * 4
    else:
        pts = rng.random((n, 40, 8)) * 4
    return [(p + rng.normal(0, 0.02, p.shape)).astype(np.float32) for p in pts]


def test_map_split_recall_sees_place_structure() -> None:
    rng = np.random.default_rng(0)
    variants = [("VLAD", None), ("SSA-VLAD", 0.25)]
    kw = {"k": 16, "seeds": [0], "encoder": {"intra": True}, "backend": "torch", "gap": 2}
    smooth = map_split_recall(_sequence(60, rng, True), variants, **kw)
    shuffled = map_split_recall(_sequence(60, rng, False), variants, **kw)
    assert set(smooth) == set(variants)
    assert all(smooth[v] > 0.7 for v in variants), smooth      # neighbours look alike
    assert all(shuffled[v] < 0.4 for v in variants), shuffled  # chance is 2 of 30


def test_pick_prefers_the_earlier_within_the_tie() -> None:
    assert pick({"a": 0.90, "b": 0.95}) == "b"
    assert pick({"a": 0.94, "b": 0.95}, tie=0.02) == "a"


def test_pick_near_prior_leaves_the_default_only_on_evidence() -> None:
    from ssavlad_torch.evaluation.map_split import pick_near_prior

    assert pick_near_prior({0.1: 0.90, 0.25: 0.897, 1.0: 0.5}) == 0.25      # a tie: the prior
    assert pick_near_prior({0.1: 0.93, 0.25: 0.897, 1.0: 0.5}) == 0.1       # clearly better
    assert pick_near_prior({0.1: 0.5, 0.5: 0.8, 1.0: 0.8}) == 0.5           # nearest the prior of the tie


def _runs(top: np.ndarray, z: np.ndarray, q: np.ndarray) -> list:
    return [(4, np.arange(0, 40, 4), q, [(top, z)])]


def test_map_split_rerank_fits_the_weight_on_pseudo_queries() -> None:
    from ssavlad_torch.evaluation.map_split import RERANK_WEIGHTS, map_split_rerank

    q = np.arange(2, 38, 4)                       # pseudo-queries; right answers: q - 2 and q + 2
    right, wrong = q - 2, (q + 10) % 40
    top = np.stack([wrong, right], 1)             # retrieval ranks a wrong frame first
    z = np.tile([2.0, 1.5], (len(q), 1))
    informative = lambda a, b: 40 if abs(a - b) == 2 else 0          # noqa: E731
    w, scores = map_split_rerank(_runs(top, z, q), 0, informative)
    assert scores[0.0] == 0.0 and scores[math.inf] == 1.0
    assert w == min(v for v in RERANK_WEIGHTS if scores[v] == 1.0) > 0    # the smallest that fixes them
    # inliers that favour wrong frames: re-ranking never helps, so the weight stays 0 (no re-ranking)
    top2 = np.stack([right, wrong], 1)
    w2, scores2 = map_split_rerank(_runs(top2, z, q), 0, lambda a, b: 40 if abs(a - b) != 2 else 0)
    assert w2 == 0.0 and scores2[0.0] == 1.0 and scores2[math.inf] == 0.0
