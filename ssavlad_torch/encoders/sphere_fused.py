r"""SSA-VLAD's weights (Eqs. 2-4) as one pure function of a distance block, for regional compilation.

:func:`sphere_weights_region` computes what :func:`~ssavlad_torch.encoders.assignment.sphere_prepare`
and :func:`~ssavlad_torch.encoders.assignment.sphere_weights` compute (the same formulas, in the same
order: outside indicator, penalty, smallest attributed d2, shifted base-2 exponent, row sum,
normalisation; the penalty is a ``where``), as one function with no ``out=`` buffers and no host
sync. Eager, those are 7 of the 11 passes over each (rows, K) block; under
:func:`~ssavlad_torch.compiling.compiled` inductor fuses them into one kernel that reads the block
twice (the row minimum; the weights, written once, and their row sums), and one eager in-place
pass normalises W. The two GEMMs around it (distances, aggregation) stay eager (MKL/oneDNN), which
is what regional compilation means here: whole-graph compilation fused the same passes but ran the
GEMMs and the padding mask worse. It measured within 2 % of the eager kernel in the encoder
(``exp2`` dominates, docs/benchmarks.md).

>>> d2, limit = torch.tensor([[1.0, 3.0, 9.0], [9.0, 9.0, 9.0]]), torch.full((3,), 4.0)
>>> E, f, uncovered, _ = sphere_weights_region(d2, limit, torch.tensor(0.5 / math.log(2.0)),
...                                            torch.tensor([True, True]), False)
>>> E * f                                     # exp(0) : exp(-1), normalised; the 2nd is dropped
tensor([[0.7311, 0.2689, 0.0000],
        [0.0000, 0.0000, 0.0000]])
>>> uncovered
tensor([False,  True])
"""

from __future__ import annotations

import math

import torch

from ..compiling import compiled
from .assignment import _big

__all__ = ["sphere_weights_region", "sphere_weights_compiled"]


def sphere_weights_region(
    d2: torch.Tensor, limit: torch.Tensor, g2: torch.Tensor, mask: torch.Tensor, nearest: bool,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """The unnormalised weights of distances ``d2`` (R, K) (left intact) and what normalises them.

    Args:
        d2: (R, K) squared distances of R descriptors; limit: (K,) squared radii with the boundary
            slack of :func:`~ssavlad_torch.encoders.assignment.sphere_prepare`; g2: 0-dim tensor
            ``1 / (2 sigma^2 ln 2)`` (a tensor, so a new sigma does not recompile); mask: (R,) bool;
            nearest: also return each row's first nearest center (``no_sphere="nearest"``).

    Returns:
        E (R, K): ``exp2(g2 (m - d2))`` inside the spheres, 0 outside (``m`` the row's smallest
        attributed d2); the row factors (R, 1) ``mask / sum_k E`` (W = E x factors); the (R,) bool
        "real and inside no sphere"; the (R, 1) nearest centers or None.

    The normalisation is left to the caller (one in-place pass): inside the kernel, inductor would
    recompute ``exp2`` for it instead of reading E back (``exp2`` is the costliest op here).
    A row whose d2 is NaN or inf (unchecked non-finite input) gets NaN weights, as eagerly.
    """
    big = _big(d2.dtype)
    outside = d2 > limit
    m = torch.where(outside, d2 + big, d2).amin(-1, keepdim=True)  # the smallest attributed d2
    covered = m < big / 2
    shift = m * covered.to(d2.dtype)  # (inf * 0 = NaN for a non-finite row, as the eager kernel)
    E = torch.where(outside, shift * 0, torch.exp2((shift - d2) * g2))
    total = E.sum(-1, keepdim=True)
    factors = mask.unsqueeze(-1).to(E.dtype) / total.clamp_min(torch.finfo(E.dtype).tiny)
    uncovered = mask & ~covered.squeeze(-1)
    return E, factors, uncovered, d2.argmin(-1, keepdim=True) if nearest else None


def sphere_weights_compiled(
    d2: torch.Tensor, mask: torch.Tensor, radii: torch.Tensor, sigma: torch.Tensor | float,
    nearest: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`~ssavlad_torch.encoders.assignment.sphere_weights` of :func:`sphere_prepare` with the
    passes over the block in one compiled kernel: ``d2`` (B, N, K) (left intact), ``mask`` (B, N),
    ``radii`` (K,), ``sigma`` > 0.

    Returns W (B, N, K) and the per-image count (B,) of real descriptors inside no hypersphere. The
    row dim (B N) is dynamic: every chunk size shares one kernel. Falls back to eager (one logged,
    counted warning, :data:`~ssavlad_torch.compiling.FALLBACKS`) where compiling fails.
    """
    B, N, K = d2.shape
    dt = d2.dtype
    limit = (radii * radii * (1.0 + 32.0 * torch.finfo(dt).eps)).to(dt)
    g2 = (0.5 / math.log(2.0)) / torch.as_tensor(sigma, dtype=dt, device=d2.device) ** 2
    run = compiled(sphere_weights_region, dynamic={0: (0,), 3: (0,)})
    W, factors, uncovered, near = run(d2.reshape(B * N, K), limit, g2, mask.reshape(B * N), bool(nearest))
    W.mul_(factors)
    if near is not None:
        W.scatter_add_(-1, near, uncovered.unsqueeze(-1).to(W.dtype))
    return W.view(B, N, K), uncovered.view(B, N).sum(1)
