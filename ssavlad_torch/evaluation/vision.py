"""The vision half of the sweep: features -> codebook -> encodings (all methods, all sigmas, one
distance pass per K) -> PCA -> retrieval. Features and codebooks are cached on disk, keyed by a hash
of everything they depend on.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .._io import stable_hash
from ..codebook import Codebook, CodebookFileError, train_codebook
from ..datasets.types import Dataset, Frames
from ..encoders import Hard, Ranked, Sphere, encode_multi, fit_pca
from ..features import FeatureCache, FeatureSet, SIFTConfig, extract_folder, pad_descriptors
from .config import CodebookSpec, EncoderSpec

__all__ = ["Variant", "ImageSet", "load_features", "cached_codebook", "encode_variants", "project_pca"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Variant:
    """One encoder setting of the sweep: ``method`` with, for SSA-VLAD, its ``sigma`` scale."""

    method: str
    sigma: float | None = None

    @property
    def label(self) -> str:
        return self.method if self.sigma is None else f"{self.method} (sigma {self.sigma:g}x)"


@dataclass
class ImageSet:
    """One run's frames and their descriptors.

    :meth:`buckets` pads them in groups of similar keypoint counts, once: every codebook of a sweep
    encodes the same padded groups (about the descriptors' own size again in memory).
    """

    name: str
    frames: Frames
    features: FeatureSet
    _buckets: dict = field(default_factory=dict, repr=False, compare=False)

    def buckets(self, size: int = 32) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """Images grouped by keypoint count, ``size`` at a time, each group padded to its own
        longest: a list of (image indices (G,), x (G, N, D), mask (G, N))."""
        if size not in self._buckets:
            descs = self.features.descriptors
            dim = descs[0].shape[1] if len(descs) else 128
            order = np.argsort([len(d) for d in descs], kind="stable")
            groups = []
            for g0 in range(0, len(order), size):
                idx = order[g0 : g0 + size]
                x, mask = pad_descriptors([descs[i] for i in idx], dim=dim)
                groups.append((torch.from_numpy(idx), x, mask))
            self._buckets[size] = groups
        return self._buckets[size]


def load_features(
    dataset: Dataset,
    sift: SIFTConfig,
    *,
    cache_dir: str | os.PathLike,
    workers: int | None = None,
    progress: bool = True,
) -> dict[str, ImageSet]:
    """SIFT of every robot's frames (cached), keyed by robot name. A frame whose image cannot be read
    is an error naming the file: dataset images are expected to be readable."""
    cache = FeatureCache(Path(cache_dir) / "features")
    out = {}
    for r in dataset.robots:
        if r.frames is None or len(r.frames) == 0:
            continue
        fs = extract_folder(r.frames.image, sift, cache=cache, num_workers=workers, progress=progress,
                            desc=f"SIFT {dataset.name}/{r.name}")
        out[r.name] = ImageSet(r.name, r.frames, fs)
    return out


def cached_codebook(
    descriptors: np.ndarray,
    k: int,
    seed: int,
    spec: CodebookSpec,
    *,
    cache_dir: str | os.PathLike,
    key: dict,
    feature_type: str,
) -> Codebook:
    """Train (or load from the cache) a codebook; ``key`` names what the descriptors depend on."""
    h = stable_hash(key, k, seed, spec.backend, spec.n_iter, spec.tol, n=20)
    path = Path(cache_dir) / "codebooks" / f"K{k}_seed{seed}_{h}.pt"
    if path.exists():
        try:
            return Codebook.load(path, expected_dim=descriptors.shape[1])
        except CodebookFileError as e:
            log.warning("codebook cache entry unusable (%s); retraining", e)
    cb = train_codebook(descriptors, k, seed=seed, backend=spec.backend, n_iter=spec.n_iter, tol=spec.tol,
                        feature_type=feature_type, train_files_hash=h)
    cb.save(path)
    return cb


def encode_variants(
    codebook: Codebook, sets: dict[str, ImageSet], variants: list[Variant], spec: EncoderSpec, *, bucket: int = 32
) -> dict[Variant, dict[str, torch.Tensor]]:
    """Encode every image set with every variant; the distances to the K centers are computed once
    per chunk for all variants (each SSA-VLAD sigma only reweights).

    Returns:
        variant -> set name -> (B, K*D) float32 descriptors (zero rows for images without features).
    """
    med = float(codebook.stats["nn_dist_median"])
    radii = codebook.radius(spec.radius if spec.radius == "max" else float(spec.radius))
    rules = []
    for v in variants:
        if v.method == "VLAD":
            rules.append(Hard())
        elif v.method == "RNN-VLAD":
            rules.append(Ranked(spec.rnn_r, spec.rnn_decay))
        else:
            rules.append(Sphere(radii, float(v.sigma) * med, spec.no_sphere))
    out: dict[Variant, dict[str, torch.Tensor]] = {v: {} for v in variants}
    centers = codebook.centers.float()
    for name, s in sets.items():
        # Images differ a lot in keypoint count: encode them in groups of similar counts, each
        # padded to its own longest, instead of padding all to the global longest.
        res = {v: torch.zeros(len(s.frames), codebook.K * codebook.D) for v in variants}
        for idx, x, mask in s.buckets(bucket):
            if x.shape[-1] != codebook.D:
                raise ValueError(f"{name}: descriptors have D={x.shape[-1]}, the codebook D={codebook.D}")
            encs = encode_multi(x, mask, centers, rules, power=spec.power, intra=spec.intra, mass=spec.mass, l2=True)
            for v, e in zip(variants, encs):
                res[v][idx] = e.vlad
        for v in variants:
            out[v][name] = res[v]
    return out


def project_pca(
    vectors: dict[str, torch.Tensor], train_names: list[str], dim: int, *, whiten: bool = True
) -> dict[str, torch.Tensor]:
    """Fit PCA (whitened) on the training sets' vectors and project every set to ``dim``, then L2;
    zero rows (images without features) stay zero."""
    train = torch.cat([vectors[n] for n in train_names])
    train = train[train.abs().sum(1) > 0]
    mean, proj, _ = fit_pca(train.double(), dim, whiten=whiten)
    out = {}
    for name, v in vectors.items():
        p = (v.double() - mean) @ proj.T
        p = p / p.norm(dim=1, keepdim=True).clamp_min(1e-12)
        out[name] = (p * (v.abs().sum(1, keepdim=True) > 0)).float()
    return out
