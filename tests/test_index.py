"""The IVF index for large maps: exhaustive when every cell is scanned, close to exact search with a
few, and usable as a KeyframeDatabase backend (a missing neighbour never matches)."""

from __future__ import annotations

import pytest
import torch

from ssavlad_torch.index import IVFIndex, default_nlist
from ssavlad_torch.retrieval import KeyframeDatabase


def _walks(m: int, dim: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(16, 1, dim, generator=g) + 0.2 * torch.randn(16, m // 16, dim, generator=g).cumsum(1)
    return torch.nn.functional.normalize(x.reshape(-1, dim), dim=1)


def test_ivf_scanning_every_cell_equals_exact_search_and_few_cells_come_close() -> None:
    db = _walks(4000, 32)
    noise = 0.02 * torch.randn(len(db[::37]), 32, generator=torch.Generator().manual_seed(1))
    q = torch.nn.functional.normalize(db[::37] + noise, dim=1)
    se, ie = KeyframeDatabase(db).search(q, 5)
    ivf = IVFIndex(db, nlist=40, nprobe=40)
    s, i = ivf.search(q, 5)
    assert torch.equal(i, ie)
    torch.testing.assert_close(s, se, rtol=1e-5, atol=1e-5)
    ivf.nprobe = 4
    assert float((ivf.search(q, 1)[1][:, 0] == ie[:, 0]).double().mean()) >= 0.9
    with pytest.raises(ValueError, match="nprobe"):
        ivf.nprobe = 41
    assert default_nlist(4000) == 102 and IVFIndex(db[:100], nprobe=50).nprobe == IVFIndex(db[:100]).nlist


def test_ivf_database_localizes_and_a_missing_neighbour_gets_no_weight() -> None:
    db = _walks(400, 16)
    poses = torch.arange(400 * 3, dtype=torch.float64).reshape(400, 3)
    kdb = KeyframeDatabase(db, poses, backend="ivf", nlist=8, nprobe=1)
    fix = kdb.localize(db[:3], k=5)
    ref = KeyframeDatabase(db, poses).localize(db[:3], k=5)  # float32 similarities: faiss vs torch rounding
    torch.testing.assert_close(fix.xy, ref.xy, rtol=1e-5, atol=1e-4)
    sim, idx = kdb.search(db[:1], 150)  # one cell of ~50 points cannot hold 150 neighbours
    assert bool(torch.isinf(sim).any()) and int(idx.min()) >= 0
    w = torch.softmax(sim.double() - sim[:, :1].double(), 1)
    assert float(w[torch.isinf(sim)].abs().max()) == 0.0
