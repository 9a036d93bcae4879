"""Filter-gated retrieval (ssavlad_torch.retrieval_gate)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ssavlad_torch.ekf.gating import chi2_quantile
from ssavlad_torch.retrieval import KeyframeDatabase
from ssavlad_torch.retrieval_gate import gated_localize, mahalanobis_d2


def _db(seed: int = 0) -> tuple[KeyframeDatabase, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    d = torch.nn.functional.normalize(torch.randn(10, 16, generator=g, dtype=torch.float64), dim=1)
    poses = torch.stack([torch.arange(10.0), torch.zeros(10), torch.zeros(10)], 1).double()
    return KeyframeDatabase(d, poses), d


def test_d2_equals_a_per_pair_reference() -> None:
    rng = np.random.default_rng(0)
    db_xy, mu = rng.normal(size=(7, 2)), rng.normal(size=(4, 2))
    A = rng.normal(size=(4, 2, 2))
    cov = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(2)
    got = mahalanobis_d2(torch.from_numpy(db_xy), torch.from_numpy(mu), torch.from_numpy(cov), sigma0=0.3)
    ref = [[(db_xy[j] - mu[i]) @ np.linalg.inv(cov[i] + 0.09 * np.eye(2)) @ (db_xy[j] - mu[i])
            for j in range(7)] for i in range(4)]
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-10)
    with pytest.raises(ValueError, match="prior_cov"):
        mahalanobis_d2(torch.from_numpy(db_xy), torch.from_numpy(mu), torch.eye(2)[None])


def test_the_gate_removes_an_aliased_match_and_falls_back_when_empty() -> None:
    db, d = _db()
    q = torch.nn.functional.normalize(d[9] + 0.8 * d[2], dim=0)[None]   # looks most like 9, also like 2
    assert db.localize(q, k=1).index[0, 0] == 9
    cov = 0.25 * torch.eye(2, dtype=torch.float64)[None]
    fix, fb = gated_localize(db, q, torch.tensor([[2.2, 0.0]]), cov, k=3, sigma0=0.5)
    assert fix.index[0, 0] == 2 and not fb[0] and bool(fix.valid[0])
    d2 = mahalanobis_d2(db.poses[:, :2], torch.tensor([[2.2, 0.0]]), cov, 0.5)[0]
    inside = d2 <= chi2_quantile(0.99, 2)
    assert set(fix.index[0][fix.weights[0] > 0].tolist()) <= set(np.flatnonzero(inside.numpy()))
    far, fb2 = gated_localize(db, q, torch.tensor([[500.0, 0.0]]), cov, k=3)      # nothing inside: no gate
    ref = db.localize(q, k=3)
    assert fb2[0] and torch.equal(far.index, ref.index) and torch.allclose(far.xy, ref.xy)
    none, _ = gated_localize(db, torch.zeros(1, 16, dtype=torch.float64), torch.tensor([[2.0, 0.0]]), cov)
    assert not bool(none.valid[0])                                      # no features: an invalid fix


def test_batched_equals_per_query() -> None:
    db, d = _db(1)
    g = torch.Generator().manual_seed(2)
    q = torch.nn.functional.normalize(torch.randn(6, 16, generator=g, dtype=torch.float64), dim=1)
    mu = torch.rand(6, 2, generator=g, dtype=torch.float64) * torch.tensor([9.0, 0.5], dtype=torch.float64)
    cov = torch.eye(2, dtype=torch.float64).expand(6, 2, 2) * 2.0
    fix, fb = gated_localize(db, q, mu, cov, k=3)
    for i in range(6):
        one, fb1 = gated_localize(db, q[i:i + 1], mu[i:i + 1], cov[i:i + 1], k=3)
        assert torch.allclose(one.xy, fix.xy[i:i + 1]) and torch.equal(fb1, fb[i:i + 1])
