"""Parsing helpers for the radio recordings' text formats (BLE flat, BLE tracks, libRSF): every
error names the file, the 1-based line and column (:func:`._csv.where`)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ._csv import DatasetFormatError, where

__all__ = ["read_lines", "number", "check_anchor_xy"]


def read_lines(path: str | Path) -> list[str]:
    """The file's lines (no line ends); a missing or non-UTF-8 file is a :class:`DatasetFormatError`."""
    path = Path(path)
    if not path.is_file():
        raise DatasetFormatError(f"{path}: file not found")
    try:
        return path.read_text(encoding="utf-8-sig").splitlines()
    except UnicodeDecodeError as e:
        raise DatasetFormatError(f"{path}: not UTF-8 text ({e})") from None


def number(tok: str, path: Path, line: int, col: int, name: str, *, allow_empty: bool = False) -> float:
    """``tok`` as a finite float (NaN for an empty token when ``allow_empty``); otherwise an error
    naming ``path``, ``line``, ``col`` and the column ``name``."""
    s = tok.strip()
    if not s and allow_empty:
        return math.nan
    try:
        v = float(s)
    except ValueError:
        raise DatasetFormatError(f"{where(path, line, col, name)}: expected a number, got {tok!r}") from None
    if not math.isfinite(v):
        raise DatasetFormatError(f"{where(path, line, col, name)}: expected a finite number, got {tok!r}")
    return v


def check_anchor_xy(xy: np.ndarray, path: Path, lines: list[int], cols: tuple[int, int]) -> None:
    """Every anchor position finite, else an error naming the anchor's line and column."""
    bad = np.argwhere(~np.isfinite(xy))
    if len(bad):
        i, j = bad[0]
        raise DatasetFormatError(
            f"{where(path, lines[i], cols[j], 'xy'[j])}: anchor position is not a finite number"
        )
