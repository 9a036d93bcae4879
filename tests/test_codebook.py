"""k-means against faiss, the Eq. 1 statistics against a loop, persistence and its failure modes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from ssavlad_torch.codebook import Codebook, CodebookFileError, kmeans_plusplus, lloyd, train_codebook
from ssavlad_torch.features import extract_folder

REPO = Path(__file__).resolve().parents[1]


def clustered(n: int = 20000, k: int = 24, d: int = 32, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    centers = torch.randn(k, d, generator=g) * 4
    sizes = torch.randint(0, k, (n,), generator=g)
    return centers[sizes] + torch.randn(n, d, generator=g) * torch.rand(k, 1, generator=g)[sizes] * 2


def test_torch_kmeans_matches_faiss_objective() -> None:
    faiss = pytest.importorskip("faiss")
    x = clustered()
    init = kmeans_plusplus(x, 24, generator=torch.Generator().manual_seed(3))
    ours = train_codebook(x, 24, init=init, n_iter=25, tol=0)
    km = faiss.Kmeans(32, 24, niter=25, seed=3, max_points_per_centroid=10**9)
    km.train(x.numpy(), init_centroids=init.numpy())
    d2, _ = km.index.search(x.numpy(), 1)
    faiss_obj = float(d2.astype(np.float64).sum())
    assert ours.stats["objective"] <= faiss_obj * 1.01
    # and our own seeding is as good as faiss's default (random) seeding
    own = train_codebook(x, 24, seed=5)
    assert own.stats["objective"] <= faiss_obj * 1.01
    # the faiss backend, no subsampling, gives faiss's result
    fb = train_codebook(x, 24, init=init, n_iter=25, backend="faiss")
    assert fb.stats["objective"] == pytest.approx(faiss_obj, rel=1e-4)


def test_faiss_subsampling_is_warned() -> None:
    pytest.importorskip("faiss")
    x = clustered(n=4000, k=8, d=8)
    with pytest.warns(UserWarning, match="trains on 800 of 4000 points"):
        cb = train_codebook(x, 8, backend="faiss", faiss_max_points_per_centroid=100, n_iter=5)
    assert cb.meta["train_points"] == 800 and cb.stats["n_descriptors"] == 4000


def test_deterministic_for_a_seed() -> None:
    x = clustered(n=5000)
    a = train_codebook(x, 24, seed=11)
    b = train_codebook(x, 24, seed=11)
    c = train_codebook(x, 24, seed=12)
    assert torch.equal(a.centers, b.centers) and torch.equal(a.radii, b.radii)
    assert not torch.equal(a.centers, c.centers)


def test_chunks_and_chunk_size_give_the_same_codebook() -> None:
    x = clustered(n=5000)
    a = train_codebook(x, 24, seed=1, chunk_elems=1 << 20)
    b = train_codebook([x[:1234], x[1234:4000].numpy(), x[4000:]], 24, seed=1, chunk_elems=24 * 300)
    torch.testing.assert_close(a.centers, b.centers, rtol=1e-5, atol=1e-5)


def test_tolerance_stop_and_empty_cluster_reseed() -> None:
    x = clustered(n=5000, k=8, d=8)
    init = x[:8].clone()
    init[0] = 1e3  # a center no point is near: empty after the first assignment
    c, info = lloyd(x, init, n_iter=100, tol=1e-6)
    assert info["n_reseeded"] >= 1 and info["converged"] and info["n_iter"] < 100
    cb = Codebook(c).fit_stats(x)
    assert cb.stats["empty_clusters"] == 0 and int(cb.counts.min()) > 0
    assert all(a >= b - 1e-9 for a, b in zip(info["objective"][1:], info["objective"][2:]))


def test_stats_equal_a_brute_force_loop() -> None:
    x = clustered(n=3000, k=10, d=16).double()
    centers = x[torch.randperm(3000, generator=torch.Generator().manual_seed(0))[:12]] + 0.1
    centers[11] = 1e4  # a center no point is nearest to: count 0, radius 0
    cb = Codebook(centers).fit_stats(x, quantiles=(0.25, 0.5, 0.9, 0.99))
    xs, cs = x.numpy(), centers.numpy()
    nearest, dists = [], []
    for row in xs:  # straight from the definitions
        d = [float(np.sqrt(((row - c) ** 2).sum())) for c in cs]
        j = int(np.argmin(d))
        nearest.append(j)
        dists.append(d[j])
    nearest, dists = np.array(nearest), np.array(dists)
    for i in range(12):
        di = dists[nearest == i]
        assert int(cb.counts[i]) == len(di)
        if len(di) == 0:
            assert float(cb.radii[i]) == 0 and torch.all(cb.radius_quantiles[:, i] == 0)
            continue
        assert float(cb.radii[i]) == pytest.approx(di.max(), rel=1e-12)
        for qi, q in enumerate((0.25, 0.5, 0.9, 0.99)):
            assert float(cb.radius_quantiles[qi, i]) == pytest.approx(np.quantile(di, q), rel=1e-12)
    assert cb.stats["objective"] == pytest.approx((dists**2).sum(), rel=1e-12)
    assert cb.stats["nn_dist_median"] == pytest.approx(np.median(dists), rel=1e-12)
    assert torch.equal(cb.radius(0.9), cb.radius_quantiles[2])
    with pytest.raises(ValueError, match="quantile 0.7 not stored"):
        cb.radius(0.7)


def test_save_load_round_trip_and_bad_files(tmp_path: Path) -> None:
    cb = train_codebook(clustered(n=3000, d=16), 24, seed=2, train_files_hash="abc")
    p = tmp_path / "cb.pt"
    cb.save(p)
    back = Codebook.load(p)
    for name in ("centers", "radii", "counts", "radius_quantiles", "quantile_levels"):
        assert torch.equal(getattr(cb, name), getattr(back, name)), name
    assert back.stats == cb.stats
    assert back.meta["train_files_hash"] == "abc" and back.meta["seed"] == 2 and back.meta["K"] == 24
    assert back.meta["package_version"]

    raw = p.read_bytes()
    (tmp_path / "trunc.pt").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(CodebookFileError, match="truncated or corrupt"):
        Codebook.load(tmp_path / "trunc.pt")
    # flip bytes inside the centers' storage: the checksum catches it
    start = raw.find(cb.centers.numpy().tobytes()[:64])
    assert start > 0
    bad = bytearray(raw)
    bad[start + 8 : start + 16] = bytes(8)
    (tmp_path / "flip.pt").write_bytes(bytes(bad))
    with pytest.raises(CodebookFileError, match="checksum|corrupt"):
        Codebook.load(tmp_path / "flip.pt")
    with pytest.raises(CodebookFileError, match="D=16, expected D=128"):
        Codebook.load(p, expected_dim=128)
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
    with pytest.raises(CodebookFileError, match="not an ssavlad_torch codebook"):
        Codebook.load(tmp_path / "other.pt")
    with pytest.raises(CodebookFileError, match="not found"):
        Codebook.load(tmp_path / "absent.pt")


class _Evil:
    def __reduce__(self):  # would run a shell command if unpickled
        return (subprocess.call, (["touch", "/tmp/ssavlad_pwned"],))


def test_load_never_runs_code_from_the_file(tmp_path: Path) -> None:
    p = tmp_path / "evil.pt"
    with open(p, "wb") as f:
        torch.save({"format": "ssavlad_torch.codebook", "x": _Evil()}, f)
    Path("/tmp/ssavlad_pwned").unlink(missing_ok=True)
    with pytest.raises(CodebookFileError):
        Codebook.load(p)
    assert not Path("/tmp/ssavlad_pwned").exists()


def test_bad_inputs_are_named() -> None:
    with pytest.raises(ValueError, match="at least 10 descriptors, got 5"):
        train_codebook(torch.randn(5, 4), 10)
    x = torch.randn(50, 4)
    x[3, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        train_codebook(x, 3)
    with pytest.raises(ValueError, match=r"descriptors: expected shape \(N, D=8\), got \(50, 4\)"):
        Codebook(torch.randn(3, 8)).fit_stats(torch.randn(50, 4))
    with pytest.raises(ValueError, match="backend"):
        train_codebook(torch.randn(50, 4), 3, backend="sklearn")  # type: ignore[arg-type]


def test_real_corridor_codebook_and_cli(corridor_dir: Path, tmp_path: Path) -> None:
    fs = extract_folder(corridor_dir / "ref", progress=False)
    x = fs.stack()
    assert len(fs) == 111 and x.shape[1] == 128
    cb = train_codebook(x, 16, seed=0, feature_type="sift", train_files_hash=fs.files_hash())
    assert int(cb.counts.sum()) == len(x) and cb.stats["empty_clusters"] == 0
    assert torch.all(cb.radii >= cb.radius(0.99)) and torch.all(cb.radius(0.99) >= cb.radius(0.5))
    faiss = pytest.importorskip("faiss")
    km = faiss.Kmeans(128, 16, niter=50, seed=0, max_points_per_centroid=10**9)
    km.train(x)
    faiss_obj = float(km.index.search(x, 1)[0].astype(np.float64).sum())
    assert cb.stats["objective"] <= faiss_obj * 1.01

    out = tmp_path / "cb.pt"
    res = subprocess.run(
        [sys.executable, str(REPO / "training" / "train_codebook.py"), str(corridor_dir / "ref"),
         "-k", "16", "-o", str(out), "--no-progress"],
        capture_output=True, text=True, check=True,
    )
    for key in ("images       111 read", "descriptors  ", "K=16", "objective", "re-seeded", "radius (Eq.1)"):
        assert key in res.stdout, (key, res.stdout)
    loaded = Codebook.load(out, expected_dim=128)
    assert (loaded.K == 16 and loaded.meta["n_images"] == 111
            and loaded.meta["train_files_hash"] == fs.files_hash())
