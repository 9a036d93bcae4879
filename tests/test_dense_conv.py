"""The batched dense SIFT (features/dense_conv.py) against a per-keypoint loop written from
OpenCV's algorithm (exact in float64) and against ``cv2.SIFT.compute`` on real Corridor images."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from ssavlad_torch.features import (
    SIFTConfig,
    dense_conv,
    extract_folder,
    extract_sift,
    read_image,
    to_gray_uint8,
)
from ssavlad_torch.features.dense import dense_sift, grid_keypoints
from ssavlad_torch.features.dense_conv import dense_sift_conv, presmooth


def _smooth_cv(gray: np.ndarray) -> np.ndarray:
    """OpenCV's octave-0 base image, by OpenCV (float64: no rounding in the reference)."""
    sig = math.sqrt(1.6**2 - 0.5**2)
    return cv2.GaussianBlur(gray.astype(np.float64), (0, 0), sig, sigmaY=sig,
                            borderType=cv2.BORDER_REFLECT_101)


def _loop_descriptor(img: np.ndarray, x: float, y: float, size: float) -> np.ndarray:
    """One upright keypoint's raw histogram, sample by sample as calcSIFTDescriptor describes it:
    window offsets (i, j) around the rounded centre, rotated bin coordinates, Gaussian weight,
    trilinear spreading into the (4, 4, 8) histogram; then OpenCV's normalisation (not rounded)."""
    h, w = img.shape
    cx, cy = int(np.rint(x)), int(np.rint(y))
    hw = 3.0 * size / 2
    radius = int(np.rint(hw * math.sqrt(2) * 5 * 0.5))
    hist = np.zeros((6, 6, 10))  # OpenCV's padded histogram: one extra cell each side, two extra bins
    for i in range(-radius, radius + 1):
        for j in range(-radius, radius + 1):
            r, c = cy + i, cx + j
            rbin, cbin = i / hw + 1.5, j / hw + 1.5
            if not (-1 < rbin < 4 and -1 < cbin < 4 and 0 < r < h - 1 and 0 < c < w - 1):
                continue
            dx, dy = img[r, c + 1] - img[r, c - 1], img[r - 1, c] - img[r + 1, c]
            mag = math.hypot(dx, dy) * math.exp(-((i / hw) ** 2 + (j / hw) ** 2) / 8)
            obin = (math.degrees(math.atan2(dy, dx)) % 360) / 45
            r0, c0, o0 = math.floor(rbin), math.floor(cbin), math.floor(obin)
            fr, fc, fo = rbin - r0, cbin - c0, obin - o0
            for dr, wr in ((0, 1 - fr), (1, fr)):
                for dc, wc in ((0, 1 - fc), (1, fc)):
                    for do, wo in ((0, 1 - fo), (1, fo)):
                        hist[r0 + 1 + dr, c0 + 1 + dc, o0 + do] += mag * wr * wc * wo
    hist[:, :, 0] += hist[:, :, 8]  # the orientation histograms are circular
    hist[:, :, 1] += hist[:, :, 9]
    d = hist[1:5, 1:5, :8].reshape(128)
    d = np.minimum(d, 0.2 * np.linalg.norm(d))
    return d * (512 / max(np.linalg.norm(d), np.finfo(np.float32).eps))


def _loop_reference(gray: np.ndarray, sizes, step) -> np.ndarray:
    img = _smooth_cv(gray)
    return np.stack([_loop_descriptor(img, x, y, s) for x, y, s in grid_keypoints(*gray.shape, sizes, step)])


@pytest.mark.parametrize("sizes, step, shape", [
    ((8, 12), 0.5, (30, 37)),      # even sizes: evenly spaced centres, strided windows
    ((7, 9), 0.43, (26, 31)),      # odd sizes, odd steps: rounded centres unevenly spaced (gather path)
])
def test_equals_per_keypoint_loop_float64(sizes, step, shape) -> None:
    rng = np.random.default_rng(1)
    gray = cv2.GaussianBlur((rng.random(shape) * 255).astype(np.uint8), (3, 3), 0.8)
    ref = _loop_reference(gray, sizes, step)
    got = dense_sift_conv(torch.from_numpy(gray).double()[None], sizes, step, quantize=False)[0].numpy()
    assert got.shape == ref.shape and len(ref) > 20
    np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-6)


def test_tiled_path_batched_dtypes_and_device(device: torch.device, monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(2)
    grays = (rng.random((3, 40, 70)) * 255).astype(np.uint8)
    x = torch.from_numpy(grays).double()
    full = dense_sift_conv(x, (8, 12), 0.5, quantize=False)
    monkeypatch.setattr(dense_conv, "_DENSE_MAX", 16)  # every axis through the overlapping tiles
    monkeypatch.setattr(dense_conv, "_TILE", 12)
    tiled = dense_sift_conv(x, (8, 12), 0.5, quantize=False)
    torch.testing.assert_close(tiled, full, rtol=1e-9, atol=1e-9)
    monkeypatch.undo()
    # batched equals one image at a time; float32 on the device equals float64 on the CPU
    one = torch.cat([dense_sift_conv(x[i : i + 1], (8, 12), 0.5, quantize=False) for i in range(3)])
    torch.testing.assert_close(one, full, rtol=1e-9, atol=1e-9)
    f32 = dense_sift_conv(x.float().to(device), (8, 12), 0.5, quantize=False)
    assert f32.dtype == torch.float32 and f32.device.type == device.type
    torch.testing.assert_close(f32.cpu().double(), full, rtol=0, atol=2e-3)
    root = dense_sift_conv(x.float().to(device), (8,), 0.5, root_sift=True).cpu()
    torch.testing.assert_close(root.square().sum(-1), torch.ones(root.shape[:2]), rtol=0, atol=1e-5)
    # smaller than every patch: no descriptor; a flat image: zero descriptors, like OpenCV's
    assert dense_sift_conv(torch.zeros(2, 6, 6), (8,), 0.5).shape == (2, 0, 128)
    assert dense_sift_conv(torch.zeros(1, 20, 20), (8,), 0.5).abs().sum() == 0


def test_presmooth_equals_opencv_gaussian_blur() -> None:
    gray = (np.random.default_rng(3).random((21, 34)) * 255).astype(np.uint8)
    got = presmooth(torch.from_numpy(gray).double()[None])[0].numpy()
    np.testing.assert_allclose(got, _smooth_cv(gray), rtol=0, atol=1e-9)


def test_matches_opencv_compute_on_corridor(corridor_dir: Path) -> None:
    """On real frames: the descriptors OpenCV's ``compute`` gives at the same grid keypoints, but
    for about 0.1% of the entries, off by 1 of 255 (OpenCV's fastAtan2 polynomial, exp32f and float32
    sums put a few values on the other side of a rounding step). Measured on these 4 frames: 0.09%
    of entries differ, never by more than 1; the worst per-descriptor cosine is 0.99999."""
    paths = sorted((corridor_dir / "query").glob("*.jpg"))[::37][:4]
    grays = [to_gray_uint8(read_image(p), color_order="bgr") for p in paths]
    ref = np.stack([dense_sift(g, (8, 12, 16), 0.5)[0] for g in grays])
    got = dense_sift_conv(torch.from_numpy(np.stack(grays)).float(), (8, 12, 16), 0.5).numpy()
    assert got.shape == ref.shape
    diff = np.abs(got - ref)
    cos = (got * ref).sum(-1) / np.maximum(np.linalg.norm(got, axis=-1) * np.linalg.norm(ref, axis=-1), 1e-12)
    assert diff.max() <= 2 and (diff > 0).mean() < 0.005 and diff.mean() < 0.005
    assert cos.min() > 0.9995


def test_sift_config_torch_backend_extract_and_folder(corridor_dir: Path, tmp_path: Path) -> None:
    """``dense_backend="torch"``: per image and through extract_folder (batched, cached), the same
    RootSIFT as the batched function; cache keys differ from OpenCV's, OpenCV's keys unchanged."""
    cfg = SIFTConfig(detector="dense", dense_backend="torch", root_sift=True)
    cv = SIFTConfig(detector="dense", root_sift=True)
    assert "dense_backend" not in cv.as_dict() and cfg.as_dict()["dense_backend"] == "torch"
    with pytest.raises(ValueError, match="dense_backend"):
        SIFTConfig(detector="dense", dense_backend="kornia")
    paths = sorted((corridor_dir / "ref").glob("*.jpg"))[:5]
    grays = np.stack([to_gray_uint8(read_image(p), color_order="bgr") for p in paths])
    want = dense_sift_conv(torch.from_numpy(grays).float(), cfg.dense_sizes, cfg.dense_step, root_sift=True)
    one = extract_sift(paths[1], cfg)
    np.testing.assert_allclose(one, want[1].numpy(), rtol=0, atol=1e-6)
    fs = extract_folder(paths, cfg, num_workers=2, cache=tmp_path, progress=False)  # described in workers
    assert fs.n_cached == 0 and len(fs) == 5
    for d, w in zip(fs.descriptors, want):
        np.testing.assert_allclose(d, w.numpy(), rtol=0, atol=1e-6)
    again = extract_folder(paths, cfg, num_workers=0, cache=tmp_path, progress=False)
    assert again.n_cached == 5
    assert all(np.array_equal(a, b) for a, b in zip(again.descriptors, fs.descriptors))
    capped = extract_sift(paths[1], SIFTConfig(detector="dense", dense_backend="torch", max_keypoints=50))
    assert capped.shape == (50, 128)
