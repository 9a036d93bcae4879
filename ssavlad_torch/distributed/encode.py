"""Sharded feature extraction and encoding, and the merged keyframe database (maps of 1e6+ keyframes).

Each rank extracts SIFT for the images a :class:`~torch.utils.data.distributed.DistributedSampler`
gives it (interleaved: rank r gets images r, r + W, ...; padded with repeats to equal shares),
encodes them with the same encoder, and the ranks all-gather descriptors, poses and image numbers;
sorting by image number and dropping the sampler's repeats gives every rank the database one
process would build, in image order.
"""

from __future__ import annotations

import os
from typing import Any, Sequence

import numpy as np
import torch
from torch.utils.data.distributed import DistributedSampler

from ..features import FeatureSet, SIFTConfig, extract_folder
from ..mapping import encode_images
from ..retrieval import KeyframeDatabase
from .comm import LOCAL, Comm

__all__ = ["shard_images", "extract_sharded", "merge_rows", "build_database_sharded"]


def shard_images(n: int, comm: Comm = LOCAL) -> list[int]:
    """The image numbers this rank handles: a ``DistributedSampler`` over ``n`` images, in order
    (no shuffle, repeats at the end so every rank has the same number)."""
    if comm.world_size == 1:
        return list(range(n))
    return list(DistributedSampler(range(n), num_replicas=comm.world_size, rank=comm.rank, shuffle=False))


def extract_sharded(paths: Sequence[str | os.PathLike], config: SIFTConfig | None = None, *,
                    comm: Comm = LOCAL, **kw: Any) -> tuple[FeatureSet, torch.Tensor]:
    """SIFT of this rank's images (:func:`shard_images`) with :func:`~ssavlad_torch.features.extract_folder`
    (``kw``: its options). Returns the FeatureSet and (n_r,) int64 image numbers of its images (an
    image skipped as unreadable has none)."""
    mine = shard_images(len(paths), comm)
    fs = extract_folder([paths[i] for i in mine], config, **kw)
    number = {os.fspath(paths[i]): i for i in mine}
    return fs, torch.tensor([number[p] for p in fs.paths], dtype=torch.long)


def merge_rows(number: torch.Tensor, *rows: torch.Tensor, comm: Comm = LOCAL) -> tuple[torch.Tensor, ...]:
    """All-gather (n_r,) image numbers and per-image rows (n_r, ...), then sort by number and keep
    each number once (the sampler's repeats): (M,) numbers and the (M, ...) rows, the same on
    every rank."""
    num = comm.all_gather_rows(number)
    got = [comm.all_gather_rows(r) for r in rows]
    order = torch.argsort(num, stable=True)
    num = num[order]
    first = torch.ones_like(num, dtype=torch.bool)
    first[1:] = num[1:] != num[:-1]
    keep = order[first]
    return (num[first], *[g[keep.to(g.device)] for g in got])


def build_database_sharded(paths: Sequence[str | os.PathLike], poses: np.ndarray | torch.Tensor,
                           encoder: torch.nn.Module, config: SIFTConfig | None = None, *, comm: Comm = LOCAL,
                           backend: str = "exact", **kw: Any) -> tuple[KeyframeDatabase, torch.Tensor]:
    """The keyframe database of ``paths`` with their ``poses`` (M, 2 or 3), extracted and encoded
    over ``comm``'s ranks and merged in image order (``kw``: :func:`extract_sharded`'s options;
    ``backend``: :class:`~ssavlad_torch.retrieval.KeyframeDatabase`'s).

    Returns:
        The database (the same on every rank) and the (M',) image numbers it holds (M' < M when
        unreadable images were skipped).
    """
    fs, number = extract_sharded(paths, config, comm=comm, **kw)
    desc = encode_images(encoder, fs.descriptors)
    if desc.numel() == 0:
        desc = torch.zeros(0, encoder_dim(encoder), dtype=torch.float32)
    p = torch.as_tensor(np.asarray(poses), dtype=torch.float64)[number]
    num, desc, p = merge_rows(number, desc, p, comm=comm)
    return KeyframeDatabase(desc, p, backend=backend), num


def encoder_dim(encoder: torch.nn.Module) -> int:
    """The encoder's output length, from one empty image (a rank with no readable image)."""
    x = torch.zeros(1, 1, 128)
    return int(encoder(x, torch.zeros(1, 1, dtype=torch.bool)).shape[1])
