"""Sweep, kind ``mrclam``: a real robot log without images (UTIAS MRCLAM): one unit running the
EKF / WSN-centroid variants of :mod:`ssavlad_torch.evaluation.mrclam` with their Dataset6-tuned
defaults, or the MRCLAM config YAML the dataset entry's ``config`` names; the vision rows are N/A.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, Iterator

import numpy as np

from .. import __version__
from ..config import load_config, to_plain
from .mrclam import MrclamConfig, evaluate_mrclam
from .parts import Part, Unit
from .results import Row
from .sweep_config import DatasetSpec, SweepConfig

__all__ = ["MrclamRunner", "VARIANT_LABELS"]

VARIANT_LABELS = {
    "dead_reckoning": "dead-reckoning", "ekf_range_bearing": "EKF range-bearing (landmarks)",
    "centroid": "WSN centroid alone", "ekf_centroid": "WSN-only (EKF + centroid)",
    "ekf_both": "EKF range-bearing + centroid", "centroid_range_gated": "WSN centroid alone, range-gated",
    "ekf_centroid_range_gated": "WSN-only, range-gated", "ekf_both_range_gated": "EKF both, range-gated",
    "ekf_slam": "EKF-SLAM, a map per robot", "ekf_slam_fused": "EKF-SLAM, per-robot maps fused",
    "ekf_slam_shared": "EKF-SLAM, one shared map",
    "ekf_range_bearing_smoothed": "EKF range-bearing, RTS-smoothed (offline)",
    "ekf_range_bearing_coop": "EKF range-bearing + robot sightings (one joint state)",
    "ekf_slam_shared_coop": "EKF-SLAM, one shared map + robot sightings",
}


class MrclamRunner:
    """The one unit of an MRCLAM dataset."""

    def __init__(self, spec: DatasetSpec, ds: Any, cfg: SweepConfig, cache: Any, timer: Any, progress: bool,
                 unit_config: dict) -> None:
        self.spec, self.cfg, self.timer, self.progress = spec, cfg, timer, progress
        self.calibration: dict = {}
        self.descriptor_dim = 0
        # The experiment's own config: the Dataset6-tuned defaults, or the YAML the entry's ``config`` names.
        self.mrclam = load_config(MrclamConfig, spec.config) if spec.config else MrclamConfig()
        self.unit = Unit.make(spec.name, "mrclam", dataclasses.asdict(spec), to_plain(self.mrclam),
                              cfg.seeds[0], __version__)

    def units(self) -> list[Unit]:
        return [self.unit]

    def run(self, pending: list[Unit]) -> Iterator[tuple[Unit, Part]]:
        if not pending:
            return
        t0 = time.perf_counter()
        res = evaluate_mrclam(self.spec.path, self.mrclam, progress=self.progress)
        rows = []
        for v, entry in res["variants"].items():
            for k, val in entry["overall"].items():
                if k != "n":
                    rows.append(Row(self.spec.name, VARIANT_LABELS.get(v, v), "-", 0, 0, math.nan,
                                    self.cfg.seeds[0], f"pos_{k}", float(val)))
            for k, val in entry.get("landmarks", {}).items():  # EKF-SLAM: Table 1's feature error
                if k in ("mean", "rmse", "median", "std", "max"):
                    rows.append(Row(self.spec.name, VARIANT_LABELS.get(v, v), "-", 0, 0, math.nan,
                                    self.cfg.seeds[0], f"feat_{k}", float(val)))
        self.timer.add("mrclam", t0)
        yield self.unit, (rows, {})

    def collect(self, parts: dict[Unit, Part]) -> tuple[list[Row], dict[str, np.ndarray]]:
        return list(parts[self.unit][0]), {}
