"""SIFT local features from any image a user has, image folders read in parallel, a feature cache.

The first box of the data flow: ``image -> SIFT descriptors (N, 128)``. OpenCV's SIFT
(``cv2.SIFT_create``) does the detection and description; this module makes it total:

- any input: a path or an array; 8-bit, 16-bit, bool or float; gray, RGB, RGBA;
- an image without keypoints gives an empty ``(0, 128)`` array (OpenCV returns ``None`` there);
- folders are read through a torch ``Dataset`` + ``DataLoader`` with workers, so every core extracts;
- unreadable files raise :class:`ImageReadError` naming the file, or, with ``on_error="skip"``, are
  skipped, counted and reported in :attr:`FeatureSet.skipped`;
- a disk cache keyed by (path, size, mtime, extraction parameters) so sweeps never extract twice.

Example::

    >>> from ssavlad_torch.features import SIFTConfig, extract_folder, pad_descriptors
    >>> fs = extract_folder("../shared/data/corridor/ref", SIFTConfig(root_sift=True))  # doctest: +SKIP
    >>> x, mask = fs.padded()                       # (B, N, 128), (B, N)       # doctest: +SKIP
"""

from __future__ import annotations

import dataclasses
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Literal, Sequence

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset
from tqdm.auto import tqdm

from ._checks import check_choice
from ._io import atomic_save_npy, stable_hash

__all__ = [
    "IMAGE_EXTENSIONS",
    "ImageReadError",
    "SIFTConfig",
    "read_image",
    "to_gray_uint8",
    "extract_sift",
    "list_images",
    "FeatureCache",
    "FeatureSet",
    "extract_folder",
    "pad_descriptors",
]

log = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".pnm", ".webp")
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
            (OpenCV's defaults).
    """

    max_keypoints: int = 0
    root_sift: bool = False
    resize: int | tuple[int, int] | None = None
    contrast_threshold: float = 0.04
    edge_threshold: float = 10.0
    sigma: float = 1.6
    n_octave_layers: int = 3

    def __post_init__(self) -> None:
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
        return "rootsift" if self.root_sift else "sift"

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["resize"] = list(self.resize) if isinstance(self.resize, tuple) else self.resize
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
    if isinstance(image, (str, os.PathLike)):
        arr, order = read_image(image), color_order or "bgr"
    else:
        arr, order = image, color_order or "rgb"
    gray = _resize(to_gray_uint8(arr, color_order=order), config.resize)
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
            des = np.sqrt(des / np.maximum(des.sum(axis=1, keepdims=True), 1e-12)).astype(np.float32)
    return (des, kp) if return_keypoints else des


def list_images(root: str | os.PathLike, *, recursive: bool = False) -> list[Path]:
    """Image files under ``root`` (by extension, case-insensitive), sorted by path.

    Raises:
        FileNotFoundError: ``root`` does not exist or is not a folder.
        ValueError: it holds no image files.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"image folder not found: {root}")
    it = root.rglob("*") if recursive else root.iterdir()
    paths = sorted(p for p in it if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)
    if not paths:
        raise ValueError(f"no image files ({', '.join(IMAGE_EXTENSIONS)}) in {root}")
    return paths


class FeatureCache:
    """Descriptors on disk, one ``.npy`` per (image, parameters).

    The key is a hash of the image's absolute path, size and modification time (ns) and of the
    extraction parameters, so an edited image or a changed parameter is a miss, never a stale hit.
    Writes are atomic; an unreadable cache file is treated as a miss (and rewritten).
    """

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def key(self, path: str | os.PathLike, config: SIFTConfig) -> str | None:
        p = Path(path).resolve()
        try:
            st = p.stat()
        except OSError:
            return None  # missing files are never cached; extraction reports them
        return stable_hash(str(p), st.st_size, st.st_mtime_ns, config.as_dict(), _EXTRACTOR_VERSION, n=32)

    def _file(self, key: str) -> Path:
        return self.root / key[:2] / f"{key}.npy"

    def get(self, path: str | os.PathLike, config: SIFTConfig) -> np.ndarray | None:
        key = self.key(path, config)
        if key is None:
            return None
        f = self._file(key)
        if not f.exists():
            return None
        try:
            a = np.load(f, allow_pickle=False)
        except (OSError, ValueError, EOFError) as e:
            log.warning("feature cache: unreadable entry %s for %s (%s); re-extracting", f, path, e)
            return None
        if a.ndim != 2 or a.shape[1] != SIFT_DIM or a.dtype != np.float32:
            log.warning("feature cache: malformed entry %s for %s; re-extracting", f, path)
            return None
        return a

    def put(self, path: str | os.PathLike, config: SIFTConfig, descriptors: np.ndarray) -> None:
        key = self.key(path, config)
        if key is not None:
            atomic_save_npy(self._file(key), np.ascontiguousarray(descriptors, np.float32))

    def __repr__(self) -> str:
        return f"FeatureCache(root={str(self.root)!r})"


@dataclass
class FeatureSet:
    """Descriptors of a list of images, in input order.

    Attributes:
        paths: the images that were read, in order; ``descriptors[i]`` belongs to ``paths[i]``.
        descriptors: one (N_i, 128) float32 array per image; N_i may be 0.
        skipped: ``(path, reason)`` for each unreadable image skipped under ``on_error="skip"``.
        config: the extraction parameters.
        n_cached: how many images came from the cache rather than extraction.
    """

    paths: list[str]
    descriptors: list[np.ndarray]
    config: SIFTConfig
    skipped: list[tuple[str, str]] = field(default_factory=list)
    n_cached: int = 0

    def __len__(self) -> int:
        return len(self.paths)

    @property
    def counts(self) -> np.ndarray:
        """(B,) number of descriptors per image."""
        return np.array([len(d) for d in self.descriptors], dtype=np.int64)

    @property
    def n_empty(self) -> int:
        """Images with no keypoints."""
        return int((self.counts == 0).sum())

    def stack(self) -> np.ndarray:
        """All descriptors of all images, (sum N_i, 128) float32 (codebook training input)."""
        if not self.descriptors:
            return np.zeros((0, SIFT_DIM), np.float32)
        return np.concatenate(self.descriptors, axis=0)

    def padded(
        self, *, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``pad_descriptors(self.descriptors)``: x (B, N, 128) and mask (B, N)."""
        return pad_descriptors(self.descriptors, dim=SIFT_DIM, dtype=dtype, device=device)

    def files_hash(self) -> str:
        """A stable hash of the image list (names + sizes), stored with codebooks trained on it."""
        meta = []
        for p in self.paths:
            try:
                meta.append((Path(p).name, Path(p).stat().st_size))
            except OSError:
                meta.append((Path(p).name, -1))
        return stable_hash(meta, self.config.as_dict())


class _ImageFiles(Dataset):
    """Item i: ``(i, descriptors or None, cached, error or None)``. Errors are values, not
    exceptions, so a worker's failure reaches the main process with the file's name intact."""

    def __init__(self, paths: Sequence[str], config: SIFTConfig, cache: FeatureCache | None) -> None:
        self.paths, self.config, self.cache = list(paths), config, cache

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, i: int) -> tuple[int, np.ndarray | None, bool, str | None]:
        p = self.paths[i]
        if self.cache is not None:
            hit = self.cache.get(p, self.config)
            if hit is not None:
                return i, hit, True, None
        try:
            des = extract_sift(p, self.config)
        except ImageReadError as e:
            return i, None, False, e.reason
        except (ValueError, cv2.error) as e:  # e.g. an image array of an unsupported layout
            return i, None, False, str(e)
        if self.cache is not None:
            self.cache.put(p, self.config, des)
        return i, des, False, None


def _worker_init(_: int) -> None:
    # One torch thread per worker: the parallelism is across images. OpenCV's thread count is left
    # alone on purpose: cv2.setNumThreads() in a forked child deadlocks once the parent has used
    # OpenCV's thread pool (seen with opencv-python 5.1), and OpenCV re-creates its pool after fork.
    torch.set_num_threads(1)


def _collate(batch: list) -> list:
    return batch


def extract_folder(
    images: str | os.PathLike | Iterable[str | os.PathLike],
    config: SIFTConfig | None = None,
    *,
    num_workers: int | None = None,
    on_error: Literal["raise", "skip"] = "raise",
    cache: FeatureCache | str | os.PathLike | None = None,
    recursive: bool = False,
    progress: bool = True,
    desc: str = "SIFT",
) -> FeatureSet:
    """Extract SIFT from a folder (or a list of image paths), in parallel, in order.

    Args:
        images: a folder (its image files, sorted; see :func:`list_images`) or an iterable of paths.
        config: extraction parameters.
        num_workers: DataLoader worker processes; default: the number of CPU cores (0 = extract in
            this process).
        on_error: ``"raise"``: the first unreadable file raises :class:`ImageReadError` naming it.
            ``"skip"``: unreadable files are left out, counted and listed in ``skipped`` (and
            logged as a warning).
        cache: a :class:`FeatureCache` or a cache folder; ``None`` for no cache.
        recursive: with a folder, also descend into sub-folders.
        progress: show a progress bar.

    Returns:
        A :class:`FeatureSet`.
    """
    check_choice(on_error, "on_error", ("raise", "skip"))
    config = config or SIFTConfig()
    if isinstance(images, (str, os.PathLike)):
        paths = [str(p) for p in list_images(images, recursive=recursive)]
    else:
        paths = [os.fspath(p) for p in images]
    if isinstance(cache, (str, os.PathLike)):
        cache = FeatureCache(cache)
    if num_workers is None:
        # Forking workers costs more than it saves on a handful of images.
        num_workers = 0 if len(paths) < 16 else len(os.sched_getaffinity(0))
    loader = DataLoader(
        _ImageFiles(paths, config, cache), batch_size=4, shuffle=False,
        num_workers=num_workers, collate_fn=_collate,
        worker_init_fn=_worker_init if num_workers > 0 else None,
    )
    descs: list[np.ndarray | None] = [None] * len(paths)
    skipped: list[tuple[str, str]] = []
    n_cached = 0
    with tqdm(total=len(paths), desc=desc, unit="img", disable=not progress, leave=False) as bar:
        for batch in loader:
            for i, des, cached, err in batch:
                if err is not None:
                    if on_error == "raise":
                        raise ImageReadError(paths[i], err)
                    skipped.append((paths[i], err))
                else:
                    descs[i] = des
                    n_cached += int(cached)
            bar.update(len(batch))
    if skipped:
        log.warning(
            "skipped %d unreadable image(s) of %d: %s%s", len(skipped), len(paths),
            ", ".join(p for p, _ in skipped[:5]), " ..." if len(skipped) > 5 else "",
        )
    keep = [i for i, d in enumerate(descs) if d is not None]
    return FeatureSet(
        paths=[paths[i] for i in keep], descriptors=[descs[i] for i in keep],  # type: ignore[misc]
        config=config, skipped=skipped, n_cached=n_cached,
    )


def pad_descriptors(
    sets: Sequence[np.ndarray | torch.Tensor],
    *,
    dim: int | None = None,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pad a list of descriptor sets into one batch.

    Args:
        sets: B arrays or tensors of shape (N_i, D); N_i may be 0.
        dim: D, needed only when every set is empty (default 128 then).

    Returns:
        x (B, N, D) with zeros in the padding, N = max N_i (0 if all are empty), and
        mask (B, N) bool, True where a row is a real descriptor.
    """
    ts = [torch.as_tensor(s) for s in sets]
    dims = {int(t.shape[1]) for t in ts if t.ndim == 2}
    for i, t in enumerate(ts):
        if t.ndim != 2 and not (t.ndim == 1 and t.numel() == 0):
            raise ValueError(f"sets[{i}]: expected shape (N, D), got {tuple(t.shape)}")
    if dim is not None:
        dims.add(int(dim))
    if len(dims) > 1:
        raise ValueError(f"sets: descriptor dimensions differ: {sorted(dims)}")
    d = dims.pop() if dims else SIFT_DIM
    lengths = torch.tensor([t.shape[0] if t.ndim == 2 else 0 for t in ts], dtype=torch.long)
    B, N = len(ts), int(lengths.max()) if ts else 0
    x = torch.zeros(B, N, d, dtype=dtype, device=device)
    mask = torch.arange(N, device=device).unsqueeze(0) < lengths.to(device).unsqueeze(1)
    nonempty = [t.reshape(-1, d) for t in ts if t.numel()]
    if nonempty:
        x[mask] = torch.cat(nonempty).to(device=device, dtype=dtype)
    return x, mask
