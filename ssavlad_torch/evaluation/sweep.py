"""The evaluation sweep, run by ``ssavlad eval`` (paper section 3): datasets x methods x codebook size /
PCA dimension x sigma scale x seed, through SIFT, encoding, retrieval, the WSN centroid and the batched
EKF, into tidy results, Table 1, Figs 1-4, sigma curves, CDFs and a manifest.

Each dataset kind has its runner, which splits the work into units (:mod:`.parts`):

- ``world`` / ``format`` (:mod:`.kind_world`): baselines, and one unit per (K, seed) whose vision
  stage runs alone and whose filter jobs share batched EKF runs;
- ``corridor`` (:mod:`.kind_corridor`): retrieval rows only;
- ``mrclam`` (:mod:`.kind_mrclam`): the real-robot EKF variants, vision rows N/A.

A runner has ``units()``, ``run(pending)`` (yielding each finished unit's part) and
``collect(parts)``. The one resume mechanism: every unit's part is written atomically when it is
done, and an interrupted sweep re-run with the same config loads the parts already written.
"""

from __future__ import annotations

import os
import platform
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .. import __version__
from .._io import atomic_write_json, stable_hash
from ..datasets.types import Dataset
from .kind_corridor import CorridorRunner
from .kind_mrclam import MrclamRunner
from .kind_radio import RadioRunner
from .kind_world import WorldRunner
from .kind_world_filter import SCENARIOS
from .parts import PartStore
from .report import write_report
from .results import Row, write_rows
from .run_folder import guarded_run_folder, remove_stale_outputs
from .sweep_config import DatasetSpec, SweepConfig

__all__ = ["run_sweep", "validate_inputs", "SCENARIOS", "RUNNERS"]

RUNNERS = {"world": WorldRunner, "format": WorldRunner, "corridor": CorridorRunner, "mrclam": MrclamRunner,
           "radio": RadioRunner}


class _Timer:
    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    def add(self, key: str, t0: float) -> None:
        self.seconds[key] = self.seconds.get(key, 0.0) + time.perf_counter() - t0


# -- helpers ----------------------------------------------------------------------------------------
def _git_revision() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).resolve().parent)
        dirty = subprocess.run(["git", "status", "--porcelain"], capture_output=True, text=True, timeout=5,
                               cwd=Path(__file__).resolve().parent).stdout.strip()
        return out.stdout.strip() + ("+dirty" if dirty else "") if out.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def _versions() -> dict[str, str]:
    import cv2
    import faiss

    return {"ssavlad_torch": __version__, "torch": torch.__version__, "numpy": np.__version__,
            "opencv": cv2.__version__, "faiss": getattr(faiss, "__version__", "?"),
            "python": platform.python_version()}


# -- the sweep --------------------------------------------------------------------------------------
def run_sweep(cfg: SweepConfig, out_dir: str | os.PathLike, *, progress: bool = True,
              force: bool = False) -> dict[str, Any]:
    """Run the sweep into ``out_dir``; returns the manifest. Existing parts are reused unless ``force``.

    The folder is held for the run (:mod:`.run_folder`): locked, refused if it holds a run of
    another config (unless ``force``), cleaned of a killed run's temporaries and of an earlier
    run's outputs that this run does not write."""
    t_start = time.perf_counter()
    validate_inputs(cfg)
    config_hash = stable_hash({k: v for k, v in cfg.to_dict().items() if k != "workers"})
    with guarded_run_folder(out_dir, config_hash, force=force) as out:
        return _run(cfg, out, progress, force, t_start)


def _run(cfg: SweepConfig, out: Path, progress: bool, force: bool, t_start: float) -> dict[str, Any]:
    """The sweep inside its held run folder."""
    store = PartStore(out / "parts", force=force)
    cache = Path(cfg.cache_dir) if cfg.cache_dir else out / "cache"
    timer = _Timer()
    all_rows: list[Row] = []
    kinds: dict[str, str] = {}
    cdf: dict[str, dict[str, np.ndarray]] = {}
    calibration: dict[str, dict] = {}
    for spec in cfg.datasets:
        kinds[spec.name] = spec.kind
        t0 = time.perf_counter()
        ds = _load_dataset(spec, cache, progress)
        if ds is not None:
            timer.add("dataset (render / load)", t0)
        runner = RUNNERS[spec.kind](spec, ds, cfg, cache, timer, progress, _unit_config(cfg))
        parts = {u: store.load(u) for u in runner.units()}
        for u, part in runner.run([u for u, p in parts.items() if p is None]):
            store.save(u, part)
            parts[u] = part
        rows, cdf[spec.name] = runner.collect(parts)
        all_rows += rows
        if runner.calibration:
            calibration[spec.name] = runner.calibration
    t0 = time.perf_counter()
    write_rows(out / "results.csv", all_rows)
    table_k = cfg.report.table_k or max(cfg.ks)
    table_sigma = cfg.report.table_sigma if cfg.report.table_sigma is not None else cfg.sigma_scales[0]
    files = write_report(all_rows, out, kinds=kinds, methods=cfg.methods, table_k=table_k,
                         table_sigma=table_sigma, cdf_samples={k: v for k, v in cdf.items() if v},
                         progress=progress)
    timer.add("report", t0)
    manifest = {
        "config": cfg.to_dict(), "seeds": cfg.seeds, "versions": _versions(), "git_revision": _git_revision(),
        "timings_s": {k: round(v, 3) for k, v in timer.seconds.items()},
        "total_s": round(time.perf_counter() - t_start, 3), "units": store.counts,
        "outputs": sorted(str(p.relative_to(out)) for p in files) + ["results.csv"],
        "rows": len(all_rows), "threads": torch.get_num_threads(), "calibration": calibration,
    }
    remove_stale_outputs(out, manifest["outputs"])
    atomic_write_json(out / "manifest.json", manifest)
    return manifest


def _unit_config(cfg: SweepConfig) -> dict:
    """The parts of the config a unit's numbers depend on (datasets are keyed by their fingerprint)."""
    d = cfg.to_dict()
    for k in ("name", "datasets", "ks", "seeds", "report", "cache_dir", "workers"):
        d.pop(k, None)
    return {**d, "version": __version__}


def _load_dataset(spec: DatasetSpec, cache: Path, progress: bool) -> Dataset | None:
    """The dataset of a spec (a world is generated into the cache, or reused); None for ``mrclam``,
    whose experiment reads its folder itself."""
    if spec.kind == "world":
        from ..sim import ensure_world

        return ensure_world(Path(spec.config), cache / "worlds" / spec.name, seed=spec.seed,
                            progress=progress)
    if spec.kind == "corridor":
        from ..datasets import load_corridor

        return load_corridor(Path(spec.path))
    if spec.kind in ("mrclam", "radio"):
        return None
    from ..datasets import load_dataset

    return load_dataset(Path(spec.path))


def validate_inputs(cfg: SweepConfig) -> None:
    """Check what the sweep will read before any work starts: every world config parses, every
    dataset folder exists (a :class:`~ssavlad_torch.config.ConfigError` naming the dataset)."""
    from ..config import ConfigError, load_config
    from ..sim import load_world_config

    for i, spec in enumerate(cfg.datasets):
        if spec.kind == "world":
            try:
                load_world_config(spec.config)
            except ValueError as e:
                raise ConfigError(f"datasets.{i} ({spec.name}): world config {e}") from None
            continue
        if spec.kind == "mrclam" and spec.config:
            from .mrclam import MrclamConfig

            load_config(MrclamConfig, spec.config)  # errors name the file and key
        if spec.kind == "radio":
            for key in ("calibrate", "evaluate"):
                for j, f in enumerate(getattr(spec, key)):
                    if not Path(f).is_file():
                        raise ConfigError(f"datasets.{i}.{key}.{j} ({spec.name}): no such file: {f}")
            continue
        if not Path(spec.path).is_dir():
            raise ConfigError(f"datasets.{i}.path ({spec.name}): no such folder: {spec.path}")
