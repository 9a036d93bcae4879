"""Precomputed matches (VPR-Bench layout or a plain matrix) as a vision source."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from ssavlad_torch.datasets import DatasetFormatError, load_corridor
from ssavlad_torch.datasets.precomputed import load_similarity, vpr_bench_path
from ssavlad_torch.retrieval import correct_by_frames, recall_at_k


def _vpr_bench_file(root: Path, sim: np.ndarray) -> Path:
    """A file in VPR-Bench's layout: the 6-item object array, pickled."""
    p = vpr_bench_path(root, "mini", "mine")
    p.parent.mkdir(parents=True)
    q = np.arange(sim.shape[0])
    items = [q, sim.argmax(1), sim.max(1), sim, 0.1, 0.2]
    arr = np.empty(6, dtype=object)
    for i, it in enumerate(items):
        arr[i] = it
    np.save(p, arr, allow_pickle=True)
    return p


def test_small_matrix_round_trip_and_recall(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    sim = rng.random((5, 7))
    sim[np.arange(5), [1, 2, 3, 4, 5]] += 1.0       # query i matches map frame i + 1
    p = _vpr_bench_file(tmp_path, sim)
    assert p.name == "precomputed_data_corrected.npy" and p.parent.name == "mine"
    got = load_similarity(p, shape=(5, 7))
    np.testing.assert_array_equal(got, sim)
    idx = torch.from_numpy(got).topk(1, dim=1).indices
    assert recall_at_k(correct_by_frames(idx, [[i + 1] for i in range(5)]), (1,))[1] == 1.0
    np.save(tmp_path / "plain.npy", sim.astype(np.float32))
    assert load_similarity(tmp_path / "plain.npy").shape == (5, 7)


def test_bad_files_name_the_problem(tmp_path: Path) -> None:
    p = _vpr_bench_file(tmp_path, np.ones((5, 7)))
    with pytest.raises(DatasetFormatError, match=r"has shape \(5, 7\), expected \(7, 5\)"):
        load_similarity(p, shape=(7, 5))
    np.save(tmp_path / "v.npy", np.ones(4))
    with pytest.raises(DatasetFormatError, match=r"v\.npy: expected a \(queries, map\) matrix, got shape"):
        load_similarity(tmp_path / "v.npy")
    nan = np.ones((2, 2))
    nan[0, 1] = np.nan
    np.save(tmp_path / "nan.npy", nan)
    with pytest.raises(DatasetFormatError, match="NaN"):
        load_similarity(tmp_path / "nan.npy")
    (tmp_path / "junk.npy").write_bytes(b"junk")
    with pytest.raises(DatasetFormatError, match=r"junk\.npy: cannot read"):
        load_similarity(tmp_path / "junk.npy")
    with pytest.raises(FileNotFoundError, match="none.npy"):
        load_similarity(tmp_path / "none.npy")


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_a_pickle_with_code_is_refused(tmp_path: Path) -> None:
    arr = np.empty(4, dtype=object)
    arr[:] = [np.zeros(2), np.zeros(2), np.zeros(2), _Evil()]
    p = tmp_path / "evil.npy"
    np.save(p, arr, allow_pickle=True)
    assert b"system" in p.read_bytes()
    with pytest.raises(DatasetFormatError, match=r"not allowed \(numpy arrays only\)"):
        load_similarity(p)
    assert pickle  # the module the unpickler restricts


def test_vpr_bench_netvlad_on_corridor_gives_its_published_recall(corridor_dir: Path) -> None:
    sim = load_similarity(corridor_dir / "precomputed" / "NetVLAD" / "precomputed_data_corrected.npy",
                          shape=(111, 111))
    idx = torch.from_numpy(sim).topk(1, dim=1).indices
    r1 = recall_at_k(correct_by_frames(idx, load_corridor(corridor_dir).correspondences), (1,))[1]
    assert round(r1, 3) == 0.676   # VPR-Bench's published NetVLAD recall@1 on Corridor
