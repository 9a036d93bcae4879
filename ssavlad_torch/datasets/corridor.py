"""Corridor loader: the Corridor image dataset (Milford, IJRR 2013; as redistributed by VPR-Bench),
read into a :class:`~ssavlad_torch.datasets.types.Dataset`.

Layout: ``ref/*.jpg`` (the database traversal), ``query/*.jpg`` (a second traversal of the same
corridor), ``ground_truth_new.npy`` (object array (Q, 2): ``[query index, list of ref indices]``).
There are no poses or timestamps: frame poses are NaN, ``t`` is the frame index, and the ground
truth is ``Dataset.correspondences`` (for query frame ``i``, the ref frames that show its place).

Other sequences of this layout may differ: any number of frames in each folder, any image size
(the same within a run for the dense-grid re-ranking, else an error naming the first odd image),
JPEG or PNG, colour or grayscale (SIFT reads every image as 8-bit gray). Frames are ordered by the
numbers in their names (``2.jpg`` before ``10.jpg``; zero-padded names as by text). A query with an
empty list of matches is kept (it counts as a miss at every rank). An unreadable image stops the
run with an error naming it: leaving it out would shift the ground truth's frame indices.
"""

from __future__ import annotations

import os
import pickle
import re
from pathlib import Path

import numpy as np

from ._csv import DatasetFormatError
from .types import Dataset, Frames, RobotLog

__all__ = ["load_corridor"]

_IMAGE_EXT = (".jpg", ".jpeg", ".png")


def _frame_order(p: Path) -> tuple:
    """Sort key: file names in numeric order (``2.jpg`` before ``10.jpg``); zero-padded names, as in
    the shared Corridor, sort as they would by plain text."""
    return tuple((0, int(t), "") if t.isdigit() else (1, 0, t) for t in re.split(r"(\d+)", p.name) if t)


def _images(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: folder not found (expected the Corridor layout ref/, query/)")
    files = sorted((p for p in folder.iterdir() if p.suffix.lower() in _IMAGE_EXT), key=_frame_order)
    if not files:
        raise FileNotFoundError(f"{folder}: no images (.jpg, .png)")
    return files


def _frames(files: list[Path], traversal: str) -> Frames:
    n = len(files)
    nan = np.full(n, np.nan)
    return Frames(
        t=np.arange(n, dtype=np.float64), image=[str(p) for p in files], x=nan, y=nan.copy(),
        theta=nan.copy(), traversal=[traversal] * n, frame=np.arange(n),
    )


def _read_ground_truth(path: Path, n_query: int, n_ref: int) -> list[list[int]]:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: file not found (Corridor ground truth)")
    # The file is an object array, which NumPy can only store pickled, so allow_pickle=True is
    # unavoidable. Unpickling can run code; we accept it here because this file is shared, provenance-
    # tracked data (see PROVENANCE.txt), we only unpickle a genuine .npy file (np.load would
    # otherwise try any file as a raw pickle), and we check its structure strictly below before use.
    with open(path, "rb") as f:
        magic = f.read(6)
    if magic != b"\x93NUMPY":
        raise DatasetFormatError(f"{path}: cannot read as .npy (no NumPy header)")
    try:
        gt = np.load(path, allow_pickle=True)
    except (ValueError, OSError, EOFError, pickle.UnpicklingError) as e:
        raise DatasetFormatError(f"{path}: cannot read as .npy ({e})") from None
    if not isinstance(gt, np.ndarray) or gt.ndim != 2 or gt.shape[1] != 2:
        raise DatasetFormatError(
            f"{path}: expected an array of shape (Q, 2) [query index, list of ref indices], "
            f"got {getattr(gt, 'shape', type(gt).__name__)}"
        )
    if gt.shape[0] != n_query:
        raise DatasetFormatError(f"{path}: {gt.shape[0]} rows, but query/ has {n_query} images")
    out: list[list[int] | None] = [None] * n_query
    for row, (q, refs) in enumerate(gt.tolist()):
        if not isinstance(q, (int, np.integer)) or isinstance(q, bool) or not 0 <= int(q) < n_query:
            raise DatasetFormatError(
                f"{path}: row {row}: query index {q!r} is not an integer in [0, {n_query})"
            )
        if out[int(q)] is not None:
            raise DatasetFormatError(f"{path}: row {row}: query index {q} appears twice")
        if isinstance(refs, np.ndarray):
            refs = refs.tolist()
        if not isinstance(refs, (list, tuple)):
            raise DatasetFormatError(
                f"{path}: row {row}: expected a list of ref indices, got {type(refs).__name__}"
            )
        for r in refs:
            if not isinstance(r, (int, np.integer)) or isinstance(r, bool) or not 0 <= int(r) < n_ref:
                raise DatasetFormatError(
                    f"{path}: row {row}: ref index {r!r} is not an integer in [0, {n_ref})"
                )
        out[int(q)] = [int(r) for r in refs]
    return out  # type: ignore[return-value]  # every slot is filled: Q distinct indices in [0, Q)


def load_corridor(root: str | os.PathLike) -> Dataset:
    """Load the Corridor dataset.

    Args:
        root: the folder holding ``ref/``, ``query/`` and ``ground_truth_new.npy``.

    Returns:
        A :class:`Dataset` with two robots: ``"db"`` (the ``ref/`` frames, traversal ``"db"``) and
        ``"query"`` (traversal ``"query"``); frames in file-name order, poses NaN, ``t`` = frame
        index; ``correspondences[i]`` = the ref (db) indices matching query frame ``i``.

    Raises:
        FileNotFoundError: a folder or the ground-truth file is missing.
        DatasetFormatError: the ground truth does not have the documented structure.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: Corridor folder not found")
    ref, query = _images(root / "ref"), _images(root / "query")
    corr = _read_ground_truth(root / "ground_truth_new.npy", len(query), len(ref))
    return Dataset(
        name="corridor",
        root=root,
        robots=[RobotLog("db", frames=_frames(ref, "db")), RobotLog("query", frames=_frames(query, "query"))],
        correspondences=corr,
        meta={
            "source": (
                "Milford, 'Vision-based place recognition: how low can you go?', IJRR 32(7), 2013; "
                "via VPR-Bench"
            ),
            "units": {"t": "frame index"},
            "poses": "none (ground truth is frame correspondences)",
        },
    )
