"""k-means and the codebook over 1, 2 and 3 gloo processes equal one process from the same
initialisation: uneven shards (one rank empty with 3), an empty cluster re-seeded, world size 1."""

from __future__ import annotations

import pytest
import torch
from distributed_jobs import inputs, kmeans_data, launch

from ssavlad_torch.codebook import train_codebook
from ssavlad_torch.kmeans import lloyd
from ssavlad_torch.kmeans_seeding import kmeans_parallel


@pytest.fixture(scope="module")
def runs(corridor_dir) -> dict[int, list[dict]]:
    return launch(*inputs(str(corridor_dir)))


@pytest.mark.parametrize("world", [1, 2, 3])
def test_distributed_lloyd_equals_one_process_with_an_empty_cluster(runs, world) -> None:
    x, init = kmeans_data()
    ref, info = lloyd(x, init, n_iter=20, tol=0)
    assert info["n_reseeded"] >= 1  # the far center starts empty: the re-seed path runs
    for out in runs[world]:  # every rank holds the same centers
        torch.testing.assert_close(out["lloyd"], ref, rtol=0, atol=1e-12)
        assert out["lloyd_info"]["n_reseeded"] == info["n_reseeded"]
        assert out["lloyd_info"]["objective"] == pytest.approx(info["objective"], rel=1e-12)


@pytest.mark.parametrize("world", [1, 2, 3])
def test_distributed_kmeans_parallel_seeding_equals_one_process(runs, world) -> None:
    x, _ = kmeans_data()
    for key, pool in (("seed_all", None), ("seed_pool", 80)):
        ref = kmeans_parallel(x, 6, seed=4, max_points=pool)
        assert len({tuple(r) for r in ref.tolist()}) == 6  # distinct data points
        for out in runs[world]:
            torch.testing.assert_close(out[key], ref, rtol=0, atol=0)


@pytest.mark.parametrize("world", [2, 3])
def test_distributed_codebook_equals_train_codebook(runs, world) -> None:
    x, _ = kmeans_data()
    ref = train_codebook(x.float(), 6, seed=5, init="k-means||", init_max_points=90)
    for out in runs[world]:
        cb = out["codebook"]
        torch.testing.assert_close(cb["centers"], ref.centers, rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(cb["radii"], ref.radii, rtol=1e-6, atol=1e-6)  # Eq. 1: exact max
        assert cb["counts"].tolist() == ref.counts.tolist()
        # histogram quantiles: within one bin (r_i / 4096) of the exact ones
        assert bool(((cb["quantiles"] - ref.radius_quantiles).abs() <= ref.radii / 4096 + 1e-5).all())
        assert cb["stats"]["objective"] == pytest.approx(ref.stats["objective"], rel=1e-6)
        assert cb["stats"]["nn_dist_median"] == pytest.approx(ref.stats["nn_dist_median"],
                                                           abs=float(ref.radii.max()) / 4096)
