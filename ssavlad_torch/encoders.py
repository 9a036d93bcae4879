r"""VLAD, RNN-VLAD and SSA-VLAD image descriptors (paper section 2.1, Eqs. 1-6) as batched tensor ops.

All three share ONE aggregation core and differ only in the assignment weights
:math:`W \in \mathbb{R}^{B \times N \times K}` they build from the squared distances
:math:`d^2_{nk} = \lVert x_n \rVert^2 - 2 x_n \cdot c_k + \lVert c_k \rVert^2` (one GEMM, clamped at 0):

.. math::  V_k = \sum_n W_{nk} (x_n - c_k) = (W^\top X)_k - (W^\top 1)_k \, c_k

- **VLAD** (Jegou et al. 2010): :math:`W` is the one-hot of the nearest center.
- **RNN-VLAD**: each descriptor goes to its ``r`` nearest centers with rank-decaying weights
  :math:`w_j \propto \text{decay}^j` (j = 0 for the nearest), normalised to sum to 1. The paper does
  not define RNN-VLAD precisely; this multiple-assignment reading (as in rank-based multiple assignment
  for robust aggregation) is ours. ``r=1`` is VLAD.
- **SSA-VLAD** (Eqs. 2-4): a descriptor is attributed to center ``i`` when it lies inside that center's
  hypersphere, :math:`d_{ni} \le r_i` (Eq. 1 radii, or a stored quantile), and weighted by a Gaussian,

  .. math::  w_{ni} = \frac{[d_{ni} \le r_i] \exp(-d^2_{ni} / 2\sigma^2)}
                          {\sum_j [d_{nj} \le r_j] \exp(-d^2_{nj} / 2\sigma^2)} .

  The exponent is taken relative to the descriptor's smallest attributed :math:`d^2` (a softmax), which
  the normalisation cancels: SIFT :math:`d^2` is ~1e4-1e5, so the raw exponentials underflow to 0/0.
  A descriptor inside no hypersphere is dropped (``no_sphere="drop"``, the paper's rule) or given to its
  nearest center (``"nearest"``); how often that happens is counted (coverage).

Sparse weights (VLAD: 1 center, RNN-VLAD: r) are aggregated by ``index_add_`` (a gather, no dense
:math:`W`); SSA-VLAD's weights are dense and aggregated by ``bmm``. Nothing of shape (B, N, K, D) is
ever built, and work is chunked over images and descriptors so at most ``max_elems`` distance entries
exist at once.

**Post-processing** follows VLFeat's ``vl_vlad`` order, each step switchable:

1. ``mass``: divide each :math:`V_k` by its assigned weight :math:`\sum_n W_{nk}` (if > 0);
2. ``power``: signed power :math:`\text{sign}(v)|v|^\alpha` (``0.5`` = signed square root; ``None``: off);
3. ``intra``: L2-normalise each center's block :math:`V_k`;
4. ``l2``: L2-normalise the whole (K D) vector;
5. optional PCA (with whitening) to the paper's "dimension length" ``d``, then L2 again.

An image with no descriptors gets the zero vector (after every step, PCA included) and is flagged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar, Literal, NamedTuple, Sequence, Union

import torch
from torch import nn

from ._checks import check_choice
from .codebook import Codebook

__all__ = [
    "Encoding",
    "squared_distances",
    "aggregate",
    "normalize_vlad",
    "Hard",
    "Ranked",
    "Sphere",
    "encode_multi",
    "encoder_options",
    "ssa_weights",
    "vlad",
    "rnn_vlad",
    "ssa_vlad",
    "fit_pca",
    "VLAD",
    "RNNVLAD",
    "SSAVLAD",
    "ENCODERS",
    "build_encoder",
    "save_encoder",
    "load_encoder",
]

# Distance-matrix entries alive at once: 2M (8 MB in float32) keeps a chunk's several passes over
# its (b, n, K) weights in cache, which measured faster than larger chunks on CPU.
DEFAULT_MAX_ELEMS = 1 << 21


class Encoding(NamedTuple):
    """What an encoder returns besides the vectors.

    Attributes:
        vlad: (B, K*D) descriptors (or (B, d) after PCA).
        empty: (B,) bool, images with no descriptor (their vector is zero).
        n_descriptors: (B,) int64, real (unmasked) descriptors per image.
        no_sphere: (B,) int64, SSA-VLAD descriptors that fell inside no hypersphere (0 otherwise).
    """

    vlad: torch.Tensor
    empty: torch.Tensor
    n_descriptors: torch.Tensor
    no_sphere: torch.Tensor


# ---------------------------------------------------------------------------------------------
# functional core
# ---------------------------------------------------------------------------------------------
def squared_distances(x: torch.Tensor, centers: torch.Tensor) -> torch.Tensor:
    """d2[b, n, k] = |x_bn - c_k|^2 via one GEMM, clamped at 0.  x (B, N, D), centers (K, D) -> (B, N, K)."""
    B, N, D = x.shape
    c_sq = (centers * centers).sum(1)
    d2 = torch.addmm(c_sq, x.reshape(B * N, D), centers.T, alpha=-2.0).view(B, N, -1)
    return d2.add_((x * x).sum(-1, keepdim=True)).clamp_min_(0)


def _scores(x: torch.Tensor, centers: torch.Tensor) -> torch.Tensor:
    """|c_k|^2/2 - x.c_k: orders centers like d2 for each descriptor, without the |x|^2 pass."""
    B, N, D = x.shape
    half = 0.5 * (centers * centers).sum(1)
    return torch.addmm(half, x.reshape(B * N, D), centers.T, alpha=-1.0).view(B, N, -1)


def aggregate(
    x: torch.Tensor,
    centers: torch.Tensor,
    weights: torch.Tensor | tuple[float, ...],
    index: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    r"""The shared core: :math:`V = W^\top X - (W^\top 1) \odot C` and the mass :math:`W^\top 1`.

    Args:
        x: (B, N, D) descriptors.
        centers: (K, D).
        weights: dense (B, N, K) (masked rows must be zero) when ``index`` is None; otherwise one
            weight per slot, ``(w_0, .., w_{T-1})``: slot t of every descriptor carries ``w_t``.
        index: (B, N, T) int64: the center of each descriptor's slot t, or ``K`` (a discarded bin)
            for masked descriptors; None for dense ``weights``.

    Returns:
        V (B, K, D) residual sums and mass (B, K).

    The sparse form is a gather: one ``index_add_`` of the descriptor rows per slot, scaled by the
    slot's weight, into B*(K+1) bins; a dense W and any multiply over (B, N, D) are never formed.
    """
    B, N, D = x.shape
    K = centers.shape[0]
    if index is None:
        V = torch.bmm(weights.transpose(1, 2), x)
        mass = weights.sum(1)
    else:
        flat = (index + (torch.arange(B, device=x.device) * (K + 1)).view(B, 1, 1)).reshape(B * N, -1)
        xf = x.reshape(B * N, D)
        Vf = torch.zeros(B * (K + 1), D, dtype=x.dtype, device=x.device)
        mass = torch.zeros(B * (K + 1), dtype=x.dtype, device=x.device)
        for t, w in enumerate(weights):
            # index_add_ with alpha != 1 takes a slow path on CPU: add unscaled, then scale the sums.
            if w == 1.0:
                Vf.index_add_(0, flat[:, t], xf)
            else:
                Vf.add_(torch.zeros_like(Vf).index_add_(0, flat[:, t], xf), alpha=w)
            mass += w * torch.bincount(flat[:, t], minlength=B * (K + 1)).to(x.dtype)
        V, mass = Vf.view(B, K + 1, D)[:, :K], mass.view(B, K + 1)[:, :K]
    return V - mass.unsqueeze(-1) * centers, mass


def normalize_vlad(
    V: torch.Tensor,
    mass: torch.Tensor,
    *,
    power: float | None = 0.5,
    intra: bool = False,
    mass_norm: bool = False,
    l2: bool = True,
    eps: float = 1e-12,
) -> torch.Tensor:
    """Post-processing in VLFeat's order: mass, signed power, intra L2, global L2.

    Args:
        V: (B, K, D) residual sums; mass: (B, K).
        power: exponent alpha of the signed power law ``sign(v) |v|^alpha``; None: off.
        intra: L2-normalise each center's block.
        mass_norm: divide each block by its mass (where the mass is > 0).
        l2: L2-normalise the flattened vector.

    Returns:
        (B, K*D). A zero input row stays zero.
    """
    if mass_norm:
        V = V / torch.where(mass > 0, mass, torch.ones_like(mass)).unsqueeze(-1)
    if power is not None:
        V = V.sign() * (V.abs().sqrt() if power == 0.5 else V.abs().pow(power))
    if intra:
        V = V / V.norm(dim=-1, keepdim=True).clamp_min(eps)
    V = V.flatten(1)
    if l2:
        V = V / V.norm(dim=-1, keepdim=True).clamp_min(eps)
    return V


def _check_inputs(x: torch.Tensor, mask: torch.Tensor | None, centers: torch.Tensor) -> torch.Tensor:
    if x.ndim != 3 or x.shape[-1] != centers.shape[1]:
        raise ValueError(
            f"x: expected shape (B, N, D={centers.shape[1]}) (D from the codebook), got {tuple(x.shape)}"
        )
    if mask is None:
        mask = torch.ones(x.shape[:2], dtype=torch.bool, device=x.device)
    if mask.shape != x.shape[:2]:
        raise ValueError(f"mask: expected shape (B, N)={tuple(x.shape[:2])}, got {tuple(mask.shape)}")
    if mask.dtype != torch.bool:
        raise ValueError(f"mask: expected dtype torch.bool (True = real descriptor), got {mask.dtype}")
    return mask


def _finite_rows(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B, N) bool: rows free of NaN/inf (one reduction: a NaN or inf makes the row sum non-finite).
    Raises naming the images whose real descriptors are not finite."""
    finite = torch.isfinite(x.sum(-1))
    bad = mask & ~finite
    if bool(bad.any()):
        rows = torch.nonzero(bad.any(-1)).flatten().tolist()
        raise ValueError(f"x: descriptors of image(s) {rows[:10]}{' ...' if len(rows) > 10 else ''} hold NaN or inf")
    return finite


@dataclass(frozen=True)
class Hard:
    """VLAD's assignment: the one-hot of the nearest center (as sparse (index, weight) slots)."""

    needs_d2: ClassVar[bool] = False  # the ordering of |c|^2/2 - x.c is enough
    in_place: ClassVar[bool] = False  # leaves its input intact

    def __call__(self, s: torch.Tensor, mask: torch.Tensor):
        idx = s.min(-1, keepdim=True).indices  # min() beats argmin() on CPU
        return (1.0,), _discard_masked(idx, mask, s.shape[-1]), _zeros_per_image(mask)


@dataclass(frozen=True)
class Ranked:
    """RNN-VLAD's assignment: the ``r`` nearest centers with weights ``decay**rank``, summing to 1."""

    r: int = 3
    decay: float = 0.5
    needs_d2: ClassVar[bool] = False
    in_place: ClassVar[bool] = True  # overwrites its input (r passes of min, each masking the winner)

    def __post_init__(self) -> None:
        if self.r < 1:
            raise ValueError(f"r: expected >= 1, got {self.r}")
        if not 0 < self.decay <= 1:
            raise ValueError(f"decay: expected 0 < decay <= 1, got {self.decay}")

    def __call__(self, s: torch.Tensor, mask: torch.Tensor):
        if self.r > s.shape[-1]:
            raise ValueError(f"r: expected 1 <= r <= K={s.shape[-1]}, got {self.r}")
        # r passes of min() beat topk() on CPU for the small r used here (measured 1.6x at K=64).
        picks = []
        for j in range(self.r):
            i = s.min(-1, keepdim=True).indices
            picks.append(i)
            if j + 1 < self.r:
                s.scatter_(-1, i, math.inf)
        idx = torch.cat(picks, -1)
        return self.slot_weights, _discard_masked(idx, mask, s.shape[-1]), _zeros_per_image(mask)

    @property
    def slot_weights(self) -> tuple[float, ...]:
        w = [self.decay**j for j in range(self.r)]
        return tuple(v / sum(w) for v in w)


@dataclass(frozen=True)
class Sphere:
    """SSA-VLAD's assignment (Eqs. 2-4): hypersphere attribution, Gaussian weights (:func:`ssa_weights`)."""

    radii: torch.Tensor
    sigma: float | torch.Tensor
    no_sphere: Literal["drop", "nearest"] = "drop"
    needs_d2: ClassVar[bool] = True  # attribution compares true distances with the radii
    in_place: ClassVar[bool] = False  # leaves its input intact

    def __post_init__(self) -> None:
        check_choice(self.no_sphere, "no_sphere", ("drop", "nearest"))
        if isinstance(self.sigma, (int, float)) and not (0 < self.sigma < math.inf):
            raise ValueError(f"sigma: expected a finite value > 0, got {self.sigma}")

    def prepare(self, d2: torch.Tensor) -> SpherePrep:
        if self.radii.shape != d2.shape[-1:]:
            raise ValueError(f"radii: expected shape (K={d2.shape[-1]},), got {tuple(self.radii.shape)}")
        return sphere_prepare(d2, self.radii.to(d2.dtype), self.no_sphere)

    def __call__(self, d2: torch.Tensor, mask: torch.Tensor, prep: SpherePrep | None = None):
        W, miss = sphere_weights(self.prepare(d2) if prep is None else prep, mask, self.sigma)
        return W, None, miss


Assignment = Union[Hard, Ranked, Sphere]


def _discard_masked(idx: torch.Tensor, mask: torch.Tensor, K: int) -> torch.Tensor:
    """Send masked descriptors' slots to the discarded bin K."""
    return torch.where(mask.unsqueeze(-1), idx, torch.full_like(idx, K))


def _zeros_per_image(mask: torch.Tensor) -> torch.Tensor:
    return torch.zeros(mask.shape[0], dtype=torch.long, device=mask.device)


def encode_multi(
    x: torch.Tensor,
    mask: torch.Tensor | None,
    centers: torch.Tensor,
    assignments: Sequence[Assignment],
    *,
    power: float | None = 0.5,
    intra: bool = False,
    mass: bool = False,
    l2: bool = True,
    max_elems: int = DEFAULT_MAX_ELEMS,
    check: bool = True,
) -> list[Encoding]:
    """Encode one batch with several assignments at once, computing the distances ONCE per chunk.

    This is the shared driver of every encoder (one assignment) and of sweeps (VLAD, RNN-VLAD and
    SSA-VLAD at many sigmas from one distance matrix: each sigma only reweights). Work is chunked over
    images, and over descriptors when one image alone exceeds ``max_elems`` distance entries; V and the
    mass accumulate over descriptor chunks before the post-processing.

    Args:
        x: (B, N, D) descriptors; mask: (B, N) bool (True = real) or None (all real).
        centers: (K, D).
        assignments: :class:`Hard`, :class:`Ranked` and/or :class:`Sphere` instances.
        power, intra, mass, l2: post-processing, see :func:`normalize_vlad`.
        max_elems: distance entries alive at once (memory bound).
        check: raise on NaN/inf in real descriptors (a host sync; off for ``torch.compile(fullgraph)``).

    Returns:
        One :class:`Encoding` per assignment, in order.
    """
    mask = _check_inputs(x, mask, centers)
    B, N, D = x.shape
    K = centers.shape[0]
    x = x.to(centers.dtype)
    # Padding rows get zero weight; they only need zeroing when they hold NaN/inf (0 * inf = NaN).
    if not check or not bool(_finite_rows(x, mask).all()):
        x = x.masked_fill(~mask.unsqueeze(-1), 0)
    full_d2 = any(a.needs_d2 for a in assignments)
    # Assignments that overwrite the distance matrix run last; all but the very last get a copy.
    order = sorted(range(len(assignments)), key=lambda i: assignments[i].in_place)
    n_chunk = max(1, min(N, max_elems // K)) if N else 1
    b_chunk = max(1, max_elems // (max(N, 1) * K)) if n_chunk == N else 1
    outs: list[list[torch.Tensor]] = [[] for _ in assignments]
    misses: list[list[torch.Tensor]] = [[] for _ in assignments]
    for b0 in range(0, B, b_chunk):
        b = min(b_chunk, B - b0)
        acc = [(x.new_zeros(b, K, D), x.new_zeros(b, K), _zeros_per_image(mask[b0 : b0 + b])) for _ in assignments]
        for n0 in range(0, N, n_chunk):
            xc, mc = x[b0 : b0 + b, n0 : n0 + n_chunk], mask[b0 : b0 + b, n0 : n0 + n_chunk]
            s = squared_distances(xc, centers) if full_d2 else _scores(xc, centers)
            preps: dict[tuple, SpherePrep] = {}  # SSA-VLAD at several sigmas: attribution once
            for n_done, i in enumerate(order):
                a = assignments[i]
                last = n_done == len(order) - 1
                if isinstance(a, Sphere):
                    key = (id(a.radii), a.no_sphere)
                    if key not in preps:
                        preps[key] = a.prepare(s)
                    w, idx, miss = a(s, mc, preps[key])
                else:
                    w, idx, miss = a(s.clone() if a.in_place and not last else s, mc)
                v, m = aggregate(xc, centers, w, idx)
                V, M, ns = acc[i]
                acc[i] = (V + v, M + m, ns + miss)
        for i, (V, M, ns) in enumerate(acc):
            outs[i].append(normalize_vlad(V, M, power=power, intra=intra, mass_norm=mass, l2=l2))
            misses[i].append(ns)
    n_desc = mask.sum(1)
    return [
        Encoding(torch.cat(o) if o else x.new_zeros(0, K * D), n_desc == 0, n_desc,
                 torch.cat(ms) if ms else n_desc.new_zeros(0))
        for o, ms in zip(outs, misses)
    ]


def vlad(x: torch.Tensor, mask: torch.Tensor | None, centers: torch.Tensor, **kwargs: Any) -> Encoding:
    """Hard-assignment VLAD.  x (B, N, D), mask (B, N) bool or None, centers (K, D) -> (B, K*D).

    ``kwargs``: post-processing and chunking options of :func:`encode_multi`.
    """
    return encode_multi(x, mask, centers, [Hard()], **kwargs)[0]


def rnn_vlad(
    x: torch.Tensor, mask: torch.Tensor | None, centers: torch.Tensor, *, r: int = 3, decay: float = 0.5,
    **kwargs: Any,
) -> Encoding:
    """RNN-VLAD: each descriptor to its ``r`` nearest centers, weights ``decay**rank`` normalised to 1.

    x (B, N, D), mask (B, N) bool or None, centers (K, D) -> (B, K*D).
    """
    return encode_multi(x, mask, centers, [Ranked(r, decay)], **kwargs)[0]


class SpherePrep(NamedTuple):
    """What every sigma of SSA-VLAD shares for one block of squared distances (:func:`sphere_prepare`)."""

    base: torch.Tensor      # (B, N, K) d2 - m inside the spheres, about finfo.max / 4 outside
    inside: torch.Tensor    # (B, N, K) 1.0 inside the descriptor's attributed spheres, 0.0 outside
    covered: torch.Tensor   # (B, N, 1) bool: the descriptor lies in at least one sphere
    nearest: torch.Tensor | None  # (B, N, 1) nearest center (for no_sphere="nearest")


def sphere_prepare(d2: torch.Tensor, radii: torch.Tensor, no_sphere: Literal["drop", "nearest"] = "drop") -> SpherePrep:
    """The sigma-independent half of :func:`ssa_weights`: hypersphere attribution (Eq. 2) and the
    shift ``m`` (the descriptor's smallest attributed ``d2``). ``d2`` (B, N, K) is left intact.

    Masks are float arithmetic, not boolean indexing: on CPU, ``masked_fill_`` and ``where`` with a
    bool mask measured 10x slower than a multiply by a 0/1 float tensor."""
    nearest = d2.min(-1, keepdim=True).indices if no_sphere == "nearest" else None
    # The training point that set a radius (Eq. 1) lies exactly on its sphere; the GEMM expansion of
    # d2 rounds (~1e-6 relative in float32), so without a little slack such points would fall out.
    limit = radii * radii * (1.0 + 32.0 * torch.finfo(d2.dtype).eps)
    outside = (d2 - limit).sign_().clamp_min_(0.0)  # 1 where d2 > limit, else 0
    big = torch.finfo(d2.dtype).max / 4  # d2 + big stays finite and above every real d2
    base = torch.addcmul(d2, outside, torch.tensor(big, dtype=d2.dtype, device=d2.device))
    m = base.amin(-1, keepdim=True)  # smallest attributed d2
    covered = m < big / 2
    # Outside the spheres base stays about big: -gamma * base clamps to the floor (or overflows to
    # -inf, which the clamp also floors), and the inside multiply then zeroes those weights exactly.
    base.sub_(m * covered.to(d2.dtype))
    inside = outside.neg_().add_(1.0)
    return SpherePrep(base, inside, covered, nearest)


def sphere_weights(prep: SpherePrep, mask: torch.Tensor, sigma: torch.Tensor | float) -> tuple[torch.Tensor, torch.Tensor]:
    """The sigma-dependent half of :func:`ssa_weights` (Eqs. 3-4) from :func:`sphere_prepare`; any
    number of sigmas reuse one preparation."""
    gamma = 0.5 / torch.as_tensor(sigma, dtype=prep.base.dtype, device=prep.base.device) ** 2
    # exp() of very negative arguments (and of -inf) takes a slow path on CPU (~25x); weights below
    # the smallest normal float are zero for the sum anyway, so clamp first, then zero the entries
    # outside the hyperspheres exactly (the mask multiply).
    W = (prep.base * -gamma).clamp_min_(math.log(torch.finfo(prep.base.dtype).tiny) + 1.0).exp_().mul_(prep.inside)
    total = W.sum(-1, keepdim=True)
    W.mul_(mask.unsqueeze(-1).to(W.dtype) / total.clamp_min(torch.finfo(W.dtype).tiny))
    uncovered = mask.unsqueeze(-1) & ~prep.covered
    if prep.nearest is not None:
        W.scatter_add_(-1, prep.nearest, uncovered.to(W.dtype))
    return W, uncovered.squeeze(-1).sum(1)


def ssa_weights(
    d2: torch.Tensor,
    mask: torch.Tensor,
    radii: torch.Tensor,
    sigma: torch.Tensor | float,
    no_sphere: Literal["drop", "nearest"] = "drop",
) -> tuple[torch.Tensor, torch.Tensor]:
    """SSA-VLAD soft weights (Eqs. 2-4) from squared distances.

    ``w = [d <= r] exp(-(d2 - m) / 2 sigma^2)``, L1-normalised, where ``m`` is the descriptor's smallest
    attributed ``d2``: the shift cancels in the normalisation and keeps the largest weight at exactly 1,
    so nothing underflows to 0/0. :func:`sphere_prepare` then :func:`sphere_weights`; a sweep over
    sigmas prepares once.

    Args:
        d2: (B, N, K) squared distances (left intact); mask: (B, N) bool; radii: (K,);
            sigma: finite, > 0.
        no_sphere: what a descriptor inside no hypersphere does: ``"drop"`` (zero weights) or
            ``"nearest"`` (one-hot of its nearest center).

    Returns:
        W (B, N, K), each real row summing to 1 (or 0 when dropped), and the per-image count (B,) of
        real descriptors inside no hypersphere.
    """
    return sphere_weights(sphere_prepare(d2, radii, no_sphere), mask, sigma)


def ssa_vlad(
    x: torch.Tensor,
    mask: torch.Tensor | None,
    centers: torch.Tensor,
    radii: torch.Tensor,
    sigma: torch.Tensor | float,
    *,
    no_sphere: Literal["drop", "nearest"] = "drop",
    **kwargs: Any,
) -> Encoding:
    """SSA-VLAD: hypersphere attribution and Gaussian weights (Eqs. 2-6).

    x (B, N, D), mask (B, N) bool or None, centers (K, D), radii (K,), sigma > 0 -> (B, K*D).
    ``kwargs``: post-processing and chunking options of :func:`encode_multi`.
    """
    return encode_multi(x, mask, centers, [Sphere(radii, sigma, no_sphere)], **kwargs)[0]


def fit_pca(
    vectors: torch.Tensor, dim: int, *, whiten: bool = True, eps: float = 1e-9
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """PCA of training descriptors (rows of ``vectors``), computed in float64.

    Uses the (n x n) Gram matrix when there are fewer vectors than dimensions (the usual case for
    VLAD, K*D = 8192-32768), so it never forms a (K*D x K*D) covariance.

    Args:
        vectors: (n, F) training vectors; dim: output dimension, ``1 <= dim <= min(n - 1, F)``.
        whiten: scale each component by ``1 / sqrt(eigenvalue + eps)``.

    Returns:
        mean (F,), projection (dim, F) (rows = components, whitening folded in), eigenvalues (dim,).
    """
    n, F = vectors.shape
    if not 1 <= dim <= min(n - 1, F):
        raise ValueError(f"dim: PCA of {n} vectors in {F} dimensions gives 1..{min(n - 1, F)} components, got {dim}")
    v = vectors.to(torch.float64)
    mean = v.mean(0)
    c = v - mean
    if n <= F:
        evals, evecs = torch.linalg.eigh(c @ c.T)  # ascending
        evals, evecs = evals.flip(0)[:dim].clamp_min(0), evecs.flip(1)[:, :dim]
        comps = (c.T @ evecs) / evals.sqrt().clamp_min(1e-30)  # (F, dim), unit columns
        evals = evals / (n - 1)
    else:
        evals, evecs = torch.linalg.eigh(c.T @ c / (n - 1))
        evals, comps = evals.flip(0)[:dim].clamp_min(0), evecs.flip(1)[:, :dim]
    proj = comps.T
    if whiten:
        proj = proj / (evals + eps).sqrt().unsqueeze(1)
    return mean.to(vectors.dtype), proj.to(vectors.dtype), evals.to(vectors.dtype)


# ---------------------------------------------------------------------------------------------
# modules
# ---------------------------------------------------------------------------------------------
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
        max_elems: int = DEFAULT_MAX_ELEMS,
        check_inputs: bool = True,
    ) -> None:
        super().__init__()
        if not isinstance(codebook, Codebook):
            raise TypeError(f"codebook: expected a Codebook, got {type(codebook).__name__}")
        self.register_buffer("centers", codebook.centers.detach().clone())
        self.power, self.intra, self.mass, self.l2 = power, intra, mass, l2
        self.max_elems, self.check_inputs = int(max_elems), bool(check_inputs)
        self.register_buffer("pca_mean", None)
        self.register_buffer("pca_proj", None)
        self.pca_explained: float | None = None  # variance fraction kept by the fitted PCA
        self.last: Encoding | None = None  # stats of the last forward (empty rows, coverage)
        self.feature_type = codebook.meta.get("feature_type")

    @property
    def K(self) -> int:
        return int(self.centers.shape[0])

    @property
    def D(self) -> int:
        return int(self.centers.shape[1])

    @property
    def out_dim(self) -> int:
        return int(self.pca_proj.shape[0]) if self.pca_proj is not None else self.K * self.D

    def norm_kwargs(self) -> dict[str, Any]:
        """The post-processing and chunking options, as :func:`encode_multi` takes them."""
        return {"power": self.power, "intra": self.intra, "mass": self.mass, "l2": self.l2,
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
    def fit_pca(self, x: torch.Tensor, mask: torch.Tensor | None, dim: int, *, whiten: bool = True) -> torch.Tensor:
        """Fit the optional PCA ("dimension length" ``dim``) on training images and store it in buffers.

        Args:
            x (B, N, D), mask (B, N): local descriptors of the training images (B > dim).
            dim: output dimension; whiten: PCA-whitening (then L2, Jegou & Chum 2012).

        Returns:
            The eigenvalues (dim,) of the kept components; :attr:`pca_explained` holds the fraction
            of the training vectors' variance they keep.
        """
        self.pca_mean, self.pca_proj = None, None
        enc = self._raw(x, mask, self.centers.to(torch.float64 if self.centers.dtype == torch.float64 else torch.float32))
        return self.fit_pca_vectors(enc.vlad[~enc.empty], dim, whiten=whiten)

    @torch.no_grad()
    def fit_pca_vectors(self, v: torch.Tensor, dim: int, *, whiten: bool = True) -> torch.Tensor:
        """:meth:`fit_pca` from raw encodings ``v`` (n, K*D) of training images (zero rows, images
        without features, are left out). Returns the eigenvalues (dim,)."""
        v = v[v.abs().sum(-1) > 0]
        mean, proj, evals = fit_pca(v, dim, whiten=whiten)
        total = float(((v.double() - v.double().mean(0)) ** 2).sum()) / max(v.shape[0] - 1, 1)
        self.pca_explained = float(evals.sum()) / total if total > 0 else float("nan")
        self.pca_mean = mean.to(self.centers.dtype)
        self.pca_proj = proj.to(self.centers.dtype)
        return evals

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):  # type: ignore[override]
        # A saved PCA creates the (initially absent) buffers of the right shape before loading.
        for name in ("pca_mean", "pca_proj"):
            t = state_dict.get(prefix + name)
            if t is not None and getattr(self, name) is None:
                setattr(self, name, torch.empty_like(t, dtype=self.centers.dtype, device=self.centers.device))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def extra_repr(self) -> str:
        pca = f", pca={self.out_dim}" if self.pca_proj is not None else ""
        return (f"K={self.K}, D={self.D}, power={self.power}, intra={self.intra}, mass={self.mass}, "
                f"l2={self.l2}{pca}")


class VLAD(_VLADBase):
    """Hard-assignment VLAD as an ``nn.Module``.

    Args:
        codebook: the :class:`~ssavlad_torch.codebook.Codebook` (its centers become a buffer).
        power, intra, mass, l2: post-processing (see the module docstring; ``power=None``: off).
        max_elems: distance-matrix entries alive at once (memory bound).

    Shape:
        x (B, N, D), mask (B, N) bool -> (B, K*D), or (B, d) with PCA.

    Example::

        >>> enc = VLAD(codebook)                      # doctest: +SKIP
        >>> v = enc(x, mask)                          # doctest: +SKIP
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
        **kwargs: Any,
    ) -> None:
        super().__init__(codebook, **kwargs)
        check_choice(no_sphere, "no_sphere", ("drop", "nearest"))
        if sigma == "auto":
            med = codebook.stats.get("nn_dist_median")
            if med is None:
                raise ValueError("sigma='auto' needs codebook.stats['nn_dist_median']: call codebook.fit_stats() first")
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
        return Sphere(self.radii, self.sigma, self.no_sphere)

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
                f"no_sphere={self.no_sphere}, " + super().extra_repr())


ENCODERS: dict[str, type[_VLADBase]] = {"VLAD": VLAD, "RNN-VLAD": RNNVLAD, "SSA-VLAD": SSAVLAD}
_ENCODER_FORMAT = "ssavlad_torch.encoder"


def build_encoder(method: str, codebook: Codebook, **options: Any) -> _VLADBase:
    """An encoder by name (``"VLAD"``, ``"RNN-VLAD"``, ``"SSA-VLAD"``) with its keyword options."""
    check_choice(method, "method", list(ENCODERS))
    return ENCODERS[method](codebook, **options)


def encoder_options(method: str, *, power: float | None = 0.5, intra: bool = False, mass: bool = False,
                    rnn_r: int = 3, rnn_decay: float = 0.5, sigma_scale: float | None = None,
                    radius: Literal["max"] | float = "max", no_sphere: Literal["drop", "nearest"] = "drop",
                    ) -> dict[str, Any]:
    """The :func:`build_encoder` options of ``method`` from one flat set of settings (a sweep's
    encoder section): post-processing for all, ``r``/``decay`` for RNN-VLAD, and for SSA-VLAD the
    ``"auto"`` sigma rule at ``sigma_scale`` times the median nearest-center distance. The one
    place where a method name becomes its options.

    >>> encoder_options("SSA-VLAD", sigma_scale=0.5)["sigma"]
    'auto'
    """
    check_choice(method, "method", list(ENCODERS))
    opts: dict[str, Any] = {"power": power, "intra": intra, "mass": mass}
    if method == "RNN-VLAD":
        opts |= {"r": rnn_r, "decay": rnn_decay}
    elif method == "SSA-VLAD":
        if sigma_scale is None:
            raise ValueError("sigma_scale: SSA-VLAD needs a sigma scale")
        opts |= {"sigma": "auto", "sigma_scale": float(sigma_scale), "radius": radius, "no_sphere": no_sphere}
    return opts


def save_encoder(path: Any, encoder: _VLADBase, method: str, options: dict[str, Any]) -> None:
    """Write an encoder (its buffers, PCA included, plus how to rebuild it) atomically."""
    from ._io import atomic_open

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
