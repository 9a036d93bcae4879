"""Keyframe retrieval, the vision fix and its covariance, recall@k; Corridor against raw pixels."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from ssavlad_torch.codebook import train_codebook
from ssavlad_torch.datasets import load_corridor
from ssavlad_torch.encoders import VLAD
from ssavlad_torch.features import extract_folder
from ssavlad_torch.retrieval import KeyframeDatabase, correct_by_distance, correct_by_frames, recall_at_k


def unit(x: torch.Tensor) -> torch.Tensor:
    return x / x.norm(dim=1, keepdim=True)


@pytest.fixture(scope="module")
def db() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    d = unit(torch.randn(50, 16, generator=g, dtype=torch.float64))
    poses = torch.cat([torch.rand(50, 2, generator=g, dtype=torch.float64) * 10,
                       torch.zeros(50, 1, dtype=torch.float64)], 1)
    q = unit(d[[3, 17, 40]] + 0.3 * torch.randn(3, 16, generator=g, dtype=torch.float64))
    return d, poses, q


def test_exact_and_faiss_search_match_brute_force(db) -> None:
    d, poses, q = db
    ref = np.argsort(-(q @ d.T).numpy(), axis=1, kind="stable")[:, :5]
    s, i = KeyframeDatabase(d, poses, chunk=2).search(q, 5)
    assert np.array_equal(i.numpy(), ref)
    torch.testing.assert_close(s, torch.gather(q @ d.T, 1, i))
    sf, i_f = KeyframeDatabase(d.float(), poses, backend="faiss").search(q.float(), 5)
    assert np.array_equal(i_f.numpy(), ref)
    torch.testing.assert_close(sf, s.float(), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="k: expected 1 <= k <= M=50"):
        KeyframeDatabase(d).search(q, 51)
    with pytest.raises(ValueError, match=r"queries: expected shape \(Q, F=16\)"):
        KeyframeDatabase(d).search(q[:, :8], 1)


def test_localize_weighted_mean_and_mixture_covariance(db) -> None:
    d, poses, q = db
    tau, s0 = 0.1, 0.4
    fix = KeyframeDatabase(d, poses).localize(q, k=4, temperature=tau, sigma0=s0)
    for n in range(3):  # the derivation, term by term
        s = fix.similarity[n].numpy()
        w = np.exp((s - s[0]) / tau)
        w /= w.sum()
        p = poses[fix.index[n], :2].numpy()
        mean = (w[:, None] * p).sum(0)
        cov = sum(wj * np.outer(pj - mean, pj - mean) for wj, pj in zip(w, p)) + s0**2 * np.eye(2)
        np.testing.assert_allclose(fix.xy[n].numpy(), mean, rtol=1e-12)
        np.testing.assert_allclose(fix.cov[n].numpy(), cov, rtol=1e-12, atol=1e-14)
    top1 = KeyframeDatabase(d, poses).localize(q, k=4, temperature=1e-9, sigma0=s0)
    torch.testing.assert_close(top1.xy, poses[top1.index[:, 0], :2])
    torch.testing.assert_close(top1.cov, (s0**2 * torch.eye(2, dtype=torch.float64)).expand(3, 2, 2))
    zero = KeyframeDatabase(d, poses).localize(torch.cat([q, torch.zeros(1, 16, dtype=torch.float64)]))
    assert zero.valid.tolist() == [True, True, True, False]


def test_correctness_and_recall_by_hand() -> None:
    index = torch.tensor([[0, 1], [2, 0], [1, 2]])
    db_xy = torch.tensor([[0.0, 0.0], [1.0, 0.0], [5.0, 0.0]])
    q_xy = torch.tensor([[0.2, 0.0], [0.9, 0.0], [4.0, 0.0]])
    c = correct_by_distance(index, db_xy, q_xy, threshold=0.5)
    assert c.tolist() == [[True, False], [False, False], [False, False]]
    assert recall_at_k(c, (1, 2)) == {1: 1 / 3, 2: 1 / 3}
    c2 = correct_by_distance(index, db_xy, q_xy, threshold=2.0)
    assert recall_at_k(c2, (1, 2)) == {1: 1 / 3, 2: 1.0}
    f = correct_by_frames(torch.tensor([[5, 9], [3, 4], [0, 1]]), [[6], [3], []], tolerance=1)
    assert f.tolist() == [[True, False], [True, True], [False, False]]
    with pytest.raises(ValueError, match="ks: 3 is outside"):
        recall_at_k(f, (3,))


def sad_baseline(ref_paths: list[str], query_paths: list[str]) -> np.ndarray:
    """Raw-pixel place recognition: patch-normalised 32x24 thumbnails, sum of absolute differences."""
    def thumbs(paths):
        t = np.stack([cv2.resize(cv2.imread(p, cv2.IMREAD_GRAYSCALE), (32, 24), interpolation=cv2.INTER_AREA)
                      for p in paths]).astype(np.float64)
        t = t.reshape(len(paths), -1)
        return (t - t.mean(1, keepdims=True)) / (t.std(1, keepdims=True) + 1e-9)

    r, q = thumbs(ref_paths), thumbs(query_paths)
    sad = np.abs(q[:, None, :] - r[None, :, :]).sum(-1)
    return np.argsort(sad, axis=1, kind="stable")[:, :5]


def test_corridor_vlad_beats_raw_pixels(corridor_dir: Path) -> None:
    ds = load_corridor(corridor_dir)
    ref = next(r.frames for r in ds.robots if r.frames.traversal[0] == "db")
    qry = next(r.frames for r in ds.robots if r.frames.traversal[0] == "query")
    fr, fq = extract_folder(ref.image, progress=False), extract_folder(qry.image, progress=False)
    # The vocabulary is unsupervised: trained on both traversals' descriptors, no labels.
    cb = train_codebook(np.concatenate([fr.stack(), fq.stack()]), 64, seed=0)
    enc = VLAD(cb)
    _, idx = KeyframeDatabase(enc(*fr.padded())).search(enc(*fq.padded()), 5)
    r_vlad = recall_at_k(correct_by_frames(idx, ds.correspondences), (1, 5))
    r_sad = recall_at_k(correct_by_frames(torch.from_numpy(sad_baseline(ref.image, qry.image)),
                                          ds.correspondences), (1, 5))
    assert 0.2 < r_sad[1] < 0.45  # the raw-pixel baseline is a real, weak baseline (0.315 reported)
    assert r_vlad[1] > r_sad[1] and r_vlad[5] > r_sad[5], (r_vlad, r_sad)
