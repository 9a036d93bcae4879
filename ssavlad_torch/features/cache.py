"""The on-disk feature cache: SIFT descriptors keyed by (image path, size, mtime, parameters).

Sweeps never extract an image twice: :func:`~ssavlad_torch.features.extract_folder` looks every
image up here first. An edited image or a changed parameter is a miss, never a stale hit.

>>> import tempfile, numpy as np
>>> from ssavlad_torch.features import SIFTConfig
>>> d = tempfile.mkdtemp()
>>> img = os.path.join(d, "a.png"); open(img, "wb").write(b"x")
1
>>> cache = FeatureCache(os.path.join(d, "cache"))
>>> cache.get(img, SIFTConfig()) is None      # a miss
True
>>> cache.put(img, SIFTConfig(), np.ones((2, 128), np.float32))
>>> cache.get(img, SIFTConfig()).shape, cache.get(img, SIFTConfig(root_sift=True)) is None
((2, 128), True)
>>> import shutil; shutil.rmtree(d)
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from .._io import atomic_save_npy, stable_hash
from .sift import _EXTRACTOR_VERSION, SIFT_DIM, SIFTConfig

__all__ = ["FeatureCache"]

log = logging.getLogger(__name__)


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
        """The cache key of ``path`` under ``config``; ``None`` for a missing file (never cached)."""
        p = Path(path).resolve()
        try:
            st = p.stat()
        except OSError:
            return None  # missing files are never cached; extraction reports them
        return stable_hash(str(p), st.st_size, st.st_mtime_ns, config.as_dict(), _EXTRACTOR_VERSION, n=32)

    def _file(self, key: str) -> Path:
        """Where the entry of ``key`` lives (256 sub-folders by the key's first two hex digits)."""
        return self.root / key[:2] / f"{key}.npy"

    def get(self, path: str | os.PathLike, config: SIFTConfig) -> np.ndarray | None:
        """The cached (N, 128) float32 descriptors of ``path``, or ``None`` (a miss, or a bad entry)."""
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
        """Store ``descriptors`` (N, 128) of ``path`` atomically (nothing for a missing file)."""
        key = self.key(path, config)
        if key is not None:
            atomic_save_npy(self._file(key), np.ascontiguousarray(descriptors, np.float32))

    def __repr__(self) -> str:
        return f"FeatureCache(root={str(self.root)!r})"
