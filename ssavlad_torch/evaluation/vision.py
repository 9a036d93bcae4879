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
from ..datasets._csv import DatasetFormatError
from ..datasets.types import Dataset, Frames
from ..encoders import _VLADBase, build_encoder, encode_multi, encoder_options
from ..features import FeatureCache, FeatureSet, ImageReadError, SIFTConfig, extract_folder, pad_descriptors
from .sweep_config import CodebookSpec, EncoderSpec

__all__ = ["Variant", "ImageSet", "load_features", "cached_codebook", "variant_encoders", "encode_variants",
           "project_pca"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Variant:
    """One encoder setting of the sweep: ``method`` with, for SSA-VLAD, its ``sigma`` scale, and for
    an extra RNN-VLAD reading its ``rnn`` = (r, decay) (None: the encoder section's own)."""

    method: str
    sigma: float | None = None
    rnn: tuple[int, float] | None = None

    @property
    def name(self) -> str:
        """The ``method`` of its rows: the encoder, or ``RNN-VLAD r=2 decay=0.5`` for an extra reading."""
        return self.method if self.rnn is None else f"{self.method} r={self.rnn[0]} decay={self.rnn[1]:g}"

    @property
    def label(self) -> str:
        return self.name if self.sigma is None else f"{self.method} (sigma {self.sigma:g}x)"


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
    is an error naming the file (a :class:`DatasetFormatError`, one line in the CLI): dataset images are
    expected to be readable, and leaving one out would shift the frame indices of the ground truth."""
    cache = FeatureCache(Path(cache_dir) / "features")
    out = {}
    for r in dataset.robots:
        if r.frames is None or len(r.frames) == 0:
            continue
        try:
            fs = extract_folder(r.frames.image, sift, cache=cache, num_workers=workers, progress=progress,
                                desc=f"SIFT {dataset.name}/{r.name}")
        except ImageReadError as e:
            raise DatasetFormatError(str(e)) from None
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


def variant_encoders(codebook: Codebook, variants: list[Variant], spec: EncoderSpec) -> list[_VLADBase]:
    """The public ``nn.Module`` encoder of every variant (:func:`~ssavlad_torch.encoders.build_encoder`)."""
    common = spec.flat_options()
    reading = lambda v: {} if v.rnn is None else {"rnn_r": v.rnn[0], "rnn_decay": v.rnn[1]}  # noqa: E731
    return [build_encoder(v.method, codebook,
                          **encoder_options(v.method, sigma_scale=v.sigma, **(common | reading(v))))
            for v in variants]


def encode_variants(
    encoders: list[_VLADBase], sets: dict[str, ImageSet], *, bucket: int = 32,
    coverage: list[dict[str, tuple[int, int]]] | None = None,
) -> list[dict[str, torch.Tensor]]:
    """Encode every image set with every encoder, their assignment rules applied to ONE distance
    pass per chunk (each SSA-VLAD sigma only reweights): the same vectors as each encoder's
    ``forward`` (without PCA), at a fraction of the cost.

    Returns:
        per encoder, set name -> (B, K*D) descriptors (zero rows for images without features).
        A ``coverage`` list given is filled, per encoder, with set name -> (descriptors inside no
        hypersphere, descriptors): SSA-VLAD's coverage (0 misses for the other encoders).
    """
    first = encoders[0]
    rules = [e.assignment() for e in encoders]
    norm = first.norm_kwargs()
    if any(e.norm_kwargs() != norm or not torch.equal(e.centers, first.centers) for e in encoders):
        raise ValueError("encode_variants: the encoders must share their codebook and post-processing")
    out: list[dict[str, torch.Tensor]] = [{} for _ in encoders]
    for name, s in sets.items():
        # Images differ a lot in keypoint count: encode them in groups of similar counts, each
        # padded to its own longest, instead of padding all to the global longest.
        res = [first.centers.new_zeros(len(s.frames), first.K * first.D) for _ in encoders]
        miss, n_desc = [0] * len(encoders), 0
        for idx, x, mask in s.buckets(bucket):
            if x.shape[-1] != first.D:
                raise ValueError(f"{name}: descriptors have D={x.shape[-1]}, the codebook D={first.D}")
            for j, (r, e) in enumerate(zip(res, encode_multi(x, mask, first.centers, rules, **norm))):
                r[idx] = e.vlad
                miss[j] += int(e.no_sphere.sum())
            n_desc += int(mask.sum())
        if coverage is not None:
            while len(coverage) < len(encoders):
                coverage.append({})
            for c, m in zip(coverage, miss):
                c[name] = (m, n_desc)
        for o, r in zip(out, res):
            o[name] = r
    return out


def project_pca(encoder: _VLADBase, vectors: dict[str, torch.Tensor], train_names: list[str], dim: int, *,
                whiten: bool = True, reg: float = 0.0) -> dict[str, torch.Tensor]:
    """Fit ``encoder``'s PCA (:meth:`~ssavlad_torch.encoders.VLAD.fit_pca_vectors`) on the training
    sets' raw vectors and project every set through it (:meth:`~ssavlad_torch.encoders.VLAD.project`);
    zero rows (images without features) stay zero. The encoder keeps the fitted PCA."""
    encoder.fit_pca_vectors(torch.cat([vectors[n] for n in train_names]), dim, whiten=whiten, reg=reg)
    return {name: encoder.project(v) for name, v in vectors.items()}
