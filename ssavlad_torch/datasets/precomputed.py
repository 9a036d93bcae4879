"""Precomputed matches as a vision source: a (queries x map) similarity matrix from another
place-recognition method, read from VPR-Bench's layout or a plain ``.npy``.

VPR-Bench (Zaffar et al., IJCV 2021) ships, per dataset and method,
``precomputed_matches/<dataset>/<method>/precomputed_data_corrected.npy``: a Python-2 pickle of a
numpy object array ``[query indices (Q,), best ref index (Q,), best score (Q,), similarity (Q, M),
encode time, match time]``. A pickle can run code, so it is read with an unpickler that accepts only
numpy's own array-reconstruction globals (:func:`load_similarity`). A plain numeric ``(Q, M)`` array
is read as is. Higher is more similar.

>>> import numpy as np, tempfile, os
>>> p = os.path.join(tempfile.mkdtemp(), "s.npy"); np.save(p, np.eye(3))
>>> load_similarity(p, shape=(3, 3)).shape
(3, 3)
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np

from ._csv import DatasetFormatError

__all__ = ["load_similarity", "vpr_bench_path"]

_ALLOWED = {
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("numpy", "ndarray"), ("numpy", "dtype"),
}


class _NumpyOnly(pickle.Unpickler):
    """Unpickles numpy arrays and scalars, nothing else."""

    def find_class(self, module: str, name: str):  # type: ignore[override]
        if (module, name) in _ALLOWED:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"global {module}.{name} is not allowed (numpy arrays only)")


def vpr_bench_path(root: str | os.PathLike, dataset: str, method: str) -> Path:
    """``root/precomputed_matches/<dataset>/<method>/precomputed_data_corrected.npy``."""
    return Path(root) / "precomputed_matches" / dataset / method / "precomputed_data_corrected.npy"


def _read(path: Path) -> np.ndarray:
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            fmt = np.lib.format
            read = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
            shape, fortran, dtype = read(f)
            if not dtype.hasobject:
                f.seek(0)
                return np.load(f, allow_pickle=False)
            obj = _NumpyOnly(f, encoding="latin1").load()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: file not found") from None
    except (ValueError, OSError, EOFError, pickle.UnpicklingError) as e:
        raise DatasetFormatError(f"{path}: cannot read as .npy ({e})") from None
    return np.asarray(obj, dtype=object) if not isinstance(obj, np.ndarray) else obj


def load_similarity(path: str | os.PathLike, *, shape: tuple[int, int] | None = None) -> np.ndarray:
    """The (Q, M) float64 similarity matrix of a VPR-Bench precomputed file or a plain ``.npy``.

    Args:
        path: the file.
        shape: the expected ``(queries, map images)``; a mismatch is an error naming both shapes.

    Raises:
        DatasetFormatError: unreadable, not a matrix, non-finite, or the wrong shape.
    """
    p = Path(path)
    a = _read(p)
    if a.dtype == object:
        if a.ndim != 1 or len(a) < 4:
            raise DatasetFormatError(f"{p}: expected VPR-Bench's object array of >= 4 items, "
                                     f"got shape {a.shape}")
        a = np.asarray(a[3])
    try:
        sim = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError):
        raise DatasetFormatError(f"{p}: the similarity matrix is not numeric (dtype {a.dtype})") from None
    if sim.ndim != 2:
        raise DatasetFormatError(f"{p}: expected a (queries, map) matrix, got shape {sim.shape}")
    if shape is not None and tuple(sim.shape) != tuple(shape):
        raise DatasetFormatError(f"{p}: similarity matrix has shape {sim.shape}, expected {tuple(shape)} "
                                 f"(queries, map images)")
    if not np.isfinite(sim).all():
        raise DatasetFormatError(f"{p}: similarity matrix holds NaN or inf")
    return sim
