r"""The aggregation core every encoder shares: distances, residual sums, post-processing, chunking.

The three encoders differ only in the assignment weights :math:`W \in \mathbb{R}^{B \times N \times K}`
(:mod:`~ssavlad_torch.encoders.assignment`, Eqs. 2-4 for SSA-VLAD) they build from the squared
distances :math:`d^2_{nk} = \lVert x_n \rVert^2 - 2 x_n \cdot c_k + \lVert c_k \rVert^2` (one GEMM,
clamped at 0, :func:`squared_distances`). This module turns any such weights into the descriptor:

.. math::  V_k = \sum_n W_{nk} (x_n - c_k) = (W^\top X)_k - (W^\top 1)_k \, c_k

(:func:`aggregate`). With ``residual_norm`` (Delhumeau et al. 2013) each residual is scaled to unit
length first, :math:`V_k = \sum_n W_{nk} (x_n - c_k) / \lVert x_n - c_k \rVert`: the same sums with
the weights :math:`W_{nk} / d_{nk}` (the mass stays :math:`\sum_n W_{nk}`). Sparse weights (VLAD:
1 center, RNN-VLAD: r) are aggregated by ``index_add_`` (a gather, no dense :math:`W`); SSA-VLAD's
weights are dense and aggregated by ``bmm``. Nothing of shape (B, N, K, D) is ever built, and
:func:`encode_multi` chunks the work over images and descriptors so at most ``max_elems`` distance
entries exist at once.

**Post-processing** (:func:`normalize_vlad`) follows VLFeat's ``vl_vlad`` order, each step switchable:

1. ``mass``: divide each :math:`V_k` by its assigned weight :math:`\sum_n W_{nk}` (if > 0);
2. ``power``: signed power :math:`\text{sign}(v)|v|^\alpha` (``0.5`` = signed square root; ``None``: off);
3. ``intra``: L2-normalise each center's block :math:`V_k` (``power_after_intra``: step 2 comes after
   this one instead, so the power acts on unit blocks);
4. ``l2``: L2-normalise the whole (K D) vector;
5. optional PCA (with whitening) to the paper's "dimension length" ``d``, then L2 again
   (:func:`~ssavlad_torch.encoders.pca.fit_pca`, applied by the modules).

An image with no descriptors gets the zero vector (after every step, PCA included) and is flagged
in :attr:`Encoding.empty`.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import torch

from .assignment import Assignment, Sphere, SpherePrep, _zeros_per_image

__all__ = [
    "DEFAULT_MAX_ELEMS", "Encoding", "squared_distances", "aggregate", "normalize_vlad", "encode_multi",
]

# Distance-matrix entries alive at once: 2M (8 MB in float32) keeps a chunk's several passes over
# its (b, n, K) weights in cache, which measured faster than larger chunks on CPU.
DEFAULT_MAX_ELEMS = 1 << 21
# The cap when every rule is sparse (VLAD, RNN-VLAD): their r passes over the block and r
# ``index_add_`` of the chunk's descriptor rows find more of both in cache. RNN-VLAD on one thread:
# 1.11x at 2^19, 1.07x at 2^20 against 2^21. On two threads 2^18 lost to the per-op costs, 2^19
# did not win, 2^20 was as fast as 2^21 or faster (noisy; docs/benchmarks.md, branch rnnfast).
SPARSE_MAX_ELEMS = 1 << 20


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


def squared_distances(x: torch.Tensor, centers: torch.Tensor,
                      out: torch.Tensor | None = None) -> torch.Tensor:
    """d2[b, n, k] = |x_bn - c_k|^2 via one GEMM, clamped at 0.

    Args:
        x: (B, N, D) descriptors; centers: (K, D); out: optional (B*N, K) buffer for the result.

    Returns:
        (B, N, K) squared distances.

    >>> squared_distances(torch.tensor([[[0.0, 0.0], [3.0, 4.0]]]), torch.tensor([[0.0, 0.0], [3.0, 0.0]]))
    tensor([[[ 0.,  9.],
             [25., 16.]]])
    """
    return _distances(x, centers, out).clamp_min_(0)


def _row_sq(x: torch.Tensor) -> torch.Tensor:
    """(B, N) |x_bn|^2 of ``x`` (B, N, D), by ``vector_norm``: no (B, N, D) temporary (x * x measured
    4x slower). NaN or inf in a row makes its entry non-finite."""
    B, N, D = x.shape
    return torch.linalg.vector_norm(x.reshape(B * N, D), dim=-1).square_().view(B, N)


def _distances(x: torch.Tensor, centers: torch.Tensor, out: torch.Tensor | None = None,
               x_sq: torch.Tensor | None = None) -> torch.Tensor:
    """:func:`squared_distances` without the clamp (what the driver uses: a tiny negative d2 from
    rounding changes no weight). One write of |x|^2 + |c|^2 into ``out``, then the GEMM adds into it;
    ``x_sq`` (B, N): |x|^2 when the caller has it (the driver's finite check computes it)."""
    B, N, D = x.shape
    x_sq = (_row_sq(x) if x_sq is None else x_sq).reshape(B * N, 1)
    d2 = torch.add(x_sq, (centers * centers).sum(1), out=out)
    return d2.addmm_(x.reshape(B * N, D), centers.T, alpha=-2.0).view(B, N, -1)


def _scores(x: torch.Tensor, centers: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """|c_k|^2/2 - x.c_k (B, N, K): orders centers like d2 for each descriptor, without the |x|^2 pass."""
    B, N, D = x.shape
    half = 0.5 * (centers * centers).sum(1)
    return torch.addmm(half, x.reshape(B * N, D), centers.T, alpha=-1.0, out=out).view(B, N, -1)


def aggregate(
    x: torch.Tensor,
    centers: torch.Tensor,
    weights: torch.Tensor | tuple[float, ...],
    index: torch.Tensor | None = None,
    scale: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    r"""The shared core: :math:`V = W^\top X - (W^\top 1) \odot C` and the mass :math:`W^\top 1`.

    Args:
        x: (B, N, D) descriptors.
        centers: (K, D).
        weights: dense (B, N, K) (masked rows must be zero) when ``index`` is None; otherwise one
            weight per slot, ``(w_0, .., w_{T-1})``: slot t of every descriptor carries ``w_t``.
        index: (B, N, T) int64: the center of each descriptor's slot t, or ``K`` (a discarded bin)
            for masked descriptors; None for dense ``weights``.
        scale: optional factors of the residuals, shaped like the weights: (B, N, K) for dense
            ones, (B, N, T) (one per slot) for sparse ones; ``1 / |x - c|`` for residual
            normalisation. The mass stays the unscaled :math:`\sum_n W_{nk}`.

    Returns:
        V (B, K, D) residual sums and mass (B, K).

    The sparse form is a gather: one ``index_add_`` of the descriptor rows per slot, scaled by the
    slot's weight, into B*(K+1) bins; a dense W is never formed, and a multiply over (B, N, D) only
    with ``scale`` (one per slot).

    >>> x, c = torch.tensor([[[1.0, 0.0], [3.0, 0.0]]]), torch.zeros(2, 2)
    >>> V, mass = aggregate(x, c, (1.0,), torch.tensor([[[0], [0]]]))   # both to center 0
    >>> V, mass
    (tensor([[[4., 0.],
             [0., 0.]]]), tensor([[2., 0.]]))
    >>> torch.equal(aggregate(x, c, torch.tensor([[[1.0, 0.0], [1.0, 0.0]]]))[0], V)  # dense W
    True
    """
    B, N, D = x.shape
    K = centers.shape[0]
    if index is None:
        ws = weights if scale is None else weights * scale
        V = torch.bmm(ws.transpose(1, 2), x)
        mass = weights.sum(1)
        coef = mass if scale is None else ws.sum(1)
    else:
        T, bins = len(weights), B * (K + 1)
        flat = (index + (torch.arange(B, device=x.device) * (K + 1)).view(B, 1, 1)).reshape(B * N, T)
        flat = flat.T.contiguous()  # (T, B*N): slot t's bins, contiguous for index_add_
        xf = x.reshape(B * N, D)
        # index_add_ with alpha != 1 takes a slow path on CPU: each slot adds unscaled rows into its own
        # bins, then one weighted sum over the slots.
        Vt = x.new_zeros(T, bins, D)
        a = None if scale is None else scale.reshape(B * N, T).T.to(x.dtype)  # (T, B*N)
        for t in range(T):
            Vt[t].index_add_(0, flat[t], xf if a is None else xf * a[t].unsqueeze(-1))
        w = torch.tensor(weights, dtype=x.dtype, device=x.device)
        Vf = Vt[0] if weights == (1.0,) else torch.tensordot(w, Vt, 1)
        wflat = w.repeat_interleave(B * N)
        mass = torch.bincount(flat.view(-1), weights=wflat, minlength=bins).to(x.dtype).view(B, K + 1)[:, :K]
        coef = mass if a is None else torch.bincount(flat.view(-1), weights=wflat * a.reshape(-1),
                                                     minlength=bins).to(x.dtype).view(B, K + 1)[:, :K]
        V = Vf.view(B, K + 1, D)[:, :K]
    # V is a fresh tensor here (bmm's output or a view of the bins): subtract in place, one pass
    return V.addcmul_(coef.unsqueeze(-1), centers, value=-1), mass


def normalize_vlad(
    V: torch.Tensor,
    mass: torch.Tensor,
    *,
    power: float | None = 0.5,
    intra: bool = False,
    mass_norm: bool = False,
    l2: bool = True,
    power_after_intra: bool = False,
    eps: float = 1e-12,
) -> torch.Tensor:
    """Post-processing in VLFeat's order: mass, signed power, intra L2, global L2
    (``power_after_intra``: mass, intra L2, signed power, global L2).

    Args:
        V: (B, K, D) residual sums; mass: (B, K).
        power: exponent alpha of the signed power law ``sign(v) |v|^alpha``; None: off.
        intra: L2-normalise each center's block.
        mass_norm: divide each block by its mass (where the mass is > 0).
        l2: L2-normalise the flattened vector.
        power_after_intra: apply the power law after the intra normalisation instead of before.

    Returns:
        (B, K*D). A zero input row stays zero.

    >>> normalize_vlad(torch.tensor([[[9.0, -16.0]]]), torch.ones(1, 1))   # sqrt: (3, -4), then L2
    tensor([[ 0.6000, -0.8000]])
    """
    if mass_norm:
        V = V / torch.where(mass > 0, mass, torch.ones_like(mass)).unsqueeze(-1)
    # |v|^alpha with v's sign: abs, power in place, copysign (three passes; sign * pow measured four)
    signed_power = lambda v: torch.copysign(v.abs().sqrt_() if power == 0.5 else v.abs().pow_(power), v)  # noqa: E731
    if power is not None and not power_after_intra:
        V = signed_power(V)
    if intra:
        V = V / V.norm(dim=-1, keepdim=True).clamp_min(eps)
    if power is not None and power_after_intra:
        V = signed_power(V)
    V = V.flatten(1)
    if l2:
        V = V / V.norm(dim=-1, keepdim=True).clamp_min(eps)
    return V


def _check_inputs(x: torch.Tensor, mask: torch.Tensor | None, centers: torch.Tensor) -> torch.Tensor:
    """The (B, N) bool mask of ``x`` (B, N, D) (all True when ``mask`` is None), shapes checked."""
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


def _all_finite(x: torch.Tensor, mask: torch.Tensor, x_sq: torch.Tensor | None = None) -> bool:
    """Whether every row of ``x`` (B, N, D) is free of NaN/inf; raises naming the images whose real
    (``mask``) descriptors are not. One reduction: ``x_sq`` (B, N), |x|^2 computed anyway for the
    distances, when it is all finite; else the sum of all of ``x`` (a NaN or inf makes it non-finite,
    and a scalar sum measured 1.4x faster than row sums); only when that is not finite (or overflows)
    the row sums that find the culprits."""
    if x_sq is not None:
        if bool(torch.isfinite(x_sq).all()):
            return True
    elif bool(torch.isfinite(x.sum())):
        return True
    finite = torch.isfinite(x.sum(-1))  # (|x|^2 and the total can overflow where the rows are finite)
    bad = mask & ~finite
    if bool(bad.any()):
        rows = torch.nonzero(bad.any(-1)).flatten().tolist()
        more = " ..." if len(rows) > 10 else ""
        raise ValueError(f"x: descriptors of image(s) {rows[:10]}{more} hold NaN or inf")
    return bool(finite.all())


def _plan(assignments: Sequence[Assignment]) -> tuple[list[int], list[object], object, dict[object, int]]:
    """Run order and buffer ownership: rules that leave the distance block intact run first; the
    block's last reader (a rule, or one hypersphere preparation shared by several sigmas) may
    overwrite it, the others get a copy; the last sigma of a preparation writes W into its base."""
    order = sorted(range(len(assignments)), key=lambda i: assignments[i].in_place)
    # a compiled Sphere reads the block itself (no shared preparation): a reader of its own, as the others
    keys: list[object] = [a.prep_key if isinstance(a, Sphere) and not a.compiled else i
                          for i, a in enumerate(assignments)]
    last_of_key = {keys[i]: i for i in order}
    readers = list(dict.fromkeys(keys[i] for i in order))  # in the order they first read the block
    return order, keys, readers[-1] if readers else None, last_of_key


def _chunk_sizes(B: int, N: int, K: int, max_elems: int) -> tuple[int, int]:
    """(images, descriptors) per chunk of a (B, N) batch against K centers: whole images while at
    least one fits in ``max_elems`` distance entries, else one image split over its descriptors."""
    n_chunk = max(1, min(N, max_elems // K)) if N else 1
    b_chunk = max(1, max_elems // (max(N, 1) * K)) if n_chunk == N else 1
    return b_chunk, n_chunk


def _finite_input(x: torch.Tensor, mask: torch.Tensor, check: bool, full_d2: bool,
                  ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """``x`` with its padding rows zeroed where needed, and (B, N) |x|^2 when the distances need it.

    Padding rows get zero weight; they only need zeroing when they hold NaN/inf (0 * inf = NaN). The
    check reads |x|^2 (which the distances need anyway) instead of a separate row sum."""
    x_sq = _row_sq(x) if full_d2 else None
    if check and _all_finite(x, mask, x_sq):
        return x, x_sq
    x = x.masked_fill(~mask.unsqueeze(-1), 0)
    return x, None if x_sq is None else x_sq.masked_fill(~mask, 0)


def _chunk_sums(
    xc: torch.Tensor, mc: torch.Tensor, xs: torch.Tensor | None, centers: torch.Tensor,
    assignments: Sequence[Assignment],
    plan: tuple[list[int], list[object], object, dict[object, int]], full_d2: bool,
    block: torch.Tensor | None, scratch: torch.Tensor | None, residual_norm: bool = False,
) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    """One chunk's (V (b, K, D), mass (b, K), no-sphere count (b,)) per assignment, in order.

    The distances (or, when no assignment needs d2, the scores) of ``xc`` (b, n, D) are computed
    once into ``block`` (``xs`` (b, n): its |x|^2, or None); the assignments then read them in
    :func:`_plan`'s order, the block's last reader overwriting it, each hypersphere preparation
    shared by its sigmas. ``residual_norm`` (``full_d2`` then holds) reads ``1 / d`` from the block
    before any assignment changes it.
    """
    order, keys, last_reader, last_of_key = plan
    s = _distances(xc, centers, block, xs) if full_d2 else _scores(xc, centers, block)
    # 1/|x - c|: a residual of length 0 (a descriptor on its center) adds nothing, whatever its factor
    inv = s.clamp_min(torch.finfo(s.dtype).tiny).rsqrt() if residual_norm else None
    preps: dict[object, SpherePrep] = {}  # SSA-VLAD at several sigmas: attribution once
    sums: list = [None] * len(assignments)
    for i in order:
        a, own = assignments[i], keys[i] == last_reader  # the last reader may overwrite s
        if isinstance(a, Sphere) and a.compiled:  # one fused kernel per block; s left intact
            w, idx, miss = a(s, mc)
            scale = inv
        elif isinstance(a, Sphere):
            if keys[i] not in preps:
                preps[keys[i]] = a.prepare(s, own, scratch)
            prep = preps[keys[i]]
            w, idx, miss = a(s, mc, prep, out=prep.base if last_of_key[keys[i]] == i else None)
            scale = inv
        else:
            w, idx, miss = a(s.clone() if a.in_place and not own else s, mc, scratch)
            scale = None if inv is None else torch.gather(inv, -1, idx.clamp_max(inv.shape[-1] - 1))
        sums[i] = (*aggregate(xc, centers, w, idx, scale), miss)
    return sums


def _blocks(x: torch.Tensor, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Two flat blocks of ``size`` entries like ``x`` (the distances and a scratch), in one allocation.

    The scratch begins 2112 bytes after the block's end: with a block of a 4 KB multiple (2^21
    entries) the two would share their low 12 address bits entry by entry, and that (4K aliasing)
    measured up to 1.5x slower for the passes that read one and write the other at two threads."""
    pad = 2112 // x.element_size() if size else 0
    flat = x.new_empty(2 * size + pad)
    return flat[:size], flat[size + pad :]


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
    residual_norm: bool = False,
    power_after_intra: bool = False,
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
        power, intra, mass, l2, power_after_intra: post-processing, see :func:`normalize_vlad`.
        residual_norm: scale each residual to unit length before it is weighted (module docstring).
        max_elems: distance entries alive at once (memory bound; 2^20 at most if no rule is Sphere).
        check: raise on NaN/inf in real descriptors (a host sync; off for ``torch.compile(fullgraph)``).

    Returns:
        One :class:`Encoding` per assignment, in order; each ``vlad`` is (B, K*D).

    >>> from ssavlad_torch.encoders import Hard, Ranked
    >>> x, c = torch.tensor([[[1.0, 0.0], [0.0, 3.0]]]), torch.tensor([[0.0, 0.0], [2.0, 2.0]])
    >>> hard, ranked = encode_multi(x, None, c, [Hard(), Ranked(2)], power=None, l2=False)
    >>> hard.vlad, hard.n_descriptors        # x_1 -> c_0, x_2 -> c_1: V = (1, 0 | -2, 1)
    (tensor([[ 1.,  0., -2.,  1.]]), tensor([2]))
    """
    mask = _check_inputs(x, mask, centers)
    B, N, D = x.shape
    K = centers.shape[0]
    full_d2 = residual_norm or any(a.needs_d2 for a in assignments)
    x, x_sq = _finite_input(x.to(centers.dtype), mask, check, full_d2)
    plan = _plan(assignments)
    sparse_only = not any(isinstance(a, Sphere) for a in assignments)
    b_chunk, n_chunk = _chunk_sizes(B, N, K, min(max_elems, SPARSE_MAX_ELEMS) if sparse_only else max_elems)
    # Eager: two (b, n, K) blocks reused by every chunk, the distances and a scratch (no allocation
    # per chunk). Compiled: none, inductor plans the memory (writes into views of a buffer fused worse).
    reuse = not torch.compiler.is_compiling()
    buf, spare = _blocks(x, min(b_chunk, B) * min(n_chunk, N) * K if reuse else 0)
    outs: list[list[torch.Tensor]] = [[] for _ in assignments]
    misses: list[list[torch.Tensor]] = [[] for _ in assignments]
    for b0 in range(0, B, b_chunk):
        b = min(b_chunk, B - b0)
        acc: list | None = None  # the first descriptor chunk's sums (no zeros + add when it is the only one)
        for n0 in range(0, N, n_chunk):
            xc, mc = x[b0 : b0 + b, n0 : n0 + n_chunk], mask[b0 : b0 + b, n0 : n0 + n_chunk]
            size = xc.shape[0] * xc.shape[1] * K
            block, scratch = ((buf[:size].view(-1, K), spare[:size].view(*xc.shape[:2], K)) if reuse
                              else (None, None))
            xs = None if x_sq is None else x_sq[b0 : b0 + b, n0 : n0 + n_chunk]
            sums = _chunk_sums(xc, mc, xs, centers, assignments, plan, full_d2, block, scratch,
                               residual_norm)
            acc = sums if acc is None else [(V + v, M + m, ns + miss) for (V, M, ns), (v, m, miss)
                                            in zip(acc, sums)]
        if acc is None:  # N = 0: no descriptor chunk
            acc = [(x.new_zeros(b, K, D), x.new_zeros(b, K), _zeros_per_image(mask[b0 : b0 + b]))
                   for _ in assignments]
        for i, (V, M, ns) in enumerate(acc):
            outs[i].append(normalize_vlad(V, M, power=power, intra=intra, mass_norm=mass, l2=l2,
                                          power_after_intra=power_after_intra))
            misses[i].append(ns)
    n_desc = mask.sum(1)
    return [
        Encoding(torch.cat(o) if o else x.new_zeros(0, K * D), n_desc == 0, n_desc,
                 torch.cat(ms) if ms else n_desc.new_zeros(0))
        for o, ms in zip(outs, misses)
    ]
