"""SIFT extraction on any input, folders through a DataLoader, the cache, padding."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from ssavlad_torch.features import (
    FeatureCache,
    ImageReadError,
    SIFTConfig,
    extract_folder,
    extract_sift,
    list_images,
    pad_descriptors,
    read_image,
    to_gray_uint8,
)


@pytest.fixture(scope="module")
def textured() -> np.ndarray:
    """A 160x200 RGB image with plenty of SIFT keypoints (smoothed random blobs)."""
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.integers(0, 256, (160, 200, 3)).astype(np.uint8), (0, 0), 2.0)
    return cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX)


@pytest.fixture()
def image_dir(tmp_path: Path, corridor_dir: Path) -> Path:
    """20 real Corridor frames copied to a temp folder (so tests may add bad files)."""
    d = tmp_path / "imgs"
    d.mkdir()
    for p in sorted((corridor_dir / "ref").glob("*.jpg"))[:20]:
        shutil.copy(p, d / p.name)
    return d


def test_gray_conversion_of_every_layout(textured: np.ndarray) -> None:
    rgb = textured
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    assert np.array_equal(to_gray_uint8(rgb), gray)
    assert np.array_equal(to_gray_uint8(rgb[:, :, ::-1], color_order="bgr"), gray)
    rgba = np.dstack([rgb, np.full(rgb.shape[:2], 7, np.uint8)])
    assert np.array_equal(to_gray_uint8(rgba), gray)
    assert np.array_equal(to_gray_uint8(gray[:, :, None]), gray)
    assert np.array_equal(to_gray_uint8(gray.astype(np.uint16) * 257), gray)  # 16-bit, full range
    assert np.array_equal(to_gray_uint8(gray / 255.0), gray)  # float in [0, 1]
    assert np.array_equal(to_gray_uint8(gray > 127), (gray > 127).astype(np.uint8) * 255)
    with pytest.raises(ValueError, match=r"image: expected .*got \(4, 4, 2\)"):
        to_gray_uint8(np.zeros((4, 4, 2), np.uint8))
    with pytest.raises(ValueError, match="NaN"):
        to_gray_uint8(np.full((4, 4), np.nan))


def test_sift_same_for_path_array_and_16_bit(textured: np.ndarray, tmp_path: Path) -> None:
    des = extract_sift(textured)
    assert des.dtype == np.float32 and des.shape[1] == 128 and len(des) > 50
    p = tmp_path / "a.png"
    cv2.imwrite(str(p), textured[:, :, ::-1])  # OpenCV writes BGR
    assert np.array_equal(extract_sift(p), des)
    gray16 = cv2.cvtColor(textured, cv2.COLOR_RGB2GRAY).astype(np.uint16) * 257
    p16 = tmp_path / "a16.png"
    cv2.imwrite(str(p16), gray16)
    assert read_image(p16).dtype == np.uint16
    assert np.array_equal(extract_sift(p16), des)


def test_rootsift_cap_and_resize(textured: np.ndarray) -> None:
    des, kp = extract_sift(textured, return_keypoints=True)
    assert np.all(np.diff(kp[:, 3]) <= 0), "strongest keypoint first"
    capped = extract_sift(textured, SIFTConfig(max_keypoints=10))
    assert np.array_equal(capped, des[:10])
    root = extract_sift(textured, SIFTConfig(root_sift=True))
    ref = np.sqrt(des / des.sum(1, keepdims=True))
    np.testing.assert_allclose(root, ref, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(np.linalg.norm(root, axis=1), 1.0, rtol=1e-5)
    _, kp_half = extract_sift(textured, SIFTConfig(resize=100), return_keypoints=True)
    assert kp_half[:, 0].max() < 100 and kp_half[:, 1].max() < 80  # 200x160 -> 100x80
    _, kp_wh = extract_sift(textured, SIFTConfig(resize=(50, 300)), return_keypoints=True)
    assert kp_wh[:, 0].max() < 50 and kp_wh[:, 1].max() < 300
    with pytest.raises(ValueError, match="resize"):
        SIFTConfig(resize=(10,))


@pytest.mark.parametrize("img", [np.zeros((120, 160), np.uint8), np.full((1, 1), 200, np.uint8),
                                 np.zeros((3, 3, 4), np.uint8)], ids=["blank", "1x1", "tiny-rgba"])
def test_no_keypoints_gives_empty_array_and_pads(img: np.ndarray) -> None:
    des = extract_sift(img)
    assert des.shape == (0, 128) and des.dtype == np.float32
    x, mask = pad_descriptors([des, np.ones((3, 128), np.float32)])
    assert x.shape == (2, 3, 128) and mask.tolist() == [[False] * 3, [True] * 3]
    x, mask = pad_descriptors([des, des])
    assert x.shape == (2, 0, 128) and mask.shape == (2, 0)


def test_folder_extraction_workers_match_in_process(image_dir: Path) -> None:
    a = extract_folder(image_dir, num_workers=0, progress=False)
    b = extract_folder(image_dir, num_workers=2, progress=False)
    assert a.paths == b.paths == [str(p) for p in list_images(image_dir)]
    assert all(np.array_equal(u, v) for u, v in zip(a.descriptors, b.descriptors))
    assert len(a) == 20 and a.counts.sum() == len(a.stack())


def test_unreadable_files_raise_naming_them_or_are_skipped(image_dir: Path) -> None:
    (image_dir / "zz_broken.jpg").write_bytes(b"this is not a jpeg")
    (image_dir / "zz_empty.png").write_bytes(b"")
    with pytest.raises(ImageReadError, match="zz_broken.jpg.*not a decodable image"):
        extract_folder(image_dir, num_workers=2, progress=False)
    fs = extract_folder(image_dir, num_workers=2, on_error="skip", progress=False)
    assert len(fs) == 20
    assert [Path(p).name for p, _ in fs.skipped] == ["zz_broken.jpg", "zz_empty.png"]
    assert fs.skipped[1][1] == "empty file"
    with pytest.raises(ImageReadError, match="missing.png"):
        extract_sift(image_dir / "missing.png")
    with pytest.raises(FileNotFoundError, match="image folder not found"):
        list_images(image_dir / "nope")


def test_cache_hits_misses_and_recovers(image_dir: Path, tmp_path: Path) -> None:
    cache = FeatureCache(tmp_path / "cache")
    first = extract_folder(image_dir, cache=cache, num_workers=2, progress=False)
    assert first.n_cached == 0
    again = extract_folder(image_dir, cache=cache, num_workers=2, progress=False)
    assert again.n_cached == 20
    assert all(np.array_equal(u, v) for u, v in zip(first.descriptors, again.descriptors))
    # other parameters: a miss
    assert extract_folder(image_dir, SIFTConfig(max_keypoints=5), cache=cache, progress=False).n_cached == 0
    # a touched image: a miss for that image only
    p = Path(first.paths[3])
    st = p.stat()
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    # a corrupt cache entry: re-extracted, not crashed
    bad = cache._file(cache.key(first.paths[5], first.config))
    bad.write_bytes(b"garbage")
    third = extract_folder(image_dir, cache=cache, progress=False)
    assert third.n_cached == 18
    assert np.array_equal(third.descriptors[5], first.descriptors[5])
    assert not list((tmp_path / "cache").rglob("*.tmp")), "no temporary files left behind"


def test_pad_descriptors_places_rows_and_checks_dims() -> None:
    sets = [np.arange(6, dtype=np.float32).reshape(2, 3), np.zeros((0, 3), np.float32),
            np.full((4, 3), 9.0, np.float32)]
    x, mask = pad_descriptors(sets, dtype=torch.float64)
    assert x.shape == (3, 4, 3) and x.dtype == torch.float64
    assert mask.sum(1).tolist() == [2, 0, 4]
    assert torch.equal(x[0, :2], torch.arange(6.0, dtype=torch.float64).reshape(2, 3))
    assert torch.all(x[0, 2:] == 0) and torch.all(x[1] == 0) and torch.all(x[2] == 9)
    with pytest.raises(ValueError, match="dimensions differ"):
        pad_descriptors([np.zeros((1, 3)), np.zeros((1, 4))])


# ---------------------------------------------------------------- dense multi-scale SIFT


def test_dense_sift_equals_per_keypoint_opencv_reference(corridor_dir: Path) -> None:
    """Every dense descriptor equals ``cv2.SIFT.compute`` of that one grid keypoint alone, and the
    grid is where the docs say (centres s/2 from the border, step round(step * s))."""
    from ssavlad_torch.features.dense import grid_keypoints

    img = read_image(sorted((corridor_dir / "ref").glob("*.jpg"))[7])
    gray = to_gray_uint8(img, color_order="bgr")
    cfg = SIFTConfig(detector="dense", dense_sizes=(8, 12, 16), dense_step=0.5)
    des, kp = extract_sift(img, cfg, color_order="bgr", return_keypoints=True)
    h, w = gray.shape
    n = sum(len(np.arange(s / 2, w - s / 2 + 1e-9, s // 2))
            * len(np.arange(s / 2, h - s / 2 + 1e-9, s // 2)) for s in (8, 12, 16))
    assert des.shape == (n, 128) and np.array_equal(kp[:, :3], grid_keypoints(h, w, (8, 12, 16), 0.5))
    sift = cv2.SIFT_create()
    rng = np.random.default_rng(0)
    for j in [0, n - 1, *rng.choice(n, 40, replace=False)]:
        _, ref = sift.compute(gray, [cv2.KeyPoint(float(kp[j, 0]), float(kp[j, 1]), float(kp[j, 2]), 0.0)])
        np.testing.assert_array_equal(des[j], ref[0])
    root = extract_sift(img, dataclasses_replace(cfg, root_sift=True), color_order="bgr")
    np.testing.assert_allclose(root, np.sqrt(des / des.sum(1, keepdims=True)), rtol=1e-6, atol=1e-7)
    capped = extract_sift(img, dataclasses_replace(cfg, max_keypoints=100), color_order="bgr")
    assert capped.shape == (100, 128)
    assert np.array_equal(capped[0], des[0]) and np.array_equal(capped[-1], des[-1])


def test_dense_sift_small_image_config_errors_and_cache_key() -> None:
    cfg = SIFTConfig(detector="dense", dense_sizes=[8, 16])
    assert cfg.dense_sizes == (8, 16) and cfg.feature_type == "dense-sift"
    assert extract_sift(np.zeros((6, 6), np.uint8), cfg).shape == (0, 128)   # smaller than a patch
    flat = extract_sift(np.zeros((32, 32), np.uint8), cfg)                    # no texture: still described
    assert flat.shape[0] > 0 and np.isfinite(flat).all()
    with pytest.raises(ValueError, match="detector"):
        SIFTConfig(detector="grid")
    with pytest.raises(ValueError, match=r"dense_sizes: expected positive ints"):
        SIFTConfig(detector="dense", dense_sizes=(8, 0))
    with pytest.raises(ValueError, match=r"dense_step"):
        SIFTConfig(dense_step=0)
    # DoG keys are unchanged by the dense fields; the dense keys carry the grid
    assert "detector" not in SIFTConfig().as_dict()
    assert cfg.as_dict()["dense_sizes"] == [8, 16] and "contrast_threshold" not in cfg.as_dict()
    assert cfg.as_dict() != SIFTConfig(detector="dense", dense_step=0.25).as_dict()


def dataclasses_replace(cfg: SIFTConfig, **kw) -> SIFTConfig:
    import dataclasses

    return dataclasses.replace(cfg, **kw)
