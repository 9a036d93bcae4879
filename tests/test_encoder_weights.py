"""SSA-VLAD's weight kernel in float32 (exp2, no clamp) against a float64 loop, and the finite check."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ssavlad_torch.codebook import Codebook
from ssavlad_torch.encoders import SSAVLAD, VLAD, squared_distances, ssa_weights


def loop_weights(x: np.ndarray, C: np.ndarray, radii: np.ndarray, sigma: float) -> np.ndarray:
    """Eqs. 2-4 one descriptor at a time in float64, the exponent shifted by the smallest attributed d2."""
    W = np.zeros((len(x), len(C)))
    for n, xn in enumerate(x):
        d2 = ((xn - C) ** 2).sum(1)
        inside = d2 <= radii**2
        if inside.any():
            with np.errstate(over="ignore"):  # the entries outside, discarded by where, may overflow
                w = np.where(inside, np.exp(-(d2 - d2[inside].min()) / (2 * sigma**2)), 0.0)
            W[n] = w / w.sum()
    return W


@pytest.fixture(scope="module")
def sift_like() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, float]:
    g = torch.Generator().manual_seed(7)
    x = torch.rand(2, 300, 32, generator=g, dtype=torch.float64) ** 3
    x = x / x.norm(dim=-1, keepdim=True) * 512  # SIFT scale: d2 ~ 1e4-1e5
    C = x.reshape(-1, 32)[torch.randperm(600, generator=g)[:12]]
    d = torch.cdist(x.reshape(-1, 32), C)
    radii = torch.quantile(d, 0.3, dim=0)  # about a third of the descriptors inside each sphere
    return x, C, radii, float(d.min(1).values.median())


@pytest.mark.parametrize("scale", [1e-3, 0.25, 1.0, 1e9])
def test_float32_weights_match_the_float64_loop(sift_like, scale: float) -> None:
    x, C, radii, med = sift_like
    sigma = scale * med
    ref = np.stack([loop_weights(x[b].numpy(), C.numpy(), radii.numpy(), sigma) for b in range(2)])
    x32, C32, r32 = x.float(), C.float(), radii.float()
    # rows within float32 rounding of a sphere's boundary may fall either way: leave them out
    d2 = squared_distances(x32.double(), C32.double())
    near = ((d2 - r32.double() ** 2).abs() <= 1e-5 * r32.double() ** 2).any(-1).numpy()
    W, miss = ssa_weights(squared_distances(x32, C32), torch.ones(2, 300, dtype=torch.bool), r32, sigma)
    assert W.dtype == torch.float32 and bool(torch.isfinite(W).all())
    np.testing.assert_allclose(W.double().numpy()[~near], ref[~near], rtol=0, atol=2e-5)
    outside = (d2 > (r32.double() ** 2) * (1 + 1e-5)).numpy()
    assert np.all(W.numpy()[outside] == 0.0)  # exactly zero outside the spheres, whatever sigma
    assert torch.equal(miss, torch.from_numpy((ref.sum(-1) == 0).sum(1)))
    assert int(miss.sum()) > 0  # some descriptors lie in no sphere: their rows are zero


def test_finite_check_reads_row_norms_and_falls_back(sift_like) -> None:
    x, C, radii, med = sift_like
    cb = Codebook(C.float(), radii.float(), stats={"nn_dist_median": med})
    x32 = x.float().clone()
    x32[1, 5] = 1e20  # finite, but |x|^2 overflows float32: not an error (the row sum decides)
    for enc in (SSAVLAD(cb), VLAD(cb)):
        v = enc(x32, None)
        torch.testing.assert_close(v[:1], enc(x32[:1], None), rtol=0, atol=0)  # image 0 unaffected
    assert bool(torch.isfinite(VLAD(cb)(x32, None)).all())
    bad = x32.clone()
    bad[0, 3, 1] = math.nan
    for enc in (SSAVLAD(cb), VLAD(cb)):
        with pytest.raises(ValueError, match=r"image\(s\) \[0\] hold NaN or inf"):
            enc(bad, None)
