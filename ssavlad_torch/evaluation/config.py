"""The evaluation sweep's YAML config: one dataclass per section, unknown keys are errors.

A config names datasets, encoder methods, codebook sizes K and/or PCA dimensions (the paper's
"dimension length" axis), SSA-VLAD sigmas (as multiples of the codebook's median nearest-center
distance), seeds, and the filter and robustness settings. See ``configs/quick.yaml`` for a commented
example; every key other than ``datasets`` has a default.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from ..config import from_dict, load_yaml
from ..features import SIFTConfig

__all__ = [
    "DatasetSpec",
    "CodebookSpec",
    "EncoderSpec",
    "RetrievalSpec",
    "FilterSpec",
    "RobustnessSpec",
    "ReportSpec",
    "SweepConfig",
    "load_sweep_config",
    "METHODS",
]

METHODS = ("VLAD", "RNN-VLAD", "SSA-VLAD")


@dataclass
class DatasetSpec:
    """One dataset of the sweep.

    kind: ``world`` (generated from the world ``config`` into the run folder, or reused when already
    there), ``format`` (a dataset folder in the project's format at ``path``), ``corridor`` (retrieval
    only: recall@k against frame correspondences) or ``mrclam`` (no images: odometry, landmark
    sightings and the WSN centroid from sightings; vision rows are N/A). ``train_on`` overrides
    ``codebook.train_on`` for this dataset (Corridor has no ``train`` traversal).
    """

    name: str
    kind: Literal["world", "format", "corridor", "mrclam"]
    config: str | None = None
    path: str | None = None
    seed: int | None = None
    train_on: list[str] | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("world", "format", "corridor", "mrclam"):
            raise ValueError(f"datasets.{self.name}.kind: expected world, format, corridor or mrclam, got {self.kind!r}")
        if self.kind == "world" and not self.config:
            raise ValueError(f"datasets.{self.name}: kind 'world' needs 'config' (a world YAML)")
        if self.kind != "world" and not self.path:
            raise ValueError(f"datasets.{self.name}: kind {self.kind!r} needs 'path'")


@dataclass
class CodebookSpec:
    """k-means settings. ``train_on``: the traversals whose descriptors train the vocabulary
    (unsupervised: no labels are used)."""

    train_on: list[str] = field(default_factory=lambda: ["train"])
    backend: Literal["torch", "faiss"] = "torch"
    n_iter: int = 50
    tol: float = 1e-4


@dataclass
class EncoderSpec:
    """Encoder options shared by every method (see :mod:`ssavlad_torch.encoders`)."""

    power: float | None = 0.5
    intra: bool = False
    mass: bool = False
    rnn_r: int = 3
    rnn_decay: float = 0.5
    radius: str | float = "max"
    no_sphere: Literal["drop", "nearest"] = "drop"
    pca_whiten: bool = True


@dataclass
class RetrievalSpec:
    """Retrieval and the vision fix (:meth:`~ssavlad_torch.retrieval.KeyframeDatabase.localize`)."""

    k: int = 5
    temperature: float = 0.02
    sigma0: float = 0.5
    backend: Literal["exact", "faiss"] = "exact"
    thresholds: list[float] = field(default_factory=lambda: [0.5, 2.0])
    frame_tolerance: int = 0


@dataclass
class FilterSpec:
    """EKF settings for the synthetic worlds.

    Motion noise: the dataset's Eq. 19 constants (``meta.noise.odometry.eq19``) times
    ``motion_noise_scale`` (a filter is usually tuned a little pessimistic), or explicit values.
    Vision fixes use their retrieval covariance times ``vision_r_scale``, or, when it is null, times a
    factor calibrated per encoder on the dataset's calibration traversals (``cal``: held out, with
    ground truth). WSN centroid fixes (fed at ``wsn_rate_hz``) use ``wsn_sigma^2 I`` if set, else a
    covariance calibrated on the calibration traversals (or the database traversal): their error
    covariance times their integrated autocorrelation time. ``wsn_window_offset``: compare each
    centroid with where the robot was half a window (``wsn_window / 2``) before it, from odometry
    (the beacons it counts were heard over the window), instead of the current position, which a
    moving robot has left behind by about ``v wsn_window / 2``. ``adaptive_window`` switches on
    innovation-based R scaling (:class:`~ssavlad_torch.fusion.AdaptiveNoise`) for both.
    ``wsn_bias_share``: model the centroid's time-correlated error as a Gauss-Markov bias state
    (:class:`~ssavlad_torch.fusion.GaussMarkov`) with variance ``wsn_bias_share`` times the fixes'
    error variance and correlation time ``wsn_bias_tau`` seconds; R is then ``wsn_bias_white``
    times the error covariance (not inflated). None (default): white noise with inflated R. See
    docs/fusion.md for what each model gives.
    ``max_batch``: the most trajectories one batched filter run holds (the sweep groups its units).
    """

    dt: float = 0.1
    gate: float = 0.999
    init_sigma_xy: float = 0.1
    init_sigma_theta: float = 0.05
    motion_noise_scale: float = 4.0
    motion_noise: dict[str, float] | None = None
    vision_r_scale: float | None = None
    vision_gate: float | None = 0.999
    adaptive_window: int | None = None
    wsn_window: float = 2.0
    wsn_threshold: int = 2
    wsn_min_anchors: int = 1
    wsn_weighting: Literal["none", "count", "rssi"] = "rssi"
    wsn_rate_hz: float = 1.0
    wsn_window_offset: bool = True
    wsn_bias_share: float | None = None
    wsn_bias_white: float = 1.0
    wsn_bias_tau: float = 16.0
    wsn_sigma: float | None = None
    wsn_gate: float | None = 0.999
    landmarks: bool = True
    sigma_range: float = 0.1
    sigma_bearing: float = 0.03
    landmark_gate: float | None = 0.999
    reacquire_after: int | None = 5
    max_batch: int = 2048

    def __post_init__(self) -> None:
        for key in ("wsn_bias_share", "wsn_bias_white", "wsn_bias_tau"):
            v = getattr(self, key)
            if v is not None and not (isinstance(v, (int, float)) and 0 < v < math.inf):
                raise ValueError(f"filter.{key}: expected a positive number, got {v!r}")


@dataclass
class RobustnessSpec:
    """Scenarios run for every fused method besides the nominal one: a source switched off for the
    whole run, a source going silent half way, and a fraction of outlier fixes in both sources."""

    enabled: bool = True
    outlier_rate: float = 0.2
    outlier_std: float = 5.0
    silent_after: float = 0.5


@dataclass
class ReportSpec:
    """Which point of the sweep Table 1 shows: codebook size ``table_k`` (default: the largest K)
    and SSA-VLAD sigma scale ``table_sigma`` (default: the first of ``sigmas``)."""

    table_k: int | None = None
    table_sigma: float | None = None
    cdf_k: int | None = None


@dataclass
class SweepConfig:
    name: str
    datasets: list[DatasetSpec]
    methods: list[str] = field(default_factory=lambda: list(METHODS))
    ks: list[int] = field(default_factory=lambda: [16, 32, 64])
    pca_dims: list[int] = field(default_factory=list)
    sigmas: list[float] = field(default_factory=lambda: [0.25])
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    sift: SIFTConfig = field(default_factory=SIFTConfig)
    codebook: CodebookSpec = field(default_factory=CodebookSpec)
    encoder: EncoderSpec = field(default_factory=EncoderSpec)
    retrieval: RetrievalSpec = field(default_factory=RetrievalSpec)
    filter: FilterSpec = field(default_factory=FilterSpec)
    robustness: RobustnessSpec = field(default_factory=RobustnessSpec)
    report: ReportSpec = field(default_factory=ReportSpec)
    cache_dir: str | None = None
    workers: int | None = None
    base_dir: str = "."

    def __post_init__(self) -> None:
        bad = [m for m in self.methods if m not in METHODS]
        if bad:
            raise ValueError(f"methods: unknown {bad}; allowed: {list(METHODS)}")
        if not self.datasets:
            raise ValueError("datasets: at least one dataset is needed")
        names = [d.name for d in self.datasets]
        if len(set(names)) != len(names):
            raise ValueError(f"datasets: names must be unique, got {names}")
        if not self.ks or any(k < 1 for k in self.ks):
            raise ValueError(f"ks: expected positive codebook sizes, got {self.ks}")
        if any(s <= 0 for s in self.sigmas) or not self.sigmas:
            raise ValueError(f"sigmas: expected positive sigma scales, got {self.sigmas}")
        if not self.seeds:
            raise ValueError("seeds: at least one seed is needed")

    def resolve(self, p: str | None) -> Path | None:
        """A config path, relative to the config file's folder's parent project (``base_dir``)."""
        if p is None:
            return None
        q = Path(os.path.expandvars(os.path.expanduser(p)))
        return q if q.is_absolute() else Path(self.base_dir) / q

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


_SECTIONS = {
    "sift": SIFTConfig, "codebook": CodebookSpec, "encoder": EncoderSpec, "retrieval": RetrievalSpec,
    "filter": FilterSpec, "robustness": RobustnessSpec, "report": ReportSpec,
}


def sweep_config_from_dict(data: dict[str, Any], *, base_dir: str | os.PathLike = ".") -> SweepConfig:
    data = dict(data)
    top = {f.name for f in dataclasses.fields(SweepConfig)} - {"base_dir"}
    unknown = sorted(set(data) - top)
    if unknown:
        raise ValueError(f"unknown top-level key(s) {unknown}; allowed: {sorted(top)}")
    if "name" not in data or "datasets" not in data:
        raise ValueError("a sweep config needs 'name' and 'datasets'")
    ds = data.pop("datasets")
    if not isinstance(ds, list):
        raise ValueError("datasets: expected a list of mappings")
    kw: dict[str, Any] = {"datasets": [from_dict(DatasetSpec, d, f"datasets[{i}]") for i, d in enumerate(ds)]}
    for name, cls in _SECTIONS.items():
        if name in data:
            kw[name] = from_dict(cls, data.pop(name), name)
    return SweepConfig(**kw, **data, base_dir=str(base_dir))


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """``KEY=VALUE`` overrides of a config mapping, e.g. ``filter.wsn_window=3`` or
    ``name=quick_w3``. The value is parsed as YAML (``null``, numbers, ``[16, 32]``); dotted keys
    go into sections, which are created if absent. Returns a new mapping."""
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in data.items()}
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ValueError(f"override {item!r}: expected KEY=VALUE, e.g. filter.wsn_window=3")
        *path, leaf = key.split(".")
        node = out
        for part in path:
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise ValueError(f"override {item!r}: {part!r} is not a section")
            node = nxt
        node[leaf] = yaml.safe_load(raw)
    return out


def load_sweep_config(path: str | os.PathLike, *, base_dir: str | os.PathLike | None = None,
                      overrides: list[str] | None = None) -> SweepConfig:
    """Read a sweep YAML, with optional ``KEY=VALUE`` overrides (:func:`apply_overrides`). Relative
    paths inside it resolve against ``base_dir`` (default: the current folder, i.e. the project root
    the README's commands run from)."""
    data = apply_overrides(load_yaml(path), list(overrides or []))
    return sweep_config_from_dict(data, base_dir=base_dir if base_dir is not None else os.getcwd())
