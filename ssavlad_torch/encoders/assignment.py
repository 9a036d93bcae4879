r"""The assignment rules: which centers a descriptor goes to, and with which weight (Eqs. 2-4).

Each rule is a small frozen dataclass that :func:`~ssavlad_torch.encoders.aggregation.encode_multi`
calls on one chunk of distances. A rule returns ``(weights, index, no_sphere)``: sparse rules give one
weight per slot and an (B, N, T) ``index`` of centers, the dense rule a (B, N, K) ``weights`` and
``index=None``; ``no_sphere`` (B,) counts descriptors inside no hypersphere.

- :class:`Hard` (VLAD, Jegou et al. 2010): the one-hot of the nearest center.
- :class:`Ranked` (RNN-VLAD): the ``r`` nearest centers with rank-decaying weights
  :math:`w_j \propto \text{decay}^j` (j = 0 for the nearest), normalised to sum to 1. The paper does
  not define RNN-VLAD precisely; this multiple-assignment reading is ours. ``r=1`` is VLAD. The r
  picks are :func:`ranked_by_argmin` (ties to the lower index, as r passes of ``torch.min``).
- :class:`Sphere` (SSA-VLAD, Eqs. 2-4): a descriptor is attributed to center ``i`` when it lies
  inside that center's hypersphere, :math:`d_{ni} \le r_i` (Eq. 2, with the Eq. 1 radii or a stored
  quantile), and weighted by a Gaussian (Eq. 3), normalised over its attributed centers (Eq. 4):

  .. math::  w_{ni} = \frac{[d_{ni} \le r_i] \exp(-d^2_{ni} / 2\sigma^2)}
                          {\sum_j [d_{nj} \le r_j] \exp(-d^2_{nj} / 2\sigma^2)} .

  The exponent is taken relative to the descriptor's smallest attributed :math:`d^2` (a softmax), which
  the normalisation cancels: SIFT :math:`d^2` is ~1e4-1e5, so the raw exponentials underflow to 0/0.
  A descriptor inside no hypersphere is dropped (``no_sphere="drop"``, the paper's rule) or given to its
  nearest center (``"nearest"``); how often that happens is counted (coverage). The sigma-independent
  half (:func:`sphere_prepare`) is computed once for any number of sigmas (:func:`sphere_weights`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, Literal, NamedTuple, Union

import torch

from .._checks import check_choice

__all__ = ["Hard", "Ranked", "Sphere", "Assignment", "SpherePrep", "sphere_prepare", "sphere_weights",
           "ssa_weights", "argmin_first", "ranked_by_argmin"]

# What a sparse rule returns: one weight per slot, the (B, N, T) centers of the slots, and (B,) misses.
SparseSlots = tuple[tuple[float, ...], torch.Tensor, torch.Tensor]


def _discard_masked(idx: torch.Tensor, mask: torch.Tensor, K: int) -> torch.Tensor:
    """``idx`` (B, N, T) with the slots of masked descriptors (``mask`` (B, N) False) sent to bin K."""
    return torch.where(mask.unsqueeze(-1), idx, torch.full_like(idx, K))


def _zeros_per_image(mask: torch.Tensor) -> torch.Tensor:
    """(B,) int64 zeros on ``mask``'s device: the no-sphere count of rules without spheres."""
    return torch.zeros(mask.shape[0], dtype=torch.long, device=mask.device)


def argmin_first(s: torch.Tensor, scratch: torch.Tensor | None = None) -> torch.Tensor:
    """(..., 1) int64 index of the smallest entry along the last dim of ``s`` (the first one on ties,
    as ``torch.min``), ``s`` finite or +inf; ``scratch`` an optional buffer of ``s``'s shape.

    ``torch.min(dim)`` and ``argmin`` run a scalar index reduction on CPU (measured 3.4 ms for
    32000 x 64 floats); this takes the vectorised ``amin``, marks the minima by ``s != min``
    written as floats (exactly 0 there, 1 elsewhere, one pass), and reads the first one as the
    ``amin`` of ``k + K marks`` (integers, exact in floating point for K < 2^24): about 2 ms.

    >>> argmin_first(torch.tensor([[3.0, 1.0, 2.0, 1.0], [0.0, 5.0, 0.0, 7.0]]))
    tensor([[1],
            [0]])
    """
    K = s.shape[-1]
    m = s.amin(-1, keepdim=True)
    # 0 at the minima, 1 elsewhere, written as floats in one pass (sub + sign measured as two)
    marks = torch.ne(s, m, out=torch.empty_like(s) if scratch is None else scratch)
    k = torch.arange(K, dtype=s.dtype, device=s.device)
    return torch.add(k, marks, alpha=K, out=marks).amin(-1, keepdim=True).long()


def ranked_by_argmin(s: torch.Tensor, r: int, scratch: torch.Tensor | None = None) -> torch.Tensor:
    """(..., r) int64: the ``r`` smallest entries of each row of ``s`` (..., K), smallest first, ties
    to the lower index, as r passes of ``torch.min``; ``s`` is overwritten (each pick but the last
    becomes +inf), ``scratch`` an optional buffer of its shape.

    r passes of :func:`argmin_first` (no index reduction), each sending its winner to +inf through
    a flat index; no host sync, so ``torch.compile`` traces it. CPU ``topk`` / ``sort`` /
    ``kthvalue`` and a matrix-vector marking of the minima were measured slower at two threads
    (docs/benchmarks.md).

    >>> ranked_by_argmin(torch.tensor([[3.0, 1.0, 2.0, 1.0], [0.0, 5.0, 4.0, 7.0]]), 3)   # a tie: 1, 3
    tensor([[1, 3, 2],
            [0, 2, 1]])
    """
    K = s.shape[-1]
    flat = s.view(-1)
    rows = torch.arange(0, flat.numel(), K, device=s.device).view(*s.shape[:-1], 1)
    scratch = torch.empty_like(s) if scratch is None else scratch
    picks = []
    for j in range(r):
        i = argmin_first(s, scratch)
        picks.append(i)
        if j + 1 < r:
            flat.index_fill_(0, (i + rows).view(-1), math.inf)
    return torch.cat(picks, -1)


@dataclass(frozen=True)
class Hard:
    """VLAD's assignment: the one-hot of the nearest center (as sparse (index, weight) slots).

    Called with scores ``s`` (B, N, K) ordered like d2 and ``mask`` (B, N); returns ``((1.0,), index
    (B, N, 1), zeros (B,))``.

    >>> w, idx, miss = Hard()(torch.tensor([[[3.0, 1.0, 2.0]]]), torch.tensor([[True]]))
    >>> w, idx, miss
    ((1.0,), tensor([[[1]]]), tensor([0]))
    """

    needs_d2: ClassVar[bool] = False  # the ordering of |c|^2/2 - x.c is enough
    in_place: ClassVar[bool] = False  # leaves its input intact

    def __call__(self, s: torch.Tensor, mask: torch.Tensor,
                 scratch: torch.Tensor | None = None) -> SparseSlots:
        idx = argmin_first(s, scratch)
        return (1.0,), _discard_masked(idx, mask, s.shape[-1]), _zeros_per_image(mask)


@dataclass(frozen=True)
class Ranked:
    """RNN-VLAD's assignment: the ``r`` nearest centers with weights ``decay**rank``, summing to 1.

    Called with scores ``s`` (B, N, K) (overwritten) and ``mask`` (B, N); returns
    ``(slot_weights, index (B, N, r), zeros (B,))``, nearest center first.

    >>> Ranked(r=3, decay=0.5).slot_weights     # 1 : 1/2 : 1/4, normalised
    (0.5714285714285714, 0.2857142857142857, 0.14285714285714285)
    >>> Ranked(r=2)(torch.tensor([[[3.0, 1.0, 2.0]]]), torch.tensor([[True]]))[1]
    tensor([[[1, 2]]])
    """

    r: int = 3
    decay: float = 0.5
    needs_d2: ClassVar[bool] = False
    in_place: ClassVar[bool] = True  # overwrites its input (each pick is sent to +inf)

    def __post_init__(self) -> None:
        if self.r < 1:
            raise ValueError(f"r: expected >= 1, got {self.r}")
        if not 0 < self.decay <= 1:
            raise ValueError(f"decay: expected 0 < decay <= 1, got {self.decay}")

    def __call__(self, s: torch.Tensor, mask: torch.Tensor,
                 scratch: torch.Tensor | None = None) -> SparseSlots:
        if self.r > s.shape[-1]:
            raise ValueError(f"r: expected 1 <= r <= K={s.shape[-1]}, got {self.r}")
        idx = ranked_by_argmin(s, self.r, scratch)
        return self.slot_weights, _discard_masked(idx, mask, s.shape[-1]), _zeros_per_image(mask)

    @property
    def slot_weights(self) -> tuple[float, ...]:
        """The weight of rank 0, 1, .., r-1: ``decay**j`` normalised to sum to 1."""
        w = [self.decay**j for j in range(self.r)]
        return tuple(v / sum(w) for v in w)


class SpherePrep(NamedTuple):
    """What every sigma of SSA-VLAD shares for one block of squared distances (:func:`sphere_prepare`)."""

    base: torch.Tensor      # (B, N, K) d2 inside the spheres, d2 + about finfo.max / 4 outside
    shift: torch.Tensor     # (B, N, 1) the smallest attributed d2 (0 for a descriptor in no sphere)
    covered: torch.Tensor   # (B, N, 1) bool: the descriptor lies in at least one sphere
    nearest: torch.Tensor | None  # (B, N, 1) nearest center (for no_sphere="nearest")


def _big(dtype: torch.dtype) -> float:
    """The penalty added outside the spheres: d2 + big stays finite and above every real d2."""
    return torch.finfo(dtype).max / 4


def sphere_prepare(
    d2: torch.Tensor, radii: torch.Tensor, no_sphere: Literal["drop", "nearest"] = "drop",
    inplace: bool = False, scratch: torch.Tensor | None = None,
) -> SpherePrep:
    """The sigma-independent half of :func:`ssa_weights`: hypersphere attribution (Eq. 2) and the
    shift (the descriptor's smallest attributed ``d2``). ``d2`` (B, N, K) is left intact unless
    ``inplace`` (then it becomes ``base``); ``radii`` (K,); ``scratch``: an optional buffer of
    ``d2``'s shape, overwritten.

    Three passes over (B, N, K): the outside indicator ``d2 > limit`` written as 0/1 floats by
    ``torch.gt(..., out=)`` (one pass; a bool mask with ``where``/``masked_fill_`` measured 10x
    slower, and ``sub``/``sign``/``clamp`` three passes), the penalty added with ``alpha``, and
    ``amin``.

    >>> prep = sphere_prepare(torch.tensor([[[1.0, 4.0, 9.0]]]), torch.tensor([2.0, 2.0, 2.0]))
    >>> prep.base[..., :2], prep.shift           # inside spheres 0 and 1; the nearest d2 is 1
    (tensor([[[1., 4.]]]), tensor([[[1.]]]))
    """
    nearest = argmin_first(d2, scratch) if no_sphere == "nearest" else None
    # The training point that set a radius (Eq. 1) lies exactly on its sphere; the GEMM expansion of
    # d2 rounds (~1e-6 relative in float32), so without a little slack such points would fall out.
    limit = radii * radii * (1.0 + 32.0 * torch.finfo(d2.dtype).eps)
    outside = torch.gt(d2, limit, out=torch.empty_like(d2) if scratch is None else scratch)  # 1: d2 > limit
    big = _big(d2.dtype)
    base = d2.add_(outside, alpha=big) if inplace else torch.add(d2, outside, alpha=big)
    m = base.amin(-1, keepdim=True)  # smallest attributed d2
    covered = m < big / 2
    return SpherePrep(base, m * covered.to(d2.dtype), covered, nearest)


def sphere_weights(
    prep: SpherePrep, mask: torch.Tensor, sigma: torch.Tensor | float, out: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The sigma-dependent half of :func:`ssa_weights` (Eqs. 3-4) from :func:`sphere_prepare`; any
    number of sigmas reuse one preparation.

    Args:
        prep: the attribution of (B, N, K) distances; mask: (B, N) bool; sigma: finite, > 0.
        out: optional (B, N, K) buffer for W (``prep.base`` itself when nothing else needs it).

    Returns:
        W (B, N, K) and the per-image count (B,) of real descriptors inside no hypersphere.

    Passes over (B, N, K): the scaled, shifted exponent (one ``add``), ``exp2``, sum,
    normalise. The exponent is taken base 2 (``gamma / ln 2``): ``exp2`` measured about 2x faster than
    ``exp`` here and has no slow path for very negative arguments (``exp`` is ~12x slower there), so
    the entries outside the spheres, ``-gamma (d2 + finfo.max / 4 - m)``, come out exactly 0 without a
    clamp or threshold pass (for any ``sigma`` below ~1e17 in float32). An attributed entry whose
    weight falls below ``tiny`` (~1e-38 of the largest) becomes a denormal or 0: nothing measurable.
    """
    base = prep.base
    g2 = (0.5 / math.log(2.0)) / torch.as_tensor(sigma, dtype=base.dtype, device=base.device) ** 2
    # the exponent g2 (m - base) <= 0 in one pass: add(g2 m, base, alpha=-g2) with a Python scalar
    # (addcmul with a tensor scalar measured 3x slower in eager); a compiled graph keeps the tensor
    # (no host sync) and fuses the passes anyway
    if torch.compiler.is_compiling():
        W = torch.addcmul(prep.shift * g2, base, -g2, out=out)
    else:
        W = torch.add(prep.shift * g2, base, alpha=-float(g2), out=out)
    W.exp2_()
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

    >>> d2, radii = torch.tensor([[[1.0, 3.0, 9.0], [9.0, 9.0, 9.0]]]), torch.full((3,), 2.0)
    >>> W, miss = ssa_weights(d2, torch.tensor([[True, True]]), radii, sigma=1.0)
    >>> W                                         # exp(0) : exp(-1), normalised; the 2nd is dropped
    tensor([[[0.7311, 0.2689, 0.0000],
             [0.0000, 0.0000, 0.0000]]])
    >>> miss
    tensor([1])
    """
    return sphere_weights(sphere_prepare(d2, radii, no_sphere), mask, sigma)


@dataclass(frozen=True)
class Sphere:
    """SSA-VLAD's assignment (Eqs. 2-4): hypersphere attribution, Gaussian weights (:func:`ssa_weights`).

    Called with squared distances ``d2`` (B, N, K) and ``mask`` (B, N) (and optionally a shared
    :class:`SpherePrep`); returns ``(W (B, N, K), None, no_sphere (B,))``. ``radii``: (K,).
    ``compiled``: the same weights from one ``torch.compile``'d kernel per block
    (:func:`~ssavlad_torch.encoders.sphere_fused.sphere_weights_compiled`; no shared preparation).
    """

    radii: torch.Tensor
    sigma: float | torch.Tensor
    no_sphere: Literal["drop", "nearest"] = "drop"
    compiled: bool = False  # the weights in one compiled kernel (encoders/sphere_fused.py)
    needs_d2: ClassVar[bool] = True  # attribution compares true distances with the radii

    @property
    def in_place(self) -> bool:
        """Eager: prepare(inplace=True) overwrites d2 (the driver decides); compiled: d2 is left intact."""
        return not self.compiled

    def __post_init__(self) -> None:
        check_choice(self.no_sphere, "no_sphere", ("drop", "nearest"))
        if isinstance(self.sigma, (int, float)) and not (0 < self.sigma < math.inf):
            raise ValueError(f"sigma: expected a finite value > 0, got {self.sigma}")

    @property
    def prep_key(self) -> tuple[int, str]:
        """Rules with the same key share one :class:`SpherePrep` (SSA-VLAD at several sigmas)."""
        return id(self.radii), self.no_sphere

    def prepare(self, d2: torch.Tensor, inplace: bool = False, scratch: torch.Tensor | None = None,
                ) -> SpherePrep:
        """:func:`sphere_prepare` of ``d2`` (B, N, K) with this rule's radii, shared by every sigma;
        ``inplace``: ``d2`` becomes the preparation's ``base`` (no copy); ``scratch``: a buffer."""
        if self.radii.shape != d2.shape[-1:]:
            raise ValueError(f"radii: expected shape (K={d2.shape[-1]},), got {tuple(self.radii.shape)}")
        return sphere_prepare(d2, self.radii.to(d2.dtype), self.no_sphere, inplace, scratch)

    def __call__(
        self, d2: torch.Tensor, mask: torch.Tensor, prep: SpherePrep | None = None,
        out: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, None, torch.Tensor]:
        """W from ``d2`` (left intact) or from a shared ``prep``; ``out``: W's buffer (may be
        ``prep.base`` for the last sigma of a preparation)."""
        if self.compiled:
            from .sphere_fused import sphere_weights_compiled  # (it imports this module)

            if self.radii.shape != d2.shape[-1:]:
                raise ValueError(f"radii: expected shape (K={d2.shape[-1]},), got {tuple(self.radii.shape)}")
            W, miss = sphere_weights_compiled(d2, mask, self.radii.to(d2.dtype), self.sigma,
                                              self.no_sphere == "nearest")
            return W, None, miss
        W, miss = sphere_weights(self.prepare(d2) if prep is None else prep, mask, self.sigma, out)
        return W, None, miss


Assignment = Union[Hard, Ranked, Sphere]
