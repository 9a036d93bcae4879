"""The visual vocabulary: k-means centers plus the per-center hypersphere radii of the paper's Eq. 1.

:func:`train_codebook` clusters local descriptors (:mod:`ssavlad_torch.kmeans`: k-means++ seeding,
then batched torch Lloyd iterations or ``faiss.Kmeans``). After convergence ONE FULL PASS over all
training descriptors (:meth:`Codebook.fit_stats`) assigns each to its nearest center and records per
center

.. math::  r_i = \\max_{x \\in X_i} \\lVert x - c_i \\rVert \\qquad \\text{(Eq. 1)}

together with the count of assigned points, radius quantiles (a robust alternative to the max, which
one outlier can blow up), the global distribution of nearest-center distances (used by SSA-VLAD's
``sigma="auto"``) and the objective (sum of squared distances).

Codebooks are saved with ``torch.save`` and loaded with ``weights_only=True`` (no code from the file
runs), a checksum over every tensor, and shape checks.

>>> x = torch.tensor([[0.0], [0.2], [10.0], [10.4]])
>>> cb = train_codebook(x, 2, seed=0)
>>> cb.centers.flatten().sort().values, cb.radius().sort().values       # Eq. 1: max distance
(tensor([ 0.1000, 10.2000]), tensor([0.1000, 0.2000]))
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import time
import warnings
from typing import Any, Literal, Sequence

import numpy as np
import torch

from . import __version__
from ._checks import check_choice, check_shape
from ._io import atomic_open
from .kmeans import _faiss_kmeans, _nearest, initial_centers, kmeans_plusplus, lloyd

__all__ = ["Codebook", "CodebookFileError", "train_codebook", "kmeans_plusplus", "lloyd"]

_FORMAT = "ssavlad_torch.codebook"
_FORMAT_VERSION = 1
DEFAULT_QUANTILES = (0.5, 0.9, 0.99)


class CodebookFileError(ValueError):
    """A codebook file that is missing, truncated, corrupt, or of the wrong shape."""


def _as_matrix(descriptors: Any, name: str = "descriptors") -> torch.Tensor:
    """An (N, D) tensor from a tensor, an array, or an iterable of (N_i, D) chunks."""
    if isinstance(descriptors, torch.Tensor):
        x = descriptors
    elif isinstance(descriptors, np.ndarray):
        x = torch.from_numpy(np.ascontiguousarray(descriptors))
    else:
        chunks = [torch.as_tensor(np.ascontiguousarray(c) if isinstance(c, np.ndarray) else c)
                  for c in descriptors]
        chunks = [c for c in chunks if c.numel()]
        if not chunks:
            raise ValueError(f"{name}: no descriptors (every chunk is empty)")
        dims = {tuple(c.shape[1:]) for c in chunks}
        if len(dims) != 1 or any(c.ndim != 2 for c in chunks):
            raise ValueError(f"{name}: chunks must all be (N_i, D) with one D, got shapes {sorted(dims)}")
        x = torch.cat(chunks)
    check_shape(x, name, ("N", "D"))
    if not x.is_floating_point():
        x = x.float()
    return x


class Codebook:
    """K centers in D dimensions, with the hypersphere statistics of Eq. 1.

    Build one with :func:`train_codebook`, or from centers trained elsewhere::

        cb = Codebook(centers)       # (K, D)
        cb.fit_stats(descriptors)    # radii, counts, quantiles: one full pass

    Attributes:
        centers: (K, D) tensor.
        radii: (K,) ``max`` distance of each center's assigned training points (Eq. 1), or ``None``
            before :meth:`fit_stats`. A center with no assigned point has radius 0.
        counts: (K,) int64 number of assigned training points, or ``None``.
        quantile_levels: (Q,) levels ``q`` of :attr:`radius_quantiles`.
        radius_quantiles: (Q, K) the ``q``-quantile of each center's assigned distances (linear
            interpolation, as ``numpy.quantile``), or ``None``.
        stats: ``objective`` (sum of squared distances, float64), ``n_descriptors``,
            ``nn_dist_median`` / ``nn_dist_mean`` (of every training point's distance to its nearest
            center), ``empty_clusters``.
        meta: K, D, feature type, number of training descriptors, hash of the training file list,
            seed, backend, iterations, re-seeds, package version, ...
    """

    def __init__(
        self,
        centers: torch.Tensor | np.ndarray,
        radii: torch.Tensor | np.ndarray | None = None,
        *,
        counts: torch.Tensor | None = None,
        quantile_levels: Sequence[float] | torch.Tensor | None = None,
        radius_quantiles: torch.Tensor | None = None,
        stats: dict[str, Any] | None = None,
        meta: dict[str, Any] | None = None,
    ) -> None:
        c = torch.as_tensor(centers)
        sizes = check_shape(c, "centers", ("K", "D"))
        if not c.is_floating_point():
            raise ValueError(f"centers: expected a floating dtype, got {c.dtype}")
        if not bool(torch.isfinite(c).all()):
            raise ValueError("centers: holds NaN or inf")
        self.centers = c
        K = sizes["K"]
        self.radii = None if radii is None else torch.as_tensor(radii).to(c.dtype)
        if self.radii is not None:
            check_shape(self.radii, "radii", ("K",), K=K)
        self.counts = None if counts is None else torch.as_tensor(counts).long()
        if self.counts is not None:
            check_shape(self.counts, "counts", ("K",), K=K)
        self.quantile_levels = torch.as_tensor(
            DEFAULT_QUANTILES if quantile_levels is None else quantile_levels, dtype=torch.float64
        ).reshape(-1)
        self.radius_quantiles = (
            None if radius_quantiles is None else torch.as_tensor(radius_quantiles).to(c.dtype)
        )
        if self.radius_quantiles is not None:
            check_shape(self.radius_quantiles, "radius_quantiles", ("Q", "K"),
                        Q=len(self.quantile_levels), K=K)
        self.stats: dict[str, Any] = dict(stats or {})
        self.meta: dict[str, Any] = {"K": K, "D": sizes["D"], **(meta or {})}

    @property
    def K(self) -> int:
        """Number of centers."""
        return int(self.centers.shape[0])

    @property
    def D(self) -> int:
        """Descriptor dimension."""
        return int(self.centers.shape[1])

    def __repr__(self) -> str:
        ft = self.meta.get("feature_type", "?")
        radii = "yes" if self.radii is not None else "no"
        return f"Codebook(K={self.K}, D={self.D}, feature_type={ft!r}, radii={radii})"

    # -- statistics ---------------------------------------------------------------------------
    @torch.no_grad()
    def fit_stats(
        self,
        descriptors: Any,
        *,
        quantiles: Sequence[float] = DEFAULT_QUANTILES,
        chunk_elems: int = 1 << 22,
    ) -> "Codebook":
        """One full pass over ``descriptors``: radii (Eq. 1), counts, radius quantiles, objective.

        Args:
            descriptors: (N, D) tensor or array, or an iterable of (N_i, D) chunks.
            quantiles: the levels stored in :attr:`radius_quantiles`.

        Returns:
            ``self``, with :attr:`radii`, :attr:`counts`, :attr:`radius_quantiles` and :attr:`stats`
            set.
        """
        x = _as_matrix(descriptors).to(self.centers.device)
        check_shape(x, "descriptors", ("N", "D"), D=self.D)
        if not bool(torch.isfinite(x).all()):
            raise ValueError("descriptors: hold NaN or inf")
        c = self.centers.to(x.dtype)
        idx, d2 = _nearest(x, c, chunk_elems)
        dist = d2.clamp_min(0).sqrt()
        K, n = self.K, x.shape[0]
        counts = torch.bincount(idx, minlength=K)
        # Group the distances by center, ascending within each group (two stable sorts).
        by_dist = torch.argsort(dist, stable=True)
        grouped = by_dist[torch.argsort(idx[by_dist], stable=True)]
        d_sorted = dist[grouped]
        start = torch.cumsum(counts, 0) - counts
        q = torch.as_tensor(list(quantiles), dtype=torch.float64, device=x.device)
        pos = q[:, None] * (counts - 1).clamp_min(0).to(torch.float64)[None]  # (Q, K)
        lo, hi = pos.floor().long(), pos.ceil().long()
        frac = (pos - lo.to(torch.float64)).to(dist.dtype)
        at = lambda j: d_sorted[(start[None] + j).clamp(max=max(n - 1, 0))]  # noqa: E731
        rq = at(lo) + frac * (at(hi) - at(lo))
        empty = counts == 0
        self.radius_quantiles = torch.where(empty[None], torch.zeros_like(rq), rq)
        self.quantile_levels = q.cpu()
        last = (start + counts - 1).clamp(min=0, max=max(n - 1, 0))
        self.radii = torch.where(empty, torch.zeros_like(dist[:1]).expand(K), d_sorted[last])
        self.counts = counts
        dist_sorted = dist[by_dist]
        mid = 0.5 * (n - 1)
        median = 0.5 * (float(dist_sorted[math.floor(mid)]) + float(dist_sorted[math.ceil(mid)]))
        self.stats = {
            "objective": float(d2.sum(dtype=torch.float64)),
            "n_descriptors": int(n),
            "nn_dist_median": median,
            "nn_dist_mean": float(dist.mean(dtype=torch.float64)),
            "empty_clusters": int(empty.sum()),
        }
        self.meta["n_descriptors"] = int(n)
        return self

    def radius(self, source: Literal["max"] | float = "max") -> torch.Tensor:
        """Per-center radii: ``"max"`` (Eq. 1) or a stored quantile level such as 0.9. (K,)."""
        if self.radii is None:
            raise ValueError("codebook has no radii: call fit_stats(descriptors) first")
        if source == "max":
            return self.radii
        if self.radius_quantiles is None:
            raise ValueError("codebook has no radius quantiles: call fit_stats(descriptors) first")
        hit = torch.isclose(self.quantile_levels, torch.tensor(float(source), dtype=torch.float64))
        if not bool(hit.any()):
            raise ValueError(
                f"radius: quantile {source} not stored; have {self.quantile_levels.tolist()} or 'max'"
            )
        return self.radius_quantiles[int(hit.nonzero()[0])]

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> "Codebook":
        """A copy with its tensors moved (float tensors cast to ``dtype``)."""

        def mv(t: torch.Tensor | None) -> torch.Tensor | None:
            return None if t is None else t.to(device=device, dtype=dtype if t.is_floating_point() else None)

        return Codebook(
            mv(self.centers), mv(self.radii), counts=mv(self.counts), quantile_levels=self.quantile_levels,
            radius_quantiles=mv(self.radius_quantiles), stats=dict(self.stats), meta=dict(self.meta),
        )

    # -- persistence --------------------------------------------------------------------------
    def _tensors(self) -> dict[str, torch.Tensor]:
        t = {"centers": self.centers, "quantile_levels": self.quantile_levels}
        for name in ("radii", "counts", "radius_quantiles"):
            if getattr(self, name) is not None:
                t[name] = getattr(self, name)
        return {k: v.detach().cpu().contiguous() for k, v in t.items()}

    @staticmethod
    def _checksum(tensors: dict[str, torch.Tensor]) -> str:
        h = hashlib.sha256()
        for name in sorted(tensors):
            t = tensors[name]
            h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
            h.update(t.numpy().tobytes())
        return h.hexdigest()

    def save(self, path: str | os.PathLike) -> None:
        """Write the codebook atomically (``torch.save`` of tensors and plain metadata)."""
        tensors = self._tensors()
        obj = {
            "format": _FORMAT, "format_version": _FORMAT_VERSION, "tensors": tensors,
            "stats": dict(self.stats), "meta": {**self.meta, "package_version": __version__},
            "checksum": self._checksum(tensors),
        }
        with atomic_open(path, "wb") as f:
            torch.save(obj, f)

    @classmethod
    def load(
        cls, path: str | os.PathLike, *, expected_dim: int | None = None, map_location: Any = "cpu"
    ) -> "Codebook":
        """Read a codebook written by :meth:`save`.

        Loading uses ``torch.load(weights_only=True)``, so no code stored in the file can run.

        Raises:
            CodebookFileError: the file is missing, truncated or corrupt, is not a codebook, fails
                its checksum, or has D != ``expected_dim``.
        """
        p = os.fspath(path)
        if not os.path.isfile(p):
            raise CodebookFileError(f"codebook file not found: {p!r}")
        try:
            obj = torch.load(p, map_location=map_location, weights_only=True)
        except Exception as e:  # torch raises many types for a damaged zip/pickle stream
            raise CodebookFileError(
                f"codebook file {p!r} is truncated or corrupt: {type(e).__name__}: {e}"
            ) from None
        if not isinstance(obj, dict) or obj.get("format") != _FORMAT:
            raise CodebookFileError(f"{p!r} is not an ssavlad_torch codebook file")
        if obj.get("format_version") != _FORMAT_VERSION:
            raise CodebookFileError(f"{p!r}: unsupported codebook format version {obj.get('format_version')}")
        tensors = obj.get("tensors")
        if not isinstance(tensors, dict) or "centers" not in tensors:
            raise CodebookFileError(f"{p!r}: codebook file has no centers")
        cpu = {k: v.cpu() for k, v in tensors.items()}
        if cls._checksum(cpu) != obj.get("checksum"):
            raise CodebookFileError(f"{p!r}: checksum mismatch, the codebook file is corrupt")
        try:
            cb = cls(
                tensors["centers"], tensors.get("radii"), counts=tensors.get("counts"),
                quantile_levels=tensors.get("quantile_levels"),
                radius_quantiles=tensors.get("radius_quantiles"),
                stats=obj.get("stats"), meta=obj.get("meta"),
            )
        except ValueError as e:
            raise CodebookFileError(f"{p!r}: inconsistent codebook: {e}") from None
        if expected_dim is not None and cb.D != expected_dim:
            raise CodebookFileError(
                f"{p!r}: codebook has descriptor dimension D={cb.D}, expected D={expected_dim}"
            )
        return cb


@dataclasses.dataclass
class KMeansConfig:
    """The k-means settings of :func:`train_codebook` as a config section (``kmeans`` of
    ``ssavlad train-codebook``, ``codebook`` of ``ssavlad build-map``).

    >>> KMeansConfig(k=16).options()["backend"]
    'torch'
    """

    k: int = 64
    seed: int = 0
    backend: Literal["torch", "faiss"] = "torch"
    n_iter: int = 50
    tol: float = 1e-4
    init: Literal["k-means||", "k-means++", "random"] = "k-means++"
    init_max_points: int | None = 100_000
    faiss_max_points_per_centroid: int | None = None

    def options(self) -> dict[str, Any]:
        """The keyword arguments of :func:`train_codebook` besides ``k``."""
        return {"seed": self.seed, "backend": self.backend, "n_iter": self.n_iter, "tol": self.tol,
                "init": self.init, "init_max_points": self.init_max_points,
                "faiss_max_points_per_centroid": self.faiss_max_points_per_centroid}


def train_codebook(
    descriptors: Any,
    k: int,
    *,
    seed: int = 0,
    backend: Literal["torch", "faiss"] = "torch",
    n_iter: int = 50,
    tol: float = 1e-4,
    init: Literal["k-means||", "k-means++", "random"] | torch.Tensor = "k-means++",
    init_max_points: int | None = 100_000,
    faiss_max_points_per_centroid: int | None = None,
    quantiles: Sequence[float] = DEFAULT_QUANTILES,
    device: torch.device | str | None = None,
    dtype: torch.dtype | None = None,
    chunk_elems: int = 1 << 22,
    feature_type: str = "sift",
    train_files_hash: str | None = None,
    progress: bool = False,
) -> Codebook:
    """Cluster descriptors into ``k`` centers, then compute the Eq. 1 statistics in one full pass.

    Args:
        descriptors: (N, D) tensor or array, or an iterable of (N_i, D) chunks (concatenated: Lloyd
            needs several passes over the data).
        k: number of centers.
        seed: random seed; the same seed, data and device give the same codebook.
        backend: ``"torch"`` (batched Lloyd, CPU or GPU) or ``"faiss"`` (``faiss.Kmeans``, CPU).
        n_iter: maximum Lloyd iterations.
        tol: stop when the objective decreases by less than this fraction in one iteration (torch
            backend; faiss always runs ``n_iter``). ``0`` runs every iteration.
        init: ``"k-means||"`` (a few sampling rounds, reclustered: the fast seeding for large N,
            and the one the sharded trainer uses), ``"k-means++"`` (greedy), ``"random"`` (k
            distinct points), or a (k, D) tensor of initial centers (given to either backend).
        init_max_points: the seeding uses a seeded random subset of at most (k-means||: about)
            this many points (``None``: all). Greedy k-means++ costs ``k`` passes over its points,
            k-means|| ``rounds + 1``; Lloyd itself always uses every point.
        faiss_max_points_per_centroid: faiss trains on at most this many points per center (its
            default is 256); ``None`` trains on all points. A warning says when it subsamples.
        quantiles: radius quantile levels to store.
        device, dtype: where and in which precision to cluster (default: the input's).
        chunk_elems: distance-matrix elements per chunk (memory bound: ``chunk_elems`` floats).
        feature_type, train_files_hash: metadata stored with the codebook.
        progress: show a progress bar over iterations.
    """
    check_choice(backend, "backend", ("torch", "faiss"))
    x = _as_matrix(descriptors)
    x = x.to(device=device or x.device, dtype=dtype or x.dtype)
    n, d = x.shape
    if not isinstance(k, int) or k < 1:
        raise ValueError(f"k: expected a positive int, got {k!r}")
    if n < k:
        raise ValueError(f"descriptors: k={k} centers need at least {k} descriptors, got {n}")
    if not bool(torch.isfinite(x).all()):
        raise ValueError("descriptors: hold NaN or inf")
    t0 = time.perf_counter()
    gen = torch.Generator(device=x.device).manual_seed(seed)
    c0, init_name = initial_centers(x, k, init, generator=gen, init_max_points=init_max_points, seed=seed,
                                    chunk_elems=chunk_elems)
    if backend == "torch":
        centers, info = lloyd(x, c0, n_iter=n_iter, tol=tol, chunk_elems=chunk_elems, progress=progress)
    else:
        centers, info = _faiss_kmeans(x, k, c0, seed, n_iter, faiss_max_points_per_centroid)
    cb = Codebook(
        centers,
        meta={
            "feature_type": feature_type, "train_files_hash": train_files_hash, "seed": seed,
            "backend": backend, "init": init_name, "n_iter": info["n_iter"],
            "converged": info["converged"], "n_reseeded": info["n_reseeded"],
            "objective_history": info["objective"], "train_points": info.get("train_points", n),
        },
    )
    cb.fit_stats(x, quantiles=quantiles, chunk_elems=chunk_elems)
    cb.meta["train_seconds"] = time.perf_counter() - t0
    warn_degenerate_radii(cb)
    return cb


def warn_degenerate_radii(cb: Codebook) -> int:
    """Warn (``UserWarning``) when centers have radius 0 (Eq. 1): a cluster of one point or of
    duplicates, e.g. ``k`` equal to the number of descriptors. SSA-VLAD's sigma and the radius
    gate need positive radii, so such a codebook fails later. Returns how many are degenerate.

    >>> import warnings
    >>> cb = Codebook(torch.eye(2), radii=torch.tensor([0.0, 0.5]))
    >>> with warnings.catch_warnings(record=True) as w:
    ...     warnings.simplefilter("always")
    ...     n = warn_degenerate_radii(cb)
    >>> n, str(w[0].message).split(";")[0]
    (1, 'codebook: 1 of 2 centers have radius 0 (Eq. 1)')
    """
    if cb.radii is None:
        return 0
    n = int((cb.radii <= 0).sum())
    if n:
        warnings.warn(f"codebook: {n} of {cb.K} centers have radius 0 (Eq. 1); their clusters hold one "
                      "point or duplicates (is k close to the number of descriptors?), and SSA-VLAD "
                      "needs positive radii", UserWarning, stacklevel=2)
    return n
