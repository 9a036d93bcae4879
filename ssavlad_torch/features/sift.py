"""SIFT descriptors of one image, from any image a user has (paper section 2.1's local features).

OpenCV's SIFT (``cv2.SIFT_create``) does the detection and description; this module makes it total:

- any input: a path or an array; 8-bit, 16-bit, bool or float; gray, RGB, RGBA (:func:`to_gray_uint8`);
- an image without keypoints gives an empty ``(0, 128)`` array (OpenCV returns ``None`` there);
- an unreadable file raises :class:`ImageReadError` naming the file (:func:`read_image`);
- optional RootSIFT, a keypoint cap (strongest first) and resizing (:class:`SIFTConfig`).

>>> import numpy as np
>>> board = np.kron(np.indices((8, 8)).sum(0) % 2, np.ones((16, 16))).astype(np.uint8) * 255
>>> des = extract_sift(board)                 # (N, 128) float32, strongest keypoint first
>>> des.shape[1], des.dtype, extract_sift(np.zeros((64, 64), np.uint8)).shape
(128, dtype('float32'), (0, 128))
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from typing import Any, Literal

import cv2
import numpy as np
import torch

from .._checks import check_choice
from .dense import dense_sift, grid_keypoints, keep_evenly
from .dense_conv import dense_sift_conv

__all__ = ["SIFT_DIM", "ImageReadError", "SIFTConfig", "read_image", "to_gray_uint8", "extract_sift"]

SIFT_DIM = 128
# Bump when the extraction code changes in a way that changes descriptors: it invalidates caches.
_EXTRACTOR_VERSION = 1


class ImageReadError(ValueError):
    """An image file that cannot be read or decoded. ``str()`` names the file."""

    def __init__(self, path: str | os.PathLike, reason: str) -> None:
        super().__init__(f"cannot read image {os.fspath(path)!r}: {reason}")
        self.path = os.fspath(path)
        self.reason = reason


@dataclass(frozen=True)
class SIFTConfig:
    """Extraction parameters. Every field is part of the feature-cache key.

    Attributes:
        max_keypoints: keep at most this many keypoints per image, strongest (largest DoG
            response) first; ``0`` keeps all.
        root_sift: RootSIFT (Arandjelovic & Zisserman 2012): L1-normalise, then element-wise
            square root, so Euclidean distance compares Hellinger kernels.
        resize: ``None`` keeps the image size; an ``int`` resizes so the longer side has that many
            pixels (aspect kept); a ``(width, height)`` pair resizes to exactly that size.
        contrast_threshold, edge_threshold, sigma, n_octave_layers: OpenCV SIFT parameters
            (OpenCV's defaults; DoG only).
        detector: ``"dog"`` (OpenCV's DoG keypoints) or ``"dense"`` (a grid at several patch sizes,
            :mod:`~ssavlad_torch.features.dense`); with ``"dense"``, ``max_keypoints`` keeps that
            many evenly spaced grid points.
        dense_sizes: patch sizes in pixels of the dense grid (dense only).
        dense_step: grid step as a fraction of each patch size (dense only).
        dense_backend: who computes the dense descriptors: ``"opencv"`` (``cv2.SIFT.compute`` at the
            grid keypoints, :mod:`~ssavlad_torch.features.dense`) or ``"torch"`` (the same descriptor,
            batched over images, :mod:`~ssavlad_torch.features.dense_conv`; equal but for about 0.1%
            of the entries, off by 1 of 255). Part of the cache key only when ``"torch"``.
    """

    max_keypoints: int = 0
    root_sift: bool = False
    resize: int | tuple[int, int] | None = None
    contrast_threshold: float = 0.04
    edge_threshold: float = 10.0
    sigma: float = 1.6
    n_octave_layers: int = 3
    detector: Literal["dog", "dense"] = "dog"
    dense_sizes: tuple[int, ...] = (8, 12, 16)
    dense_step: float = 0.5
    dense_backend: Literal["opencv", "torch"] = "opencv"

    def __post_init__(self) -> None:
        check_choice(self.detector, "detector", ("dog", "dense"))
        check_choice(self.dense_backend, "dense_backend", ("opencv", "torch"))
        if isinstance(self.dense_sizes, list):
            object.__setattr__(self, "dense_sizes", tuple(self.dense_sizes))
        if not self.dense_sizes or not all(isinstance(v, int) and v > 0 for v in self.dense_sizes):
            raise ValueError(f"dense_sizes: expected positive ints, got {self.dense_sizes!r}")
        if not 0 < self.dense_step <= 4:
            raise ValueError(f"dense_step: expected a fraction of the size in (0, 4], got {self.dense_step}")
        if self.max_keypoints < 0:
            raise ValueError(f"max_keypoints: expected >= 0, got {self.max_keypoints}")
        r = self.resize
        if isinstance(r, list):
            object.__setattr__(self, "resize", tuple(r))
            r = self.resize
        if r is not None and not (
            (isinstance(r, int) and r > 0)
            or (isinstance(r, tuple) and len(r) == 2 and all(isinstance(v, int) and v > 0 for v in r))
        ):
            raise ValueError(f"resize: expected None, a positive int or (width, height), got {r!r}")

    @property
    def feature_type(self) -> str:
        """``"rootsift"`` or ``"sift"`` (``"dense-"`` before it for the dense grid), stored with
        codebooks trained on these features."""
        t = "rootsift" if self.root_sift else "sift"
        return f"dense-{t}" if self.detector == "dense" else t

    def as_dict(self) -> dict[str, Any]:
        """The fields as plain YAML/JSON values (``resize`` as a list), for cache keys and metadata."""
        d = dataclasses.asdict(self)
        d["resize"] = list(self.resize) if isinstance(self.resize, tuple) else self.resize
        if self.detector == "dog":  # DoG keys stay what they were before the dense option existed
            for k in ("detector", "dense_sizes", "dense_step", "dense_backend"):
                del d[k]
        else:
            d["dense_sizes"] = list(self.dense_sizes)
            if self.dense_backend == "opencv":  # OpenCV's dense keys stay what they were
                del d["dense_backend"]
            for k in ("contrast_threshold", "edge_threshold", "sigma", "n_octave_layers"):
                del d[k]
        return d


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read an image file unchanged (bit depth and channels kept; colour in OpenCV's BGR order).

    Raises:
        ImageReadError: the file is missing, empty, or not a decodable image.
    """
    p = os.fspath(path)
    try:
        buf = np.fromfile(p, dtype=np.uint8)  # np.fromfile + imdecode also reads non-ASCII paths
    except OSError as e:
        raise ImageReadError(p, e.strerror or str(e)) from None
    if buf.size == 0:
        raise ImageReadError(p, "empty file")
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ImageReadError(p, "not a decodable image")
    return img


def to_gray_uint8(image: np.ndarray, *, color_order: Literal["rgb", "bgr"] = "rgb") -> np.ndarray:
    """Convert any image array to the 8-bit grayscale SIFT needs.

    Args:
        image: (H, W), (H, W, 1), (H, W, 3) or (H, W, 4); dtype uint8, uint16, bool or float.
            uint16 maps linearly from [0, 65535]; float from [0, 1] when its maximum is <= 1,
            otherwise it is clipped to [0, 255]. An alpha channel is ignored.
        color_order: channel order of 3/4-channel arrays: ``"rgb"`` for arrays from PIL, skimage or
            matplotlib, ``"bgr"`` for arrays from OpenCV (as :func:`read_image` returns).

    Returns:
        (H, W) uint8, C-contiguous.
    """
    check_choice(color_order, "color_order", ("rgb", "bgr"))
    a = np.asarray(image)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (3, 4)):
        raise ValueError(f"image: expected (H, W), (H, W, 1), (H, W, 3) or (H, W, 4), got {a.shape}")
    if a.dtype == np.bool_:
        a = a.astype(np.uint8) * 255
    elif a.dtype == np.uint16:
        a = (a.astype(np.float32) * (255.0 / 65535.0) + 0.5).astype(np.uint8)
    elif np.issubdtype(a.dtype, np.floating):
        if not np.isfinite(a).all():
            raise ValueError("image: float image holds NaN or inf")
        scale = 255.0 if a.size and float(a.max()) <= 1.0 else 1.0
        a = np.clip(a.astype(np.float32) * scale + 0.5, 0, 255).astype(np.uint8)
    elif a.dtype != np.uint8:
        if a.size and (a.min() < 0 or a.max() > 255):
            raise ValueError(f"image: dtype {a.dtype} with values outside [0, 255]")
        a = a.astype(np.uint8)
    if a.ndim == 3:
        code = {
            ("rgb", 3): cv2.COLOR_RGB2GRAY, ("bgr", 3): cv2.COLOR_BGR2GRAY,
            ("rgb", 4): cv2.COLOR_RGBA2GRAY, ("bgr", 4): cv2.COLOR_BGRA2GRAY,
        }[(color_order, a.shape[2])]
        a = cv2.cvtColor(np.ascontiguousarray(a), code)
    return np.ascontiguousarray(a)


_SIFT_CACHE: dict[tuple, Any] = {}


def _sift(config: SIFTConfig) -> Any:
    """One OpenCV SIFT detector per parameter set, created once per process."""
    key = (config.contrast_threshold, config.edge_threshold, config.sigma, config.n_octave_layers)
    s = _SIFT_CACHE.get(key)
    if s is None:
        s = cv2.SIFT_create(
            nfeatures=0, nOctaveLayers=config.n_octave_layers,
            contrastThreshold=config.contrast_threshold, edgeThreshold=config.edge_threshold,
            sigma=config.sigma,
        )
        _SIFT_CACHE[key] = s
    return s


def _resize(gray: np.ndarray, resize: int | tuple[int, int] | None) -> np.ndarray:
    """``gray`` (H, W) resized as :attr:`SIFTConfig.resize` says (area filter when shrinking)."""
    if resize is None:
        return gray
    h, w = gray.shape
    if isinstance(resize, int):
        s = resize / max(h, w)
        size = (max(1, round(w * s)), max(1, round(h * s)))
    else:
        size = resize
    if size == (w, h):
        return gray
    shrink = size[0] * size[1] < w * h
    return cv2.resize(gray, size, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def dense_keypoints(shape: tuple[int, int], config: SIFTConfig) -> np.ndarray:
    """(N, 4) rows (x, y, size, 0) of the dense grid of an (H, W) image, capped as ``config`` says."""
    kp = grid_keypoints(shape[0], shape[1], config.dense_sizes, config.dense_step)
    kp = kp[keep_evenly(len(kp), config.max_keypoints)]
    return np.concatenate([kp, np.zeros((len(kp), 1), np.float32)], 1)


DENSE_BATCH_PIXELS = 1 << 20  # pixels per batch of the torch dense backend: about 0.2 GB of maps


def describe_grays(grays: list[np.ndarray], config: SIFTConfig) -> list[np.ndarray]:
    """Dense SIFT of gray images with the batched torch descriptor (``dense_backend="torch"``):
    images of one size go through :func:`~.dense_conv.dense_sift_conv` in batches of about
    ``DENSE_BATCH_PIXELS`` pixels (64 frames of 160x120), on the CPU in float32. Returns one
    (N_i, 128) float32 array per image (RootSIFT if configured)."""
    out: list[np.ndarray] = [np.zeros((0, SIFT_DIM), np.float32)] * len(grays)
    by_shape: dict[tuple[int, int], list[int]] = {}
    for i, g in enumerate(grays):
        by_shape.setdefault(g.shape, []).append(i)
    for shape, idx in by_shape.items():
        n = len(grid_keypoints(*shape, config.dense_sizes, config.dense_step))
        keep = torch.from_numpy(keep_evenly(n, config.max_keypoints))
        chunk = max(1, DENSE_BATCH_PIXELS // max(1, shape[0] * shape[1]))
        for c in range(0, len(idx), chunk):
            part = idx[c : c + chunk]
            x = torch.from_numpy(np.stack([grays[i] for i in part])).float()
            d = dense_sift_conv(x, config.dense_sizes, config.dense_step, root_sift=config.root_sift)[:, keep]
            for i, di in zip(part, d.numpy()):
                out[i] = np.ascontiguousarray(di, np.float32)
    return out


def _root(des: np.ndarray) -> np.ndarray:
    """RootSIFT of (N, 128) descriptors: L1-normalise, then the element-wise square root."""
    return np.sqrt(des / np.maximum(des.sum(axis=1, keepdims=True), 1e-12)).astype(np.float32)


def prepare_gray(image: str | os.PathLike | np.ndarray, config: SIFTConfig,
                 color_order: Literal["rgb", "bgr"] | None = None) -> np.ndarray:
    """The (H, W) uint8 image SIFT describes: read (paths), made gray, resized per ``config``."""
    if isinstance(image, (str, os.PathLike)):
        arr, order = read_image(image), color_order or "bgr"
    else:
        arr, order = image, color_order or "rgb"
    return _resize(to_gray_uint8(arr, color_order=order), config.resize)


def extract_sift(
    image: str | os.PathLike | np.ndarray,
    config: SIFTConfig | None = None,
    *,
    color_order: Literal["rgb", "bgr"] | None = None,
    return_keypoints: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """SIFT descriptors of one image.

    Args:
        image: a path (read with :func:`read_image`) or an array (see :func:`to_gray_uint8`).
        config: extraction parameters; ``SIFTConfig()`` by default.
        color_order: channel order of a colour array; defaults to ``"bgr"`` for paths (OpenCV
            decodes to BGR) and ``"rgb"`` for arrays.
        return_keypoints: also return the keypoints as (N, 4) float32 rows (x, y, size, response),
            in the coordinates of the resized image.

    Returns:
        descriptors (N, 128) float32, strongest keypoint first; ``(0, 128)`` when the image has no
        keypoints. With ``return_keypoints``, ``(descriptors, keypoints)``.
    """
    config = config or SIFTConfig()
    gray = prepare_gray(image, config, color_order)
    if config.detector == "dense":
        if config.dense_backend == "torch":
            des, kp = describe_grays([gray], config)[0], dense_keypoints(gray.shape, config)
            return (des, kp) if return_keypoints else des
        des, kp = dense_sift(gray, config.dense_sizes, config.dense_step, config.max_keypoints)
        if config.root_sift:
            des = _root(des)
        return (des, kp) if return_keypoints else des
    kps, des = _sift(config).detectAndCompute(gray, None)
    if des is None or len(kps) == 0:  # OpenCV gives None, not an empty array, without keypoints
        des = np.zeros((0, SIFT_DIM), np.float32)
        kp = np.zeros((0, 4), np.float32)
    else:
        kp = np.array([(k.pt[0], k.pt[1], k.size, k.response) for k in kps], np.float32)
        # Strongest first; ties broken by position so the order is deterministic.
        order_ = np.lexsort((kp[:, 1], kp[:, 0], -kp[:, 3]))
        if config.max_keypoints:
            order_ = order_[: config.max_keypoints]
        des, kp = np.ascontiguousarray(des[order_], np.float32), kp[order_]
        if config.root_sift:
            des = _root(des)
    return (des, kp) if return_keypoints else des
