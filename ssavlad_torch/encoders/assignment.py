r"""The assignment rules: which centers a descriptor goes to, and with which weight (Eqs. 2-4).

Each rule is a small frozen dataclass that :func:`~ssavlad_torch.encoders.aggregation.encode_multi`
calls on one chunk of distances. A rule returns ``(weights, index, no_sphere)``: sparse rules give one
weight per slot and an (B, N, T) ``index`` of centers, the dense rule a (B, N, K) ``weights`` and
``index=None``; ``no_sphere`` (B,) counts descriptors inside no hypersphere.

- :class:`Hard` (VLAD, Jegou et al. 2010): the one-hot of the nearest center.
- :class:`Ranked` (RNN-VLAD): the ``r`` nearest centers with rank-decaying weights
  :math:`w_j \propto \text{decay}^j` (j = 0 for the nearest), normalised to sum to 1. The paper does
  not define RNN-VLAD precisely; this multiple-assignment reading is ours. ``r=1`` is VLAD.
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
           "ssa_weights"]

# What a sparse rule returns: one weight per slot, the (B, N, T) centers of the slots, and (B,) misses.
SparseSlots = tuple[tuple[float, ...], torch.Tensor, torch.Tensor]


def _discard_masked(idx: torch.Tensor, mask: torch.Tensor, K: int) -> torch.Tensor:
    """``idx`` (B, N, T) with the slots of masked descriptors (``mask`` (B, N) False) sent to bin K."""
    return torch.where(mask.unsqueeze(-1), idx, torch.full_like(idx, K))


def _zeros_per_image(mask: torch.Tensor) -> torch.Tensor:
    """(B,) int64 zeros on ``mask``'s device: the no-sphere count of rules without spheres."""
    return torch.zeros(mask.shape[0], dtype=torch.long, device=mask.device)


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

    def __call__(self, s: torch.Tensor, mask: torch.Tensor) -> SparseSlots:
        idx = s.min(-1, keepdim=True).indices  # min() beats argmin() on CPU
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
    in_place: ClassVar[bool] = True  # overwrites its input (r passes of min, each masking the winner)

    def __post_init__(self) -> None:
        if self.r < 1:
            raise ValueError(f"r: expected >= 1, got {self.r}")
        if not 0 < self.decay <= 1:
            raise ValueError(f"decay: expected 0 < decay <= 1, got {self.decay}")

    def __call__(self, s: torch.Tensor, mask: torch.Tensor) -> SparseSlots:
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
        """The weight of rank 0, 1, .., r-1: ``decay**j`` normalised to sum to 1."""
        w = [self.decay**j for j in range(self.r)]
        return tuple(v / sum(w) for v in w)


class SpherePrep(NamedTuple):
    """What every sigma of SSA-VLAD shares for one block of squared distances (:func:`sphere_prepare`)."""

    base: torch.Tensor      # (B, N, K) d2 - m inside the spheres, about finfo.max / 4 outside
    inside: torch.Tensor    # (B, N, K) 1.0 inside the descriptor's attributed spheres, 0.0 outside
    covered: torch.Tensor   # (B, N, 1) bool: the descriptor lies in at least one sphere
    nearest: torch.Tensor | None  # (B, N, 1) nearest center (for no_sphere="nearest")


def sphere_prepare(
    d2: torch.Tensor, radii: torch.Tensor, no_sphere: Literal["drop", "nearest"] = "drop"
) -> SpherePrep:
    """The sigma-independent half of :func:`ssa_weights`: hypersphere attribution (Eq. 2) and the
    shift ``m`` (the descriptor's smallest attributed ``d2``). ``d2`` (B, N, K) is left intact;
    ``radii`` (K,).

    Masks are float arithmetic, not boolean indexing: on CPU, ``masked_fill_`` and ``where`` with a
    bool mask measured 10x slower than a multiply by a 0/1 float tensor.

    >>> prep = sphere_prepare(torch.tensor([[[1.0, 4.0, 9.0]]]), torch.tensor([2.0, 2.0, 2.0]))
    >>> prep.inside, prep.base[..., :2]          # inside spheres 0 and 1; d2 - 1 there
    (tensor([[[1., 1., 0.]]]), tensor([[[0., 3.]]]))
    """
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


def sphere_weights(
    prep: SpherePrep, mask: torch.Tensor, sigma: torch.Tensor | float
) -> tuple[torch.Tensor, torch.Tensor]:
    """The sigma-dependent half of :func:`ssa_weights` (Eqs. 3-4) from :func:`sphere_prepare`; any
    number of sigmas reuse one preparation.

    Args:
        prep: the attribution of (B, N, K) distances; mask: (B, N) bool; sigma: finite, > 0.

    Returns:
        W (B, N, K) and the per-image count (B,) of real descriptors inside no hypersphere.
    """
    gamma = 0.5 / torch.as_tensor(sigma, dtype=prep.base.dtype, device=prep.base.device) ** 2
    # exp() of very negative arguments (and of -inf) takes a slow path on CPU (~25x); weights below
    # the smallest normal float are zero for the sum anyway, so clamp first, then zero the entries
    # outside the hyperspheres exactly (the mask multiply).
    floor = math.log(torch.finfo(prep.base.dtype).tiny) + 1.0
    W = (prep.base * -gamma).clamp_min_(floor).exp_().mul_(prep.inside)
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
    """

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
        """:func:`sphere_prepare` of ``d2`` (B, N, K) with this rule's radii, shared by every sigma."""
        if self.radii.shape != d2.shape[-1:]:
            raise ValueError(f"radii: expected shape (K={d2.shape[-1]},), got {tuple(self.radii.shape)}")
        return sphere_prepare(d2, self.radii.to(d2.dtype), self.no_sphere)

    def __call__(
        self, d2: torch.Tensor, mask: torch.Tensor, prep: SpherePrep | None = None
    ) -> tuple[torch.Tensor, None, torch.Tensor]:
        W, miss = sphere_weights(self.prepare(d2) if prep is None else prep, mask, self.sigma)
        return W, None, miss


Assignment = Union[Hard, Ranked, Sphere]
