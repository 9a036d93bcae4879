"""The sweep's resume mechanism: one unit of work, one part on disk.

A :class:`Unit` is the smallest piece of a sweep whose numbers are written together: a
(codebook size, seed) of a world, a world's baselines, a Corridor (K, seed), an MRCLAM dataset. Its
``key`` hashes everything its numbers depend on, so a changed config never reuses a stale part.
:class:`PartStore` writes each finished unit's rows and per-step error samples atomically into
``parts/<dataset>/`` and reads them back on a re-run (resume); the CSV is written last, so its
presence marks the unit complete.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._io import atomic_save_npy, atomic_write_json, stable_hash
from .results import Row, read_rows, write_rows

__all__ = ["Unit", "Part", "PartStore"]

log = logging.getLogger(__name__)

Part = tuple[list[Row], dict[str, np.ndarray]]
"""A finished unit: its tidy rows and, per curve label, per-step position errors (m) for the CDFs."""


@dataclass(frozen=True)
class Unit:
    """One unit of a sweep.

    Attributes:
        dataset: the dataset's name (the folder under ``parts/``).
        name: what the unit is, e.g. ``K16_seed0`` or ``baselines``.
        key: hash of everything its numbers depend on.
        K, seed: the codebook size and seed of a vision unit (0 / None otherwise).
    """

    dataset: str
    name: str
    key: str
    K: int = 0
    seed: int | None = None

    @classmethod
    def make(cls, dataset: str, name: str, *key_parts: object, K: int = 0, seed: int | None = None) -> "Unit":
        return cls(dataset, name, stable_hash(*key_parts), K, seed)

    @property
    def stem(self) -> str:
        return f"{self.name}_{self.key}"


class PartStore:
    """Finished units on disk under ``root`` (a run folder's ``parts/``).

    Args:
        root: the folder.
        force: ignore what is there (recompute every unit).
    """

    def __init__(self, root: Path, *, force: bool = False) -> None:
        self.root, self.force = Path(root), force
        self.counts = {"done": 0, "resumed": 0}

    def _paths(self, unit: Unit) -> tuple[Path, Path]:
        stem = self.root / unit.dataset / unit.stem
        return stem.with_suffix(".csv"), Path(str(stem) + ".samples")

    def load(self, unit: Unit) -> Part | None:
        """The unit's part if it was finished before (counted as resumed), else None."""
        csv_path, sdir = self._paths(unit)
        if self.force or not csv_path.exists() or not sdir.is_dir():
            return None
        try:
            rows = read_rows(csv_path)
            index = json.loads((sdir / "index.json").read_text())
            part = rows, {label: np.load(sdir / f"{i}.npy") for i, label in enumerate(index)}
        except (ValueError, OSError) as e:
            log.warning("part %s unreadable (%s); recomputing", csv_path, e)
            return None
        self.counts["resumed"] += 1
        return part

    def save(self, unit: Unit, part: Part) -> None:
        """Write a finished unit (atomically; counted as done)."""
        rows, samples = part
        csv_path, sdir = self._paths(unit)
        labels = list(samples)
        for i, label in enumerate(labels):
            atomic_save_npy(sdir / f"{i}.npy", np.asarray(samples[label], dtype=np.float32))
        atomic_write_json(sdir / "index.json", labels)
        write_rows(csv_path, rows)  # written last: its presence marks the unit complete
        self.counts["done"] += 1
