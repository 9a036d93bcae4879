"""A user's map in one file: ``build_map(images, poses.csv) -> map.pt`` (``ssavlad build-map``).

The map holds everything :func:`~ssavlad_torch.localization.localize` needs: the SIFT settings the
query images must be read with, a codebook trained on the map images' descriptors only, the
encoder (its buffers and how to rebuild it) and the keyframe database (one descriptor per map
image, with its pose). It is one ``torch.save`` file of tensors and plain values, read with
``torch.load(weights_only=True)`` (no code in the file can run), versioned (``format_version``)
and checksummed (SHA-256 over every tensor and the metadata). The raw SIFT descriptors are not
stored: the keyframe descriptors are all that retrieval needs.

The poses CSV (``image, x, y[, theta]``, see docs/datasets.md) lists each map image with its
position (m) and heading (rad, may be empty).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from . import __version__
from ._io import atomic_open
from .codebook import Codebook, KMeansConfig, train_codebook
from .config import ConfigError
from .datasets._csv import Col, DatasetFormatError, image_paths, read_table
from .encoders import build_encoder
from .encoders.modules import encoder_options
from .features import FeatureSet, SIFTConfig, extract_folder, pad_descriptors
from .features.sift import ImageReadError

__all__ = ["MapConfig", "LocalizationMap", "MapFileError", "build_map", "read_map_poses", "encode_images"]

MAP_FORMAT = "ssavlad_torch.map"
MAP_FORMAT_VERSION = 1
_POSES = (Col("image", "str"), Col("x", "float"), Col("y", "float"), Col("theta", "float?", required=False))


class MapFileError(DatasetFormatError):
    """A map file is missing, damaged, of another format or version, or fails its checksum."""


@dataclasses.dataclass
class MapEncoder:
    """The image descriptor (:func:`~ssavlad_torch.encoders.modules.encoder_options`)."""

    method: Literal["VLAD", "RNN-VLAD", "SSA-VLAD"] = "SSA-VLAD"
    power: float | None = 0.5
    intra: bool = False
    mass: bool = False
    rnn_r: int = 3
    rnn_decay: float = 0.5
    sigma_scale: float = 0.25
    no_sphere: Literal["drop", "nearest"] = "drop"


@dataclasses.dataclass
class MapConfig:
    """``--config`` of ``ssavlad build-map``: sections ``sift``, ``codebook``, ``encoder``."""

    sift: SIFTConfig = dataclasses.field(default_factory=SIFTConfig)
    codebook: KMeansConfig = dataclasses.field(default_factory=KMeansConfig)
    encoder: MapEncoder = dataclasses.field(default_factory=MapEncoder)

    def validate(self) -> None:
        """Raise :class:`ConfigError` naming the key, before any image is read."""
        if self.codebook.k < 1:
            raise ConfigError(f"codebook.k: expected >= 1, got {self.codebook.k}")
        if self.codebook.n_iter < 1:
            raise ConfigError(f"codebook.n_iter: expected >= 1, got {self.codebook.n_iter}")
        if not self.encoder.sigma_scale > 0:
            raise ConfigError(f"encoder.sigma_scale: expected > 0, got {self.encoder.sigma_scale}")
        if self.encoder.rnn_r < 1:
            raise ConfigError(f"encoder.rnn_r: expected >= 1, got {self.encoder.rnn_r}")


def _checksum(tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> str:
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.numpy().tobytes())
    h.update(json.dumps(meta, sort_keys=True).encode())
    return h.hexdigest()


@dataclasses.dataclass
class LocalizationMap:
    """The map: SIFT settings, codebook, encoder and keyframes.

    Attributes:
        sift: the extraction settings of the map images (queries use the same).
        codebook: trained on the map images' descriptors.
        method, options: the encoder's name and :func:`~ssavlad_torch.encoders.build_encoder` options.
        encoder: the encoder module (its buffers are stored).
        descriptors: (M, F) float32 keyframe descriptors.
        poses: (M, 3) float64 keyframe poses x, y (m), theta (rad, NaN where unknown).
        images: (M,) the map images' file names (for reports).
    """

    sift: SIFTConfig
    codebook: Codebook
    method: str
    options: dict[str, Any]
    encoder: torch.nn.Module
    descriptors: torch.Tensor
    poses: torch.Tensor
    images: list[str]

    def __repr__(self) -> str:
        return (f"LocalizationMap(M={len(self.images)}, method={self.method!r}, K={self.codebook.K}, "
                f"F={self.descriptors.shape[1]})")

    def save(self, path: str | os.PathLike) -> None:
        """Write the map atomically: one ``torch.save`` of tensors and JSON-plain metadata."""
        tensors = {f"codebook.{k}": v for k, v in self.codebook._tensors().items()}
        tensors |= {f"encoder.{k}": v.detach().cpu() for k, v in self.encoder.state_dict().items()}
        tensors |= {"descriptors": self.descriptors.detach().cpu().contiguous(),
                    "poses": self.poses.detach().cpu().to(torch.float64).contiguous()}
        meta = {"sift": self.sift.as_dict(), "method": self.method, "options": self.options,
                "images": list(self.images), "codebook_meta": _plain(self.codebook.meta),
                "codebook_stats": _plain(self.codebook.stats), "package_version": __version__}
        obj = {"format": MAP_FORMAT, "format_version": MAP_FORMAT_VERSION, "tensors": tensors,
               "meta": json.dumps(meta, sort_keys=True), "checksum": _checksum(tensors, meta)}
        with atomic_open(path, "wb") as f:
            torch.save(obj, f)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "LocalizationMap":
        """Read a map written by :meth:`save` (``weights_only=True``: no code runs).

        Raises:
            MapFileError: missing, truncated or corrupt, not a map, another format version, or a
                checksum mismatch (the message names the file).
        """
        p = os.fspath(path)
        if not os.path.isfile(p):
            raise MapFileError(f"{p}: map file not found")
        try:
            obj = torch.load(p, map_location="cpu", weights_only=True)
        except Exception as e:  # a damaged zip / pickle stream raises many types
            if "Weights only load failed" in str(e):
                raise MapFileError(f"{p}: not a map file (a weights-only load refuses it: damaged, or "
                                   f"holding Python objects; nothing in it was run)") from None
            first = (str(e).strip().splitlines() or [""])[0][:200]
            raise MapFileError(f"{p}: truncated or corrupt map file ({type(e).__name__}: {first})") from None
        if not isinstance(obj, dict) or obj.get("format") != MAP_FORMAT:
            raise MapFileError(f"{p}: not an ssavlad_torch map file (made by 'ssavlad build-map')")
        if obj.get("format_version") != MAP_FORMAT_VERSION:
            raise MapFileError(f"{p}: map format version {obj.get('format_version')!r}, this version reads "
                               f"{MAP_FORMAT_VERSION}: rebuild the map")
        tensors, meta = obj.get("tensors"), json.loads(obj.get("meta", "{}"))
        if not isinstance(tensors, dict) or _checksum(tensors, meta) != obj.get("checksum"):
            raise MapFileError(f"{p}: checksum mismatch, the map file is corrupt")
        cb_t = {k.split(".", 1)[1]: v for k, v in tensors.items() if k.startswith("codebook.")}
        cb = Codebook(cb_t["centers"], cb_t.get("radii"), counts=cb_t.get("counts"),
                      quantile_levels=cb_t.get("quantile_levels"),
                      radius_quantiles=cb_t.get("radius_quantiles"),
                      stats=meta["codebook_stats"], meta=meta["codebook_meta"])
        enc = build_encoder(meta["method"], cb, **meta["options"])
        enc.load_state_dict({k.split(".", 1)[1]: v for k, v in tensors.items() if k.startswith("encoder.")})
        sift = dict(meta["sift"])
        if isinstance(sift.get("resize"), list):
            sift["resize"] = tuple(sift["resize"])
        return cls(SIFTConfig(**sift), cb, meta["method"], meta["options"], enc, tensors["descriptors"],
                   tensors["poses"], list(meta["images"]))


def _plain(d: dict[str, Any]) -> dict[str, Any]:
    return json.loads(json.dumps(d, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


def read_map_poses(images: str | os.PathLike, poses_csv: str | os.PathLike) -> tuple[list[str], np.ndarray]:
    """The map images (absolute paths) and poses (M, 3) of a poses CSV (``image, x, y[, theta]``).

    Raises:
        FileNotFoundError, DatasetFormatError: naming the file, line and column.
    """
    folder = Path(images)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: image folder not found")
    table = read_table(poses_csv, _POSES)
    if len(table) == 0:
        raise DatasetFormatError(f"{poses_csv}: no rows (the map needs at least one image with a pose)")
    paths = image_paths(table, folder)
    c = table.columns
    return paths, np.stack([c["x"], c["y"], c["theta"]], 1)


def extract_images(paths: list[str], sift: SIFTConfig, *, workers: int | None, cache: str | None = None,
                   progress: bool = False, desc: str = "SIFT") -> FeatureSet:
    """SIFT of the listed images; an unreadable image is a :class:`DatasetFormatError` naming it."""
    try:
        return extract_folder(paths, sift, num_workers=workers, cache=cache, progress=progress, desc=desc)
    except ImageReadError as e:
        raise DatasetFormatError(str(e)) from None


def encode_images(encoder: torch.nn.Module, descriptors: list[np.ndarray], *,
                  chunk: int = 256) -> torch.Tensor:
    """(B, F) float32 image descriptors of B images' local descriptors, ``chunk`` images per batch
    (bounds the padded (chunk, N, 128) batch)."""
    out = []
    for s in range(0, len(descriptors), chunk):
        x, mask = pad_descriptors(descriptors[s : s + chunk], dim=128)
        out.append(encoder(x, mask).detach().to(torch.float32))
    return torch.cat(out) if out else torch.zeros(0, 0)


def build_map(images: str | os.PathLike, poses_csv: str | os.PathLike, config: MapConfig | None = None,
              out: str | os.PathLike | None = None, *, workers: int | None = None, cache: str | None = None,
              progress: bool = False) -> LocalizationMap:
    """Build (and with ``out``, save) a map from an image folder and its poses CSV.

    SIFT of the listed images, a codebook of ``config.codebook.k`` centers on their descriptors
    (Eq. 1 radii), the encoder, and one descriptor per image as the keyframe database.

    Raises:
        ConfigError: a bad setting, or fewer descriptors than centers (before any k-means).
        FileNotFoundError, DatasetFormatError: a bad input file (checked before any SIFT).
    """
    cfg = config or MapConfig()
    cfg.validate()
    paths, poses = read_map_poses(images, poses_csv)
    fs = extract_images(paths, cfg.sift, workers=workers, cache=cache, progress=progress, desc="SIFT map")
    x = fs.stack()
    if x.shape[0] < cfg.codebook.k:
        raise ConfigError(f"codebook.k: {cfg.codebook.k} centers need at least as many descriptors; the "
                          f"{len(fs)} map images gave {x.shape[0]} ({fs.n_empty} without keypoints)")
    c = cfg.codebook
    cb = train_codebook(x, c.k, **c.options(), feature_type=cfg.sift.feature_type,
                        train_files_hash=fs.files_hash())
    e = cfg.encoder
    opts = encoder_options(e.method, power=e.power, intra=e.intra, mass=e.mass, rnn_r=e.rnn_r,
                           rnn_decay=e.rnn_decay, sigma_scale=e.sigma_scale, no_sphere=e.no_sphere)
    enc = build_encoder(e.method, cb, **opts)
    desc = encode_images(enc, fs.descriptors)
    m = LocalizationMap(cfg.sift, cb, e.method, opts, enc, desc, torch.from_numpy(poses),
                        [Path(p).name for p in paths])
    if out is not None:
        m.save(out)
    return m
