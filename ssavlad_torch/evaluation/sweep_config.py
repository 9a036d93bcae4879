"""The evaluation sweep's config: nested dataclasses read by the one loader of :mod:`ssavlad_torch.config`.

A config names datasets, encoder methods, codebook sizes K and/or PCA dimensions (the paper's
"dimension length" axis), SSA-VLAD sigma scales (multiples of the codebook's median
nearest-center distance), seeds, and the filter and robustness settings. See
``configs/quick.yaml`` for a commented example; every key other than ``name`` and ``datasets`` has
a default. Unknown keys and wrong types are errors naming the key's full path; relative paths
resolve against the config file's folder.
"""

from __future__ import annotations

import dataclasses
import math
import os
import warnings
from dataclasses import dataclass, field
from typing import Any, Literal

from ..config import ConfigError, ConfigPath, load_config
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
    "sweep_config_from_dict",
    "METHODS",
    "KINDS",
]

METHODS = ("VLAD", "RNN-VLAD", "SSA-VLAD")
KINDS = ("world", "format", "corridor", "mrclam", "radio")


@dataclass
class DatasetSpec:
    """One dataset of the sweep.

    kind: ``world`` (generated from the world ``config`` into the run folder, or reused when already
    there), ``format`` (a dataset folder in the project's format at ``path``), ``corridor`` (retrieval
    only: recall@k against frame correspondences) or ``mrclam`` (no images: odometry, landmark
    sightings and the WSN centroid from sightings; vision rows are N/A). ``train_on`` overrides
    ``codebook.train_on`` for this dataset (Corridor has no ``train`` traversal).

    ``radio`` (:mod:`.kind_radio`): a radio recording of ``format`` ``ble_flat`` / ``ble_tracks`` /
    ``librsf``; everything is fitted on the ``calibrate`` files and measured on the ``evaluate``
    files. A file in both lists is split in time: its first ``split`` fraction of fixes calibrates,
    the rest evaluates. ``config``: an optional YAML of :class:`.kind_radio.RadioSpec`.
    """

    name: str
    kind: Literal["world", "format", "corridor", "mrclam", "radio"]
    config: ConfigPath | None = None
    path: ConfigPath | None = None
    seed: int | None = None
    train_on: list[str] | None = None
    format: Literal["ble_flat", "ble_tracks", "librsf"] | None = None
    calibrate: list[ConfigPath] | None = None
    evaluate: list[ConfigPath] | None = None
    split: float = 0.5

    def __post_init__(self) -> None:
        if self.kind == "radio":
            if not (self.format and self.calibrate and self.evaluate):
                raise ValueError(f"{self.name}: kind 'radio' needs 'format', 'calibrate' and 'evaluate'")
            if not 0.0 < self.split < 1.0:
                raise ValueError(f"{self.name}: split: expected a fraction in (0, 1), got {self.split}")
            return
        if self.kind == "world" and not self.config:
            raise ValueError(f"{self.name}: kind 'world' needs 'config' (a world YAML)")
        if self.kind != "world" and not self.path:
            raise ValueError(f"{self.name}: kind {self.kind!r} needs 'path'")


QUERY_TRAVERSAL = "query"


@dataclass
class CodebookSpec:
    """k-means settings. ``train_on``: the traversals whose descriptors train the vocabulary
    (unsupervised: no labels are used); a Corridor dataset uses ``[db]`` (its map) while this is left
    at its default. The protocol is map-only: a traversal named ``query`` may be in ``train_on``
    (codebook and PCA fitted on the test queries, which no user can do) only with
    ``transductive: true``, and such rows are never the headline."""

    train_on: list[str] = field(default_factory=lambda: ["train"])
    transductive: bool = False
    backend: Literal["torch", "faiss"] = "torch"
    n_iter: int = 50
    tol: float = 1e-4


@dataclass
class RnnReading:
    """One reading of the paper's RNN-VLAD: the ``r`` nearest centers with weights ``decay**rank``
    (``decay: 1``: equal weights, the hard-assignment reading)."""

    r: int
    decay: float

    def __post_init__(self) -> None:
        if self.r < 1 or not 0 < self.decay <= 1:
            raise ValueError(f"rnn_readings: expected r >= 1 and 0 < decay <= 1, got r={self.r}, "
                             f"decay={self.decay}")


@dataclass
class EncoderSpec:
    """Encoder options shared by every method (see :mod:`ssavlad_torch.encoders`).
    ``rnn_readings``: extra RNN-VLAD readings run beside ``rnn_r`` / ``rnn_decay`` on the world
    datasets; their rows' method is e.g. ``RNN-VLAD r=2 decay=0.5``."""

    power: float | None = 0.5
    intra: bool = False
    mass: bool = False
    rnn_r: int = 3
    rnn_decay: float = 0.5
    rnn_readings: list[RnnReading] = field(default_factory=list)
    radius: Literal["max"] | float = "max"
    no_sphere: Literal["drop", "nearest"] = "drop"
    pca_whiten: bool = True
    pca_reg: float = 0.0          # whitening eigenvalue regularisation (encoders.fit_pca's reg)
    # corridor: "map-split" also reports SSA-VLAD at the sigma scale of sigma_scales that the map
    # traversal alone picks (evaluation.map_split.map_split_sigma), as scenario retrieval-sigma-map;
    # "spread" at the scale where the map descriptors' mean weight perplexity is sigma_spread
    # (encoders.sigma_spread.spread_sigma_scale), as scenario retrieval-sigma-spread
    sigma_rule: Literal["fixed", "map-split", "spread"] = "fixed"
    sigma_spread: float = 3.0     # the spread rule's target: centers a descriptor's weight covers
    residual_norm: bool = False   # each residual x - c scaled to unit length (Delhumeau et al. 2013)
    power_after_intra: bool = False  # the signed power after the intra normalisation, not before

    def __post_init__(self) -> None:
        if not self.sigma_spread >= 1:
            raise ValueError(f"sigma_spread: expected a number of centers >= 1, got {self.sigma_spread}")

    def flat_options(self) -> dict[str, Any]:
        """The settings :func:`~ssavlad_torch.encoders.encoder_options` takes (every method's)."""
        return {"power": self.power, "intra": self.intra, "mass": self.mass, "rnn_r": self.rnn_r,
                "rnn_decay": self.rnn_decay, "radius": self.radius, "no_sphere": self.no_sphere,
                "residual_norm": self.residual_norm, "power_after_intra": self.power_after_intra}


@dataclass
class RetrievalSpec:
    """Retrieval and the vision fix (:meth:`~ssavlad_torch.retrieval.KeyframeDatabase.localize`)."""

    k: int = 5
    temperature: float = 0.02
    sigma0: float = 0.25          # chosen on the tuning worlds by docs/results.md's written rule (was 0.5)
    backend: Literal["exact", "faiss"] = "exact"
    thresholds: list[float] = field(default_factory=lambda: [0.5, 2.0])
    frame_tolerance: int = 0
    rerank_k: int = 0             # corridor: spatially verify the top-k (0: off), ssavlad_torch.rerank
    seq_length: int = 0           # corridor: SeqSLAM window L in frames (0: off), ssavlad_torch.sequence
    seq_velocities: list[float] = field(default_factory=lambda: [0.8, 1.0, 1.25])
    # corridor re-ranking: the model, "fundamental" / "homography" / "similarity" (RANSAC inliers of
    # sparse DoG matches, ssavlad_torch.rerank.RerankConfig: threshold in px, mutual nearest
    # neighbours) or "dense-grid" (the dense descriptor grids compared cell by cell within a shift of
    # rerank_radius px, ssavlad_torch.rerank_dense; needs sift.detector dense); and the re-sort:
    # "inliers" by the verification score alone (inliers, or the dense score), or "map-split"
    # (retrieval score fused with the inliers, the weight fitted on map pseudo-queries,
    # evaluation.map_split; RANSAC models only)
    rerank_model: Literal["fundamental", "homography", "similarity", "dense-grid"] = "fundamental"
    rerank_threshold: float = 1.0
    rerank_mutual: bool = False
    rerank_fusion: Literal["inliers", "map-split"] = "inliers"
    rerank_radius: float = 16.0   # dense-grid: fixed a priori (docs/results.md, "Dense spatial re-ranking")

    def __post_init__(self) -> None:
        if self.rerank_model == "dense-grid" and self.rerank_fusion == "map-split":
            raise ValueError("rerank_fusion: 'map-split' fits a weight of the RANSAC inliers; the "
                             "'dense-grid' model re-sorts by its score alone (rerank_fusion: inliers)")
        if not 0 <= self.rerank_radius < math.inf:
            raise ValueError(f"rerank_radius: expected a shift >= 0 px, got {self.rerank_radius}")


@dataclass
class InitSpec:
    """Initial pose uncertainty (the pose itself is the ground truth at the grid start)."""

    sigma_xy: float = 0.1      # m
    sigma_theta: float = 0.05  # rad


@dataclass
class MotionSpec:
    """Motion noise: the dataset's Eq. 19 constants (``meta.noise.odometry.eq19``) times
    ``noise_scale`` (a filter is usually tuned a little pessimistic), or explicit ``noise`` values
    (float keyword arguments of :class:`~ssavlad_torch.motion.DiffDrive`); plus the velocity
    model's control-space noise per grid step, ``alpha = (a1, a2, a3, a4)`` (DiffDrive's
    ``alpha``; not scaled by ``noise_scale``; ``--set filter.motion.alpha=[a1,a2,a3,a4]``). The
    default, all zero, is the Eq. 19 model alone."""

    noise_scale: float = 2.0      # chosen on the tuning worlds by docs/results.md's written rule (was 4)
    noise: dict[str, float] | None = None
    alpha: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if not all(a >= 0 and math.isfinite(a) for a in self.alpha):
            raise ValueError(f"alpha: expected four finite values >= 0 (a1, a2, a3, a4), "
                             f"got {list(self.alpha)}")
        if self.noise and "alpha" in self.noise:
            raise ValueError("noise: 'alpha' is not a float noise term; set motion.alpha = [a1, a2, a3, a4]")


@dataclass
class VisionFilterSpec:
    """The vision fix in the filter: its retrieval covariance times ``r_scale``, or, when null,
    times a factor calibrated per encoder on the dataset's calibration traversals (``cal``: held
    out, with ground truth; :func:`~ssavlad_torch.retrieval.calibrate_fix_scale`)."""

    r_scale: float | None = None
    gate: float | None = 0.999


@dataclass
class BiasSpec:
    """The centroid's time-correlated error as a Gauss-Markov bias state
    (:class:`~ssavlad_torch.fusion.GaussMarkov`): variance ``share`` times the fixes' error
    variance, correlation time ``tau`` seconds; R is then ``white`` times the error covariance (not
    inflated). ``share: null`` (default): off, white noise with an inflated R."""

    share: float | None = None
    white: float = 1.0
    tau: float = 16.0

    def __post_init__(self) -> None:
        for key in ("share", "white", "tau"):
            v = getattr(self, key)
            if v is not None and not 0 < v < math.inf:
                raise ValueError(f"{key}: expected a positive number, got {v!r}")


@dataclass
class WsnFilterSpec:
    """The WSN centroid fix (Eq. 7) in the filter, fed at ``rate_hz``.

    Connectivity: an anchor is connected when heard at least ``threshold`` times in the last
    ``window`` seconds. R: ``sigma^2 I`` if set, else calibrated on the calibration traversals (or
    the database traversal): the fixes' error covariance times their integrated autocorrelation
    time (:func:`~ssavlad_torch.wsn.calibrate_fix_covariance`). ``window_offset``: compare each
    centroid with where the robot was half a window before it, from odometry (the beacons it counts
    were heard over the window), not with the current position, which a moving robot has left
    behind by about ``v window / 2``.
    """

    window: float = 2.0
    threshold: int = 2
    min_anchors: int = 1
    weighting: Literal["none", "count", "rssi"] = "rssi"
    rate_hz: float = 1.0
    window_offset: bool = True
    sigma: float | None = None
    gate: float | None = 0.999
    bias: BiasSpec = field(default_factory=BiasSpec)


@dataclass
class LandmarkFilterSpec:
    """Landmark sightings in EKF-SLAM (landmarks unknown, initialised on first sighting).

    ``model``: ``pose`` (the paper's Eq. 20: position in the robot frame and relative orientation),
    ``range_bearing``, or ``auto`` (Eq. 20 where the data gives relative orientations, else
    range-bearing). Each sigma (range m, bearing rad, relative orientation rad) left null is
    calibrated on the calibration traversals (:mod:`.kind_world_landmarks`)."""

    enabled: bool = True
    model: Literal["auto", "pose", "range_bearing"] = "auto"
    sigma_range: float | None = None
    sigma_bearing: float | None = None
    sigma_rel_theta: float | None = None
    gate: float | None = 0.999


@dataclass
class FilterSpec:
    """EKF settings for the synthetic worlds, one section per source.

    ``adaptive_window`` switches on innovation-based R scaling
    (:class:`~ssavlad_torch.fusion.AdaptiveNoise`) for the vision and WSN fixes;
    ``reacquire_after`` the heading-loss re-acquisition (:class:`~ssavlad_torch.fusion.Reacquire`);
    ``max_batch`` is the most trajectories one batched filter run holds (the sweep groups its units).
    See docs/fusion.md for what each model gives.
    """

    dt: float = 0.1
    init: InitSpec = field(default_factory=InitSpec)
    motion: MotionSpec = field(default_factory=MotionSpec)
    vision: VisionFilterSpec = field(default_factory=VisionFilterSpec)
    wsn: WsnFilterSpec = field(default_factory=WsnFilterSpec)
    landmarks: LandmarkFilterSpec = field(default_factory=LandmarkFilterSpec)
    adaptive_window: int | None = None
    reacquire_after: int | None = 5
    max_batch: int = 2048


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
    and SSA-VLAD sigma scale ``table_sigma`` (default: the first of ``sigma_scales``); the bootstrap
    intervals at that point (:mod:`.kind_world_intervals`)."""

    table_k: int | None = None
    table_sigma: float | None = None
    cdf_k: int | None = None
    bootstrap: int = 1000          # bootstrap replicates of the intervals (0: none), .kind_world_intervals
    bootstrap_block: int = 100     # grid steps per resampled block of the position errors


@dataclass
class SweepConfig:
    """The whole sweep. ``sigma_scales``: SSA-VLAD sigma as multiples of the codebook's median
    nearest-center distance (``sigmas`` is its deprecated old name)."""

    name: str
    datasets: list[DatasetSpec]
    methods: list[str] = field(default_factory=lambda: list(METHODS))
    ks: list[int] = field(default_factory=lambda: [16, 32, 64])
    pca_dims: list[int] = field(default_factory=list)
    sigma_scales: list[float] = field(default_factory=lambda: [0.25])
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    sift: SIFTConfig = field(default_factory=SIFTConfig)
    codebook: CodebookSpec = field(default_factory=CodebookSpec)
    encoder: EncoderSpec = field(default_factory=EncoderSpec)
    retrieval: RetrievalSpec = field(default_factory=RetrievalSpec)
    filter: FilterSpec = field(default_factory=FilterSpec)
    robustness: RobustnessSpec = field(default_factory=RobustnessSpec)
    report: ReportSpec = field(default_factory=ReportSpec)
    cache_dir: ConfigPath | None = None
    workers: int | None = None

    def __post_init__(self) -> None:
        bad = [m for m in self.methods if m not in METHODS]
        if bad:
            raise ValueError(f"methods: unknown {bad}; allowed: {list(METHODS)}")
        for key in ("datasets", "methods", "ks", "sigma_scales", "seeds"):
            if not getattr(self, key):
                raise ValueError(f"{key}: the list is empty; at least one entry is needed")
        names = [d.name for d in self.datasets]
        if len(set(names)) != len(names):
            raise ValueError(f"datasets: names must be unique, got {names}")
        if any(k < 1 for k in self.ks):
            raise ValueError(f"ks: expected positive codebook sizes, got {self.ks}")
        if any(s <= 0 for s in self.sigma_scales):
            raise ValueError(f"sigma_scales: expected positive sigma scales, got {self.sigma_scales}")
        r = self.retrieval
        if r.rerank_k > 0 and r.rerank_model == "dense-grid" and (self.sift.detector != "dense"
                                                                   or self.sift.max_keypoints):
            raise ValueError("retrieval.rerank_model: 'dense-grid' compares the dense descriptor grids; "
                             "it needs sift.detector: dense and sift.max_keypoints: 0 (the full grid)")
        for i, d in enumerate(self.datasets):
            key = f"datasets.{i}.train_on" if d.train_on else "codebook.train_on"
            if QUERY_TRAVERSAL in (d.train_on or self.codebook.train_on) and not self.codebook.transductive:
                raise ValueError(f"{key}: {d.name!r} would train the codebook/PCA on its '{QUERY_TRAVERSAL}' "
                                 f"traversal; the protocol is map-only (set codebook.transductive: true to "
                                 f"allow it, never as the headline)")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _deprecated_aliases(data: dict[str, Any]) -> dict[str, Any]:
    """Old key names, accepted with a warning."""
    data = dict(data)
    if "sigmas" in data:
        if "sigma_scales" in data:
            raise ConfigError("sigmas: deprecated alias of sigma_scales; give only sigma_scales")
        warnings.warn("config key 'sigmas' is deprecated: it is a scale, use 'sigma_scales'",
                      DeprecationWarning, stacklevel=3)
        data["sigma_scales"] = data.pop("sigmas")
    return data


def sweep_config_from_dict(data: dict[str, Any], *, base_dir: str | os.PathLike | None = None) -> SweepConfig:
    """A :class:`SweepConfig` from a parsed mapping; relative paths resolve against ``base_dir``
    (default: the current folder)."""
    return load_config(SweepConfig, data=_deprecated_aliases(data), base_dir=base_dir)


def load_sweep_config(path: str | os.PathLike, *, overrides: list[str] | None = None) -> SweepConfig:
    """Read a sweep YAML with optional ``KEY=VALUE`` overrides
    (:func:`~ssavlad_torch.config.apply_overrides`). Relative paths inside it resolve against the
    file's folder."""
    return load_config(SweepConfig, path, overrides=overrides, transform=_deprecated_aliases)
