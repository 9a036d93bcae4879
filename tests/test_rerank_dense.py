"""Dense spatial re-ranking (ssavlad_torch.rerank_dense) against a plain per-pair loop."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from corridor_subset import small_corridor

from ssavlad_torch.features.dense_conv import dense_sift_conv
from ssavlad_torch.rerank_dense import DenseGridConfig, dense_rerank, grid_layout, image_grids, pair_scores

SIZES, STEP = (8, 12, 16), 0.5


def _loop_score(a: np.ndarray, b: np.ndarray, layout, radius_px: float) -> float:
    """The module docstring's score, one query cell and one window cell at a time (float64)."""
    total, cells = 0.0, 0
    for g in layout:
        A = a[g.start:g.start + g.ny * g.nx].reshape(g.ny, g.nx, -1)
        B = b[g.start:g.start + g.ny * g.nx].reshape(g.ny, g.nx, -1)
        r = int(round(radius_px / g.step))
        for y in range(g.ny):
            for x in range(g.nx):
                best = -np.inf
                for yy in range(max(0, y - r), min(g.ny, y + r + 1)):
                    for xx in range(max(0, x - r), min(g.nx, x + r + 1)):
                        best = max(best, float(A[y, x] @ B[yy, xx]))
                total += best
                cells += 1
    return total / cells


def _random_descriptors(n_img: int, layout, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    n = sum(g.ny * g.nx for g in layout)
    d = rng.random((n_img, n, 16))
    return list(np.sqrt(d / d.sum(-1, keepdims=True)))   # RootSIFT-like: unit L2 norms


def test_score_equals_a_plain_loop_and_batched_equals_per_query() -> None:
    layout = grid_layout(30, 40, SIZES, STEP)            # a small image: 3 grids of a few cells
    qd, dd = _random_descriptors(3, layout, 0), _random_descriptors(5, layout, 1)
    q = image_grids(qd, layout, dtype=torch.float64)
    db = image_grids(dd, layout, dtype=torch.float64)
    index = np.array([[4, 0, 2], [1, 3, 0], [2, 2, 4]])
    for radius in (0.0, 6.0, 16.0):
        cfg = DenseGridConfig(k=3, radius_px=radius)
        _, sc = dense_rerank(index, q, db, layout, cfg)
        ref = np.array([[_loop_score(qd[i], dd[j], layout, radius) for j in row]
                        for i, row in enumerate(index)])
        np.testing.assert_allclose(sc, ref, rtol=1e-12, atol=1e-12)
        # per query (one query's grids at a time), and chunked down to one pair per block
        per = np.concatenate([dense_rerank(index[i:i + 1], [t[i:i + 1] for t in q], db, layout, cfg)[1]
                              for i in range(len(index))])
        np.testing.assert_allclose(per, sc, rtol=1e-12)
        tiny = pair_scores(q, db, np.repeat(np.arange(3), 3), index.ravel(), layout,
                           DenseGridConfig(radius_px=radius, max_elements=1)).numpy().reshape(3, 3)
        np.testing.assert_allclose(tiny, sc, rtol=1e-12)
    # a larger window can only raise the score, and float32 agrees with float64
    s0 = pair_scores(q, db, [0], [4], layout, DenseGridConfig(radius_px=0.0))
    s1 = pair_scores(q, db, [0], [4], layout, DenseGridConfig(radius_px=8.0))
    assert s1.item() >= s0.item()
    q32 = image_grids(qd, layout)
    db32 = image_grids(dd, layout)
    assert q32[0].dtype == torch.float32
    np.testing.assert_allclose(pair_scores(q32, db32, [0], [4], layout).numpy(),
                               pair_scores(q, db, [0], [4], layout).numpy(), rtol=1e-5)


def test_device_agrees_with_cpu_float64(device: torch.device) -> None:
    layout = grid_layout(40, 56, SIZES, STEP)
    qd, dd = _random_descriptors(2, layout, 2), _random_descriptors(4, layout, 3)
    f64 = torch.float64
    ref = pair_scores(image_grids(qd, layout, dtype=f64), image_grids(dd, layout, dtype=f64), [0, 1, 1],
                      [3, 0, 2], layout)
    got = pair_scores(image_grids(qd, layout, device=device), image_grids(dd, layout, device=device),
                      [0, 1, 1], [3, 0, 2], layout)
    assert got.device.type == device.type and got.dtype == torch.float32
    np.testing.assert_allclose(got.cpu().double().numpy(), ref.numpy(), rtol=1e-5)


def _texture(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.integers(0, 256, (120, 160)).astype(np.uint8), (0, 0), 1.5)
    return cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX)


def test_dense_rerank_recovers_a_match_planted_at_rank_5() -> None:
    db_imgs = [_texture(s) for s in range(8)]
    # the query: database image 6 from a nearby viewpoint (shifted 6 px right, 3 px down, a small zoom)
    A = np.array([[1.03, 0.0, 6.0], [0.0, 1.03, 3.0]])
    query = cv2.warpAffine(db_imgs[6], A, (160, 120), borderMode=cv2.BORDER_REFLECT)
    grays = torch.from_numpy(np.stack([*db_imgs, query])).float()
    des = dense_sift_conv(grays, SIZES, STEP, root_sift=True).numpy()
    layout = grid_layout(120, 160, SIZES, STEP)
    db, q = image_grids(list(des[:8]), layout), image_grids([des[8]], layout)
    cfg = DenseGridConfig(k=6)
    shortlist = np.array([[0, 1, 2, 3, 6, 4, 5, 7]])          # the right one at rank 5
    out, sc = dense_rerank(shortlist, q, db, layout, cfg)
    assert out[0, 0] == 6 and sc.shape == (1, 6)
    assert out[0, 6:].tolist() == [5, 7]                      # entries after k keep their place
    # without the shift window the displaced view scores lower against its own source
    s0 = pair_scores(q, db, [0], [6], layout, DenseGridConfig(radius_px=0.0)).item()
    assert sc[0, 4] > s0
    with pytest.raises(ValueError, match=r"index: expected shape \(Q=1, n\)"):
        dense_rerank(shortlist[0], q, db, layout, cfg)


def test_bad_grids_are_named() -> None:
    layout = grid_layout(120, 160, SIZES, STEP)
    n = sum(g.ny * g.nx for g in layout)
    assert n == len(dense_sift_conv(torch.zeros(1, 120, 160), SIZES, STEP)[0])
    with pytest.raises(ValueError, match=r"image 1: 100 descriptors, expected the full dense grid of 1872"):
        image_grids([np.zeros((n, 128), np.float32), np.zeros((100, 128), np.float32)], layout)
    with pytest.raises(ValueError, match="radius_px"):
        DenseGridConfig(radius_px=-1.0)



def test_sweep_reranks_by_the_dense_score_of_query_against_map(corridor_dir, tmp_path, monkeypatch,
                                                               capsys) -> None:
    """``retrieval.rerank_model: dense-grid`` on real frames: with the whole map (8 frames) as the
    shortlist, the re-ranked top-1 is the map frame of the best dense score whatever the codebook; a
    ground truth made of exactly those frames gives recall@1_rerank 1. No RANSAC feature is computed."""
    import yaml

    import ssavlad_torch.evaluation.kind_corridor as kc
    from ssavlad_torch.cli import main as cli_main
    from ssavlad_torch.evaluation.results import read_rows
    from ssavlad_torch.features import SIFTConfig, extract_folder

    n, sift = 8, {"detector": "dense", "root_sift": True, "dense_backend": "torch"}
    grab = lambda sub: extract_folder(sorted((corridor_dir / sub).iterdir())[:n],  # noqa: E731
                                      SIFTConfig(**sift), num_workers=0, progress=False).descriptors
    layout = grid_layout(120, 160, SIZES, STEP)
    q, db = image_grids(grab("query"), layout), image_grids(grab("ref"), layout)
    sc = pair_scores(q, db, np.repeat(np.arange(n), n), np.tile(np.arange(n), n), layout).reshape(n, n)
    best = sc.argmax(1).tolist()
    small_corridor(corridor_dir, tmp_path / "c", n, lambda i: [best[i]])
    monkeypatch.setattr(kc, "local_features", lambda *a, **k: pytest.fail("RANSAC features computed"))

    def run(retrieval: dict, extra: dict | None = None) -> int:
        ds = {"name": "corridor", "kind": "corridor", "path": str(tmp_path / "c")}
        cfg = {"name": "c", "datasets": [ds],
               "ks": [4], "methods": ["VLAD"], "seeds": [0], "cache_dir": str(tmp_path / "cache"),
               "sift": sift, "retrieval": retrieval, **(extra or {})}
        (tmp_path / "c.yaml").write_text(yaml.safe_dump(cfg))
        return cli_main(["eval", "--config", str(tmp_path / "c.yaml"), "--out", str(tmp_path / "run"),
                         "--no-progress", "--force"])

    assert run({"rerank_k": n, "rerank_model": "dense-grid"}) == 0
    m = {r.metric: r.value for r in read_rows(tmp_path / "run" / "results.csv")}
    assert m["recall@1_rerank"] == 1.0 and m["recall@1"] < 1.0, m
    capsys.readouterr()
    # user errors: one line naming the key
    assert run({"rerank_k": 3, "rerank_model": "dense-grid", "rerank_fusion": "map-split"}) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "rerank_fusion" in err[0], err
    assert run({"rerank_k": 3, "rerank_model": "dense-grid"}, {"sift": {"detector": "dog"}}) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sift.detector: dense" in err[0], err
    # a query frame of another size: one line naming that file, not a traceback
    odd = sorted((tmp_path / "c" / "query").iterdir())[2]
    img = cv2.imread(str(odd))
    odd.unlink()
    cv2.imwrite(str(odd), cv2.resize(img, (200, 150)))
    assert run({"rerank_k": 3, "rerank_model": "dense-grid"}) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and odd.name in err[0] and "one image size" in err[0], err
