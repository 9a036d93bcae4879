r"""VLAD, RNN-VLAD and SSA-VLAD image descriptors (paper section 2.1, Eqs. 1-6) as batched tensor ops.

A codebook (:class:`~ssavlad_torch.codebook.Codebook`: K centers :math:`c_k`, and per center the
radius :math:`r_k = \max_{x \in X_k} \lVert x - c_k \rVert`, Eq. 1) turns a set of N local descriptors
:math:`x_n` of an image into one vector of K D numbers, the residual sums

.. math::  V_k = \sum_n W_{nk} (x_n - c_k) ,

post-processed (signed square root, L2; optionally PCA-whitened to ``d`` dimensions). The three
encoders differ only in the weights :math:`W_{nk}`:

- **VLAD** (Jegou et al. 2010): :math:`W` is the one-hot of the nearest center.
- **RNN-VLAD**: the ``r`` nearest centers with weights :math:`\propto \text{decay}^{\text{rank}}`,
  summing to 1 (our reading; the paper does not define it precisely). ``r=1`` is VLAD.
- **SSA-VLAD** (Eqs. 2-4): the centers whose hypersphere holds the descriptor, :math:`d_{nk} \le r_k`,
  with Gaussian weights :math:`\exp(-d^2_{nk} / 2\sigma^2)` normalised over them; a descriptor inside
  no hypersphere is dropped (the paper's rule) or given to its nearest center.

The package is a functional core with thin ``nn.Module``s over it:

- :mod:`.aggregation`: squared distances, the residual aggregation, :func:`normalize_vlad`, the
  chunked driver :func:`encode_multi` (several rules from one distance matrix) and :class:`Encoding`;
- :mod:`.assignment`: the rules :class:`Hard`, :class:`Ranked`, :class:`Sphere` (Eqs. 2-4);
- :mod:`.functional`: :func:`vlad`, :func:`rnn_vlad`, :func:`ssa_vlad`;
- :mod:`.pca`: :func:`fit_pca`;
- :mod:`.sigma_spread`: the "spread" sigma rule, :func:`spread_sigma_scale` (the map descriptors' mean
  weight perplexity at a target);
- :mod:`.modules`: :class:`VLAD`, :class:`RNNVLAD`, :class:`SSAVLAD`, :func:`build_encoder`,
  :func:`encoder_options`, :func:`save_encoder`, :func:`load_encoder`.

>>> import torch
>>> from ssavlad_torch.encoders import vlad
>>> x = torch.tensor([[[1.0, 0.0], [0.0, 3.0]]])            # B=1 image, N=2 descriptors, D=2
>>> vlad(x, None, torch.tensor([[0.0, 0.0], [2.0, 2.0]]), power=None).vlad    # K=2: (1, 0 | -2, 1) / |.|
tensor([[ 0.4082,  0.0000, -0.8165,  0.4082]])
"""

from __future__ import annotations

from .aggregation import (
    DEFAULT_MAX_ELEMS,
    Encoding,
    aggregate,
    encode_multi,
    normalize_vlad,
    squared_distances,
)
from .assignment import (
    Assignment,
    Hard,
    Ranked,
    Sphere,
    SpherePrep,
    sphere_prepare,
    sphere_weights,
    ssa_weights,
)
from .functional import rnn_vlad, ssa_vlad, vlad
from .modules import (
    ENCODERS,
    RNNVLAD,
    SSAVLAD,
    VLAD,
    _VLADBase,  # noqa: F401  (the base class, for type hints elsewhere)
    build_encoder,
    encoder_options,
    load_encoder,
    save_encoder,
)
from .pca import fit_pca
from .sigma_spread import mean_perplexity, spread_sigma_scale, weight_perplexity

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
    "DEFAULT_MAX_ELEMS",
    "Assignment",
    "SpherePrep",
    "sphere_prepare",
    "sphere_weights",
    "weight_perplexity",
    "mean_perplexity",
    "spread_sigma_scale",
]
