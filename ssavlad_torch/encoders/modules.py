"""The encoders as ``nn.Module``s: thin layers over the functional core, with PCA and persistence.

:class:`VLAD`, :class:`RNNVLAD` and :class:`SSAVLAD` hold the codebook's centers (and SSA-VLAD's radii
and sigma) as buffers, pick their assignment rule (:mod:`~ssavlad_torch.encoders.assignment`) and run
the shared driver :func:`~ssavlad_torch.encoders.aggregation.encode_multi`; they add the optional
PCA-whitening (:func:`~ssavlad_torch.encoders.pca.fit_pca`) and per-call stats. :func:`build_encoder`
makes one by name, :func:`encoder_options` maps a sweep's flat settings to its options, and
:func:`save_encoder` / :func:`load_encoder` write and read one (buffers and options, no code).

>>> import torch
>>> from ssavlad_torch.codebook import Codebook
>>> g = torch.Generator().manual_seed(0)
>>> cb = Codebook(torch.rand(4, 8, generator=g)).fit_stats(torch.rand(50, 8, generator=g))
>>> x = torch.rand(2, 10, 8, generator=g)
>>> VLAD(cb)(x).shape, SSAVLAD(cb, sigma=0.5)(x).shape
(torch.Size([2, 32]), torch.Size([2, 32]))
"""

from __future__ import annotations

import math
from typing import Any, Literal

import torch
from torch import nn

from .._checks import check_choice
from ..codebook import Codebook
from .aggregation import DEFAULT_MAX_ELEMS, Encoding, encode_multi
from .assignment import Assignment, Hard, Ranked, Sphere
from .pca import fit_pca

__all__ = ["VLAD", "RNNVLAD", "SSAVLAD", "ENCODERS", "build_encoder", "encoder_options", "save_encoder",
           "load_encoder"]


class _VLADBase(nn.Module):
    """Shared module machinery: buffers, normalisation options, PCA, stats, dtype handling."""

    def __init__(
        self,
        codebook: Codebook,
        *,
        power: float | None = 0.5,
        intra: bool = False,
        mass: bool = False,
        l2: bool = True,
        residual_norm: bool = False,
        power_after_intra: bool = False,
        max_elems: int = DEFAULT_MAX_ELEMS,
        check_inputs: bool = True,
    ) -> None:
        super().__init__()
        if not isinstance(codebook, Codebook):
            raise TypeError(f"codebook: expected a Codebook, got {type(codebook).__name__}")
        self.register_buffer("centers", codebook.centers.detach().clone())
        self.power, self.intra, self.mass, self.l2 = power, intra, mass, l2
        self.residual_norm, self.power_after_intra = bool(residual_norm), bool(power_after_intra)
        self.max_elems, self.check_inputs = int(max_elems), bool(check_inputs)
        self.register_buffer("pca_mean", None)
        self.register_buffer("pca_proj", None)
        self.pca_explained: float | None = None  # variance fraction kept by the fitted PCA
        self.last: Encoding | None = None  # stats of the last forward (empty rows, coverage)
        self.feature_type = codebook.meta.get("feature_type")

    @property
    def K(self) -> int:
        """Number of codebook centers."""
        return int(self.centers.shape[0])

    @property
    def D(self) -> int:
        """Local descriptor dimension."""
        return int(self.centers.shape[1])

    @property
    def out_dim(self) -> int:
        """Output dimension: K*D, or the PCA's ``d`` once fitted."""
        return int(self.pca_proj.shape[0]) if self.pca_proj is not None else self.K * self.D

    def norm_kwargs(self) -> dict[str, Any]:
        """The post-processing and chunking options, as :func:`encode_multi` takes them."""
        return {"power": self.power, "intra": self.intra, "mass": self.mass, "l2": self.l2,
                "residual_norm": self.residual_norm, "power_after_intra": self.power_after_intra,
                "max_elems": self.max_elems, "check": self.check_inputs}

    def assignment(self) -> Assignment:
        """This encoder's assignment rule (:class:`Hard`, :class:`Ranked` or :class:`Sphere`)."""
        return Hard()

    def _raw(self, x: torch.Tensor, mask: torch.Tensor | None, centers: torch.Tensor) -> Encoding:
        return encode_multi(x, mask, centers, [self.assignment()], **self.norm_kwargs())[0]

    def encode(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> Encoding:
        """Like :meth:`forward`, but returns the :class:`Encoding` with per-image stats."""
        compute = self.centers.dtype
        if compute in (torch.float16, torch.bfloat16):
            compute = torch.float32  # SIFT d2 reaches ~2.6e5: beyond float16's range
        enc = self._raw(x, mask, self.centers.to(compute))
        enc = enc._replace(vlad=self.project(enc.vlad, enc.empty).to(self.centers.dtype))
        self.last = enc
        return enc

    def project(self, v: torch.Tensor, empty: torch.Tensor | None = None) -> torch.Tensor:
        """The fitted PCA (if any) of raw encodings ``v`` (B, K*D) -> (B, d), then L2; rows of
        ``empty`` (B,) images (default: all-zero rows) stay zero. Without PCA ``v`` is returned.

        :meth:`encode` ends with it, and the sweep projects its multi-variant encodings through it,
        so both give the same vectors."""
        if self.pca_proj is None:
            return v
        if empty is None:
            empty = v.abs().sum(-1) == 0
        compute = v.dtype if v.dtype in (torch.float32, torch.float64) else torch.float32
        p = (v.to(compute) - self.pca_mean.to(compute)) @ self.pca_proj.to(compute).T
        p = p / p.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        return p * (~empty).unsqueeze(-1).to(p.dtype)  # an empty image stays the zero vector

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """x (B, N, D) local descriptors, mask (B, N) bool (True = real) -> (B, K*D) or (B, d).

        Per-image stats of the call (empty rows, descriptors, no-sphere counts) are in :attr:`last`.
        """
        return self.encode(x, mask).vlad

    @torch.no_grad()
    def fit_pca(
        self, x: torch.Tensor, mask: torch.Tensor | None, dim: int, *, whiten: bool = True
    ) -> torch.Tensor:
        """Fit the optional PCA ("dimension length" ``dim``) on training images and store it in buffers.

        Args:
            x (B, N, D), mask (B, N): local descriptors of the training images (B > dim).
            dim: output dimension; whiten: PCA-whitening (then L2, Jegou & Chum 2012).

        Returns:
            The eigenvalues (dim,) of the kept components; :attr:`pca_explained` holds the fraction
            of the training vectors' variance they keep.
        """
        self.pca_mean, self.pca_proj = None, None
        compute = torch.float64 if self.centers.dtype == torch.float64 else torch.float32
        enc = self._raw(x, mask, self.centers.to(compute))
        return self.fit_pca_vectors(enc.vlad[~enc.empty], dim, whiten=whiten)

    @torch.no_grad()
    def fit_pca_vectors(self, v: torch.Tensor, dim: int, *, whiten: bool = True,
                        reg: float = 0.0) -> torch.Tensor:
        """:meth:`fit_pca` from raw encodings ``v`` (n, K*D) of training images (zero rows, images
        without features, are left out). Returns the eigenvalues (dim,)."""
        v = v[v.abs().sum(-1) > 0]
        mean, proj, evals = fit_pca(v, dim, whiten=whiten, reg=reg)
        total = float(((v.double() - v.double().mean(0)) ** 2).sum()) / max(v.shape[0] - 1, 1)
        self.pca_explained = float(evals.sum()) / total if total > 0 else float("nan")
        self.pca_mean = mean.to(self.centers.dtype)
        self.pca_proj = proj.to(self.centers.dtype)
        return evals

    def _load_from_state_dict(  # type: ignore[override]
        self, state_dict: dict[str, torch.Tensor], prefix: str, *args: Any, **kwargs: Any
    ) -> None:
        # A saved PCA creates the (initially absent) buffers of the right shape before loading.
        for name in ("pca_mean", "pca_proj"):
            t = state_dict.get(prefix + name)
            if t is not None and getattr(self, name) is None:
                setattr(self, name, torch.empty_like(t, dtype=self.centers.dtype, device=self.centers.device))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def extra_repr(self) -> str:
        """The options, shown by ``repr``."""
        pca = f", pca={self.out_dim}" if self.pca_proj is not None else ""
        return (f"K={self.K}, D={self.D}, power={self.power}, intra={self.intra}, mass={self.mass}, "
                f"l2={self.l2}{', residual_norm=True' if self.residual_norm else ''}"
                f"{', power_after_intra=True' if self.power_after_intra else ''}{pca}")


class VLAD(_VLADBase):
    """Hard-assignment VLAD as an ``nn.Module``.

    Args:
        codebook: the :class:`~ssavlad_torch.codebook.Codebook` (its centers become a buffer).
        power, intra, mass, l2: post-processing (see the module docstring; ``power=None``: off).
        residual_norm, power_after_intra: each residual scaled to unit length before it is summed;
            the power law after the intra normalisation (:mod:`~ssavlad_torch.encoders.aggregation`).
        max_elems: distance-matrix entries alive at once (memory bound).

    Shape:
        x (B, N, D), mask (B, N) bool -> (B, K*D), or (B, d) with PCA.

    >>> from ssavlad_torch.codebook import Codebook
    >>> enc = VLAD(Codebook(torch.tensor([[0.0, 0.0], [2.0, 2.0]])), power=None)
    >>> enc(torch.tensor([[[1.0, 0.0], [0.0, 3.0]]]))       # (1, 0 | -2, 1) / sqrt(6)
    tensor([[ 0.4082,  0.0000, -0.8165,  0.4082]])
    """


class RNNVLAD(_VLADBase):
    """RNN-VLAD: each descriptor to its ``r`` nearest centers with weights ``decay**rank`` (sum 1).

    This multiple-assignment reading of the paper's RNN-VLAD is ours (the paper does not define it);
    ``r=1`` is exactly :class:`VLAD`.

    Shape:
        x (B, N, D), mask (B, N) bool -> (B, K*D), or (B, d) with PCA.
    """

    def __init__(self, codebook: Codebook, r: int = 3, *, decay: float = 0.5, **kwargs: Any) -> None:
        super().__init__(codebook, **kwargs)
        if not 1 <= r <= self.K:
            raise ValueError(f"r: expected 1 <= r <= K={self.K}, got {r}")
        self.r, self.decay = int(r), float(decay)

    def assignment(self) -> Assignment:
        return Ranked(self.r, self.decay)

    def extra_repr(self) -> str:
        return f"r={self.r}, decay={self.decay}, " + super().extra_repr()


class SSAVLAD(_VLADBase):
    """SSA-VLAD: hypersphere soft assignment with Gaussian weights (Eqs. 2-6).

    Args:
        codebook: a codebook with radii (:meth:`Codebook.fit_stats`).
        sigma: the Gaussian width, a float, or ``"auto"``: ``sigma_scale`` times the codebook's
            median nearest-center distance of its training descriptors (``stats["nn_dist_median"]``).
            The default scale 0.25 is where SSA-VLAD beat VLAD on Corridor SIFT; from 1x upwards it
            was worse than VLAD. The sweep scans ``sigma_scale`` to find the best value for a dataset.
        no_sphere: ``"drop"`` (the paper's rule) or ``"nearest"`` for descriptors inside no hypersphere.
        radius: ``"max"`` (Eq. 1) or a stored quantile level (e.g. 0.9) of each center's distances.
        compile_weights: regional compilation: the weights (Eqs. 2-4) of each distance block in one
            ``torch.compile``'d kernel, the GEMMs and the rest eager (:mod:`.sphere_fused`; eager
            where compiling fails, with one logged warning). The same vectors to float rounding.
        **kwargs: post-processing options as :class:`VLAD`.

    Coverage: :attr:`last` ``.no_sphere`` counts, per image of the last call, the descriptors inside
    no hypersphere; :attr:`no_sphere_total` / :attr:`descriptors_total` accumulate over calls.

    Shape:
        x (B, N, D), mask (B, N) bool -> (B, K*D), or (B, d) with PCA.
    """

    def __init__(
        self,
        codebook: Codebook,
        sigma: float | Literal["auto"] = "auto",
        *,
        sigma_scale: float = 0.25,
        no_sphere: Literal["drop", "nearest"] = "drop",
        radius: Literal["max"] | float = "max",
        compile_weights: bool = False,
        **kwargs: Any,
    ) -> None:
        super().__init__(codebook, **kwargs)
        check_choice(no_sphere, "no_sphere", ("drop", "nearest"))
        self.compile_weights = bool(compile_weights)
        if sigma == "auto":
            med = codebook.stats.get("nn_dist_median")
            if med is None:
                raise ValueError(
                    "sigma='auto' needs codebook.stats['nn_dist_median']: call codebook.fit_stats() first"
                )
            value, self.sigma_rule = sigma_scale * float(med), f"auto={sigma_scale:g}x median nn distance"
        else:
            value, self.sigma_rule = float(sigma), "fixed"
        if not 0 < value < math.inf:
            raise ValueError(f"sigma: expected a finite value > 0, got {value}")
        self.register_buffer("radii", codebook.radius(radius).detach().clone().to(self.centers.dtype))
        self.register_buffer("sigma", torch.tensor(value, dtype=self.centers.dtype))
        self.no_sphere, self.radius_source = no_sphere, radius
        # Running coverage counts, kept as tensors so forward stays free of host syncs (compile).
        self.no_sphere_total = torch.zeros((), dtype=torch.long)
        self.descriptors_total = torch.zeros((), dtype=torch.long)

    def assignment(self) -> Assignment:
        return Sphere(self.radii, self.sigma, self.no_sphere, self.compile_weights)

    def encode(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> Encoding:
        enc = super().encode(x, mask)
        self.no_sphere_total = self.no_sphere_total.to(enc.no_sphere.device) + enc.no_sphere.sum()
        self.descriptors_total = self.descriptors_total.to(enc.no_sphere.device) + enc.n_descriptors.sum()
        return enc

    @property
    def coverage(self) -> float:
        """Fraction of descriptors seen so far that fell inside at least one hypersphere."""
        return 1.0 - int(self.no_sphere_total) / max(int(self.descriptors_total), 1)

    def extra_repr(self) -> str:
        return (f"sigma={float(self.sigma):.4g} ({self.sigma_rule}), radius={self.radius_source}, "
                f"no_sphere={self.no_sphere}, {'compile_weights=True, ' if self.compile_weights else ''}"
                + super().extra_repr())


ENCODERS: dict[str, type[_VLADBase]] = {"VLAD": VLAD, "RNN-VLAD": RNNVLAD, "SSA-VLAD": SSAVLAD}
_ENCODER_FORMAT = "ssavlad_torch.encoder"


def build_encoder(method: str, codebook: Codebook, **options: Any) -> _VLADBase:
    """An encoder by name (``"VLAD"``, ``"RNN-VLAD"``, ``"SSA-VLAD"``) with its keyword options."""
    check_choice(method, "method", list(ENCODERS))
    return ENCODERS[method](codebook, **options)


def encoder_options(method: str, *, power: float | None = 0.5, intra: bool = False, mass: bool = False,
                    rnn_r: int = 3, rnn_decay: float = 0.5, sigma_scale: float | None = None,
                    radius: Literal["max"] | float = "max", no_sphere: Literal["drop", "nearest"] = "drop",
                    residual_norm: bool = False, power_after_intra: bool = False,
                    ) -> dict[str, Any]:
    """The :func:`build_encoder` options of ``method`` from one flat set of settings (a sweep's
    encoder section): post-processing for all, ``r``/``decay`` for RNN-VLAD, and for SSA-VLAD the
    ``"auto"`` sigma rule at ``sigma_scale`` times the median nearest-center distance. The one
    place where a method name becomes its options.

    >>> encoder_options("SSA-VLAD", sigma_scale=0.5)["sigma"]
    'auto'
    """
    check_choice(method, "method", list(ENCODERS))
    opts: dict[str, Any] = {"power": power, "intra": intra, "mass": mass, "residual_norm": residual_norm,
                            "power_after_intra": power_after_intra}
    if method == "RNN-VLAD":
        opts |= {"r": rnn_r, "decay": rnn_decay}
    elif method == "SSA-VLAD":
        if sigma_scale is None:
            raise ValueError("sigma_scale: SSA-VLAD needs a sigma scale")
        opts |= {"sigma": "auto", "sigma_scale": float(sigma_scale), "radius": radius, "no_sphere": no_sphere}
    return opts


def save_encoder(path: Any, encoder: _VLADBase, method: str, options: dict[str, Any]) -> None:
    """Write an encoder (its buffers, PCA included, plus how to rebuild it) atomically."""
    from .._io import atomic_open

    obj = {"format": _ENCODER_FORMAT, "method": method, "options": dict(options),
           "state_dict": {k: v.detach().cpu() for k, v in encoder.state_dict().items()}}
    with atomic_open(path, "wb") as f:
        torch.save(obj, f)


def load_encoder(path: Any, codebook: Codebook) -> _VLADBase:
    """Rebuild an encoder written by :func:`save_encoder` (``weights_only`` loading: no code runs).

    Raises:
        ValueError: not an encoder file, or its centers do not match ``codebook``.
    """
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a damaged file raises many types
        raise ValueError(f"encoder file {str(path)!r} is unreadable: {type(e).__name__}: {e}") from None
    if not isinstance(obj, dict) or obj.get("format") != _ENCODER_FORMAT:
        raise ValueError(f"{str(path)!r} is not an ssavlad_torch encoder file")
    enc = build_encoder(obj["method"], codebook, **obj["options"])
    sd = obj["state_dict"]
    if tuple(sd["centers"].shape) != tuple(enc.centers.shape) or not torch.equal(
        sd["centers"].to(enc.centers.dtype), enc.centers.cpu()
    ):
        raise ValueError(f"{str(path)!r}: its centers {tuple(sd['centers'].shape)} are not this codebook's "
                         f"{tuple(enc.centers.shape)}")
    enc.load_state_dict(sd)
    return enc
