"""RNN-VLAD's readings (issue 13): the hard-assignment reading (each descriptor to its r nearest
centers, weight 1 each) equals decay = 1 after the normalisation, against a plain loop; the sweep
runs each reading as its own variant."""

from __future__ import annotations

import numpy as np
import torch

from ssavlad_torch.encoders import rnn_vlad
from ssavlad_torch.evaluation.kind_world_vision import world_variants
from ssavlad_torch.evaluation.sweep_config import sweep_config_from_dict


def _hard_loop(x: np.ndarray, c: np.ndarray, r: int) -> np.ndarray:
    """The paper's words read literally: residuals to the r nearest centers, weight 1, then the
    signed square root and L2 (the encoders' default post-processing)."""
    K, D = c.shape
    V = np.zeros((K, D))
    for xn in x:
        d = ((c - xn) ** 2).sum(1)
        for k in np.argsort(d, kind="stable")[:r]:
            V[k] += xn - c[k]
    v = V.ravel()
    v = np.sign(v) * np.sqrt(np.abs(v))
    return v / np.linalg.norm(v)


def test_hard_assignment_reading_is_decay_one() -> None:
    rng = np.random.default_rng(0)
    x, c = rng.normal(size=(40, 6)), rng.normal(size=(5, 6))
    for r in (1, 2, 4):
        got = rnn_vlad(torch.from_numpy(x)[None], None, torch.from_numpy(c), r=r, decay=1.0).vlad[0]
        np.testing.assert_allclose(got.numpy(), _hard_loop(x, c, r), rtol=1e-10, atol=1e-12)
    # a decaying reading is a different vector
    dec = rnn_vlad(torch.from_numpy(x)[None], None, torch.from_numpy(c), r=2, decay=0.25).vlad[0]
    assert not np.allclose(dec.numpy(), _hard_loop(x, c, 2), atol=1e-3)


def test_each_reading_is_one_sweep_variant_named_in_its_rows() -> None:
    world = {"name": "w", "kind": "world", "config": "x.yaml"}
    cfg = sweep_config_from_dict({"name": "t", "datasets": [world], "encoder": {"rnn_readings": [
        {"r": 2, "decay": 1.0}, {"r": 3, "decay": 0.5}, {"r": 2, "decay": 1.0}]}})
    names = [v.name for v in world_variants(cfg)]
    # the section's own reading (r 3, decay 0.5) is the RNN-VLAD rows; duplicates are run once
    assert names == ["VLAD", "RNN-VLAD", "SSA-VLAD", "RNN-VLAD r=2 decay=1"]
