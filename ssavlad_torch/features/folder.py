"""SIFT of many images: image folders read in parallel, the :class:`FeatureSet` they give, padding.

- folders are read through a torch ``Dataset`` + ``DataLoader`` with workers, so every core extracts
  (:func:`extract_folder`);
- unreadable files raise :class:`~ssavlad_torch.features.ImageReadError` naming the file, or, with
  ``on_error="skip"``, are skipped, counted and reported in :attr:`FeatureSet.skipped`;
- the disk cache (:class:`~ssavlad_torch.features.FeatureCache`) is consulted first;
- :func:`pad_descriptors` batches the ragged per-image sets into (B, N, 128) with a (B, N) mask, the
  encoders' input.

>>> import numpy as np
>>> x, mask = pad_descriptors([np.ones((2, 128), np.float32), np.zeros((0, 128), np.float32)])
>>> x.shape, mask.tolist()
(torch.Size([2, 2, 128]), [[True, True], [False, False]])
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Literal, Sequence

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset
from tqdm.auto import tqdm

from .._checks import check_choice
from .._io import stable_hash
from ..threads import cpu_budget
from .cache import FeatureCache
from .sift import SIFT_DIM, ImageReadError, SIFTConfig, describe_grays, extract_sift, prepare_gray

__all__ = ["IMAGE_EXTENSIONS", "list_images", "FeatureSet", "extract_folder", "pad_descriptors"]

log = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".pnm", ".webp")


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

    def __repr__(self) -> str:
        """One line of counts, not the arrays (the dataclass default printed every descriptor)."""
        return (f"FeatureSet(images={len(self)}, descriptors={int(self.counts.sum())}, "
                f"empty={self.n_empty}, skipped={len(self.skipped)}, cached={self.n_cached}, "
                f"max_keypoints={self.config.max_keypoints}, root_sift={self.config.root_sift})")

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
    """Item i: ``(i, descriptors or None, cached, error or None, gray or None)``. Errors are values,
    not exceptions, so a worker's failure reaches the main process with the file's name intact.
    With the batched dense backend (``dense_backend="torch"``) a miss returns the prepared gray
    image instead of descriptors, for :class:`_Collate` to describe with the rest of its batch."""

    def __init__(self, paths: Sequence[str], config: SIFTConfig, cache: FeatureCache | None) -> None:
        self.paths, self.config, self.cache = list(paths), config, cache
        self.batched = config.detector == "dense" and config.dense_backend == "torch"

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, i: int) -> tuple[int, np.ndarray | None, bool, str | None, np.ndarray | None]:
        p = self.paths[i]
        if self.cache is not None:
            hit = self.cache.get(p, self.config)
            if hit is not None:
                return i, hit, True, None, None
        try:
            if self.batched:
                return i, None, False, None, prepare_gray(p, self.config)
            des = extract_sift(p, self.config)
        except ImageReadError as e:
            return i, None, False, e.reason, None
        except (ValueError, cv2.error) as e:  # e.g. an image array of an unsupported layout
            return i, None, False, str(e), None
        if self.cache is not None:
            self.cache.put(p, self.config, des)
        return i, des, False, None, None


def _worker_init(_: int) -> None:  # the worker part of the thread policy (ssavlad_torch.threads)
    # One torch thread per worker: the parallelism is across images. OpenCV's thread count is left
    # alone on purpose: cv2.setNumThreads() in a forked child deadlocks once the parent has used
    # OpenCV's thread pool (seen with opencv-python 5.1), and OpenCV re-creates its pool after fork.
    torch.set_num_threads(1)


class _Collate:
    """Keep a batch as its list of ``(i, descriptors or None, cached, error or None)`` items:
    descriptor arrays are ragged, nothing is stacked. Gray images waiting for the batched dense
    backend are described here, all of the batch in one call, in the worker that read them."""

    def __init__(self, paths: list[str], config: SIFTConfig, cache: FeatureCache | None) -> None:
        self.paths, self.config, self.cache = paths, config, cache

    def __call__(self, batch: list) -> list:
        todo = [k for k, item in enumerate(batch) if item[4] is not None]
        des = describe_grays([batch[k][4] for k in todo], self.config) if todo else []
        out = [item[:4] for item in batch]
        for k, d in zip(todo, des):
            i = batch[k][0]
            if self.cache is not None:
                self.cache.put(self.paths[i], self.config, d)
            out[k] = (i, d, False, None)
        return out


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
        num_workers: DataLoader worker processes; default: the thread policy's core budget
            (:func:`~ssavlad_torch.threads.cpu_budget`) (0 = extract in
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
        num_workers = 0 if len(paths) < 16 else cpu_budget()
    files = _ImageFiles(paths, config, cache)
    loader = DataLoader(
        # the batched dense backend describes a whole batch at once (_Collate): larger batches
        files, batch_size=16 if files.batched else 4, shuffle=False,
        num_workers=num_workers, collate_fn=_Collate(paths, config, cache),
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
