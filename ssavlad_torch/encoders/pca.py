"""PCA (optionally whitened) of VLAD vectors to the paper's "dimension length" ``d``.

The modules fit it on training images (:meth:`~ssavlad_torch.encoders.modules.VLAD.fit_pca`) and
apply it after the post-processing, then L2-normalise again (Jegou & Chum 2012).
"""

from __future__ import annotations

import torch

__all__ = ["fit_pca"]


def fit_pca(
    vectors: torch.Tensor, dim: int, *, whiten: bool = True, eps: float = 1e-9, reg: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """PCA of training descriptors (rows of ``vectors``), computed in float64.

    Uses the (n x n) Gram matrix when there are fewer vectors than dimensions (the usual case for
    VLAD, K*D = 8192-32768), so it never forms a (K*D x K*D) covariance.

    Args:
        vectors: (n, F) training vectors; dim: output dimension, ``1 <= dim <= min(n - 1, F)``.
        whiten: scale each component by ``1 / sqrt(eigenvalue + reg * mean eigenvalue + eps)``.
        reg: eigenvalue regularisation of the whitening (few training images give small, noisy
            trailing eigenvalues that plain whitening would blow up); 0 is plain whitening.

    Returns:
        mean (F,), projection (dim, F) (rows = components, whitening folded in), eigenvalues (dim,).

    >>> v = torch.tensor([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.5, 0.0]])
    >>> mean, proj, evals = fit_pca(v, 1, whiten=False)
    >>> proj.abs().round(decimals=6), evals      # the first axis carries the most variance
    (tensor([[1., 0., 0.]]), tensor([1.]))
    """
    n, F = vectors.shape
    if not 1 <= dim <= min(n - 1, F):
        raise ValueError(
            f"dim: PCA of {n} vectors in {F} dimensions gives 1..{min(n - 1, F)} components, got {dim}"
        )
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
    if reg < 0:
        raise ValueError(f"reg: expected >= 0, got {reg}")
    if whiten:
        proj = proj / (evals + reg * evals.mean() + eps).sqrt().unsqueeze(1)
    return mean.to(vectors.dtype), proj.to(vectors.dtype), evals.to(vectors.dtype)
