"""The three encoders as functions: one assignment rule each, through the shared driver.

Each is :func:`~ssavlad_torch.encoders.aggregation.encode_multi` with a single rule; the
``nn.Module`` encoders (:mod:`~ssavlad_torch.encoders.modules`) call the same driver, so a function
and its module give the same vectors (before the module's optional PCA).
"""

from __future__ import annotations

from typing import Any, Literal

import torch

from .aggregation import Encoding, encode_multi
from .assignment import Hard, Ranked, Sphere

__all__ = ["vlad", "rnn_vlad", "ssa_vlad"]


def vlad(x: torch.Tensor, mask: torch.Tensor | None, centers: torch.Tensor, **kwargs: Any) -> Encoding:
    r"""Hard-assignment VLAD: :math:`V_k = \sum_{n: \mathrm{NN}(x_n) = k} (x_n - c_k)`.

    x (B, N, D), mask (B, N) bool or None, centers (K, D) -> :class:`Encoding` with ``vlad`` (B, K*D).
    ``kwargs``: post-processing and chunking options of :func:`encode_multi`.

    >>> x = torch.tensor([[[1.0, 0.0], [0.0, 3.0]]])
    >>> vlad(x, None, torch.tensor([[0.0, 0.0], [2.0, 2.0]]), power=None, l2=False).vlad
    tensor([[ 1.,  0., -2.,  1.]])
    """
    return encode_multi(x, mask, centers, [Hard()], **kwargs)[0]


def rnn_vlad(
    x: torch.Tensor, mask: torch.Tensor | None, centers: torch.Tensor, *, r: int = 3, decay: float = 0.5,
    **kwargs: Any,
) -> Encoding:
    """RNN-VLAD: each descriptor to its ``r`` nearest centers, weights ``decay**rank`` normalised to 1.

    x (B, N, D), mask (B, N) bool or None, centers (K, D) -> :class:`Encoding` with ``vlad`` (B, K*D).
    ``r=1`` is :func:`vlad`.

    >>> x, c = torch.tensor([[[1.0, 0.0], [0.0, 3.0]]]), torch.tensor([[0.0, 0.0], [2.0, 2.0]])
    >>> torch.equal(rnn_vlad(x, None, c, r=1).vlad, vlad(x, None, c).vlad)
    True
    """
    return encode_multi(x, mask, centers, [Ranked(r, decay)], **kwargs)[0]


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

    x (B, N, D), mask (B, N) bool or None, centers (K, D), radii (K,), sigma > 0 ->
    :class:`Encoding` with ``vlad`` (B, K*D). ``kwargs``: post-processing and chunking options of
    :func:`encode_multi`.

    >>> x, c = torch.tensor([[[1.0, 0.0], [0.0, 3.0]]]), torch.tensor([[0.0, 0.0], [2.0, 2.0]])
    >>> enc = ssa_vlad(x, None, c, torch.tensor([1.0, 1.0]), 1.0)   # x_2 lies in no sphere
    >>> enc.vlad, enc.no_sphere
    (tensor([[1., 0., 0., 0.]]), tensor([1]))
    """
    return encode_multi(x, mask, centers, [Sphere(radii, sigma, no_sphere)], **kwargs)[0]
