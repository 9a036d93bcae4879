"""Residual normalisation and the power law after intra-normalisation (encoder options of issue 11)
against a loop, one descriptor and one center at a time; batched equals per image and chunked."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ssavlad_torch.codebook import Codebook
from ssavlad_torch.encoders import RNNVLAD, SSAVLAD, VLAD, encoder_options, normalize_vlad

TOL = dict(rtol=0, atol=1e-10)


def ref_weights(xn: np.ndarray, C: np.ndarray, method: str, radii: np.ndarray, sigma: float) -> np.ndarray:
    d = np.array([np.sqrt(((xn - c) ** 2).sum()) for c in C])
    w = np.zeros(len(C))
    if method == "VLAD":
        w[int(np.argmin(d))] = 1.0
    elif method == "RNN-VLAD":  # r = 3, decay 0.5
        for j, k in enumerate(np.argsort(d, kind="stable")[:3]):
            w[k] = 0.5**j
    else:  # Eqs. 2-4, drop
        w = np.where(d <= radii, np.exp(-(d**2) / (2 * sigma**2)), 0.0)
    return w / w.sum() if w.sum() > 0 else w


def ref_encode(x: np.ndarray, C: np.ndarray, w_of, *, residual_norm: bool, power_after_intra: bool,
               mass: bool = False) -> np.ndarray:
    K, D = C.shape
    V, M = np.zeros((K, D)), np.zeros(K)
    for xn in x:
        w = w_of(xn)
        for k in range(K):
            if w[k] > 0:
                r = xn - C[k]
                V[k] += w[k] * (r / np.linalg.norm(r) if residual_norm else r)
                M[k] += w[k]
    for k in range(K):
        if mass and M[k] > 0:
            V[k] /= M[k]
        if not power_after_intra:
            V[k] = np.sign(V[k]) * np.sqrt(np.abs(V[k]))
        V[k] /= max(np.linalg.norm(V[k]), 1e-12)
        if power_after_intra:
            V[k] = np.sign(V[k]) * np.sqrt(np.abs(V[k]))
    v = V.ravel()
    return v / max(np.linalg.norm(v), 1e-12)


@pytest.fixture(scope="module")
def toy() -> tuple[torch.Tensor, torch.Tensor, Codebook]:
    g = torch.Generator().manual_seed(3)
    C = torch.randn(8, 5, generator=g, dtype=torch.float64) * 2
    f64 = dict(generator=g, dtype=torch.float64)
    train = C[torch.randint(0, 8, (2000,), generator=g)] + torch.randn(2000, 5, **f64)
    x = C[torch.randint(0, 8, (4, 30), generator=g)] + 1.2 * torch.randn(4, 30, 5, **f64)
    mask = torch.rand(4, 30, generator=g) > 0.2
    return x, mask, Codebook(C).fit_stats(train)


@pytest.mark.parametrize("method", ["VLAD", "RNN-VLAD", "SSA-VLAD"])
@pytest.mark.parametrize("rn,after,mass", [(True, False, False), (False, True, False), (True, True, False),
                                           (True, False, True)])
def test_residual_norm_and_power_order_match_the_loop(toy, method, rn, after, mass) -> None:
    x, mask, cb = toy
    C, radii = cb.centers.numpy(), cb.radii.numpy()
    opts = encoder_options(method, intra=True, mass=mass, sigma_scale=0.8 if method == "SSA-VLAD" else None,
                           residual_norm=rn, power_after_intra=after)
    enc = {"VLAD": VLAD, "RNN-VLAD": RNNVLAD, "SSA-VLAD": SSAVLAD}[method](cb, **opts)
    sigma = float(getattr(enc, "sigma", 0.0))
    ref = np.stack([ref_encode(x[b][mask[b]].numpy(), C, lambda v: ref_weights(v, C, method, radii, sigma),
                               residual_norm=rn, power_after_intra=after, mass=mass) for b in range(4)])
    got = enc(x, mask)
    torch.testing.assert_close(got, torch.from_numpy(ref), **TOL)
    for b in range(4):  # batched == per image, without padding
        torch.testing.assert_close(got[b : b + 1], enc(x[b : b + 1, mask[b]], None), **TOL)
    small = type(enc)(cb, max_elems=7, **opts)  # chunked over descriptors: the sums accumulate
    torch.testing.assert_close(small(x, mask), got, **TOL)
    if rn:  # the option changes the vectors (the test can fail)
        plain = type(enc)(cb, **(opts | {"residual_norm": False}))
        assert (plain(x, mask) - got).abs().max() > 1e-3


def test_power_after_intra_by_hand() -> None:
    V = torch.tensor([[[9.0, -16.0], [1.0, 0.0]]])
    before = normalize_vlad(V, torch.ones(1, 2), intra=True, l2=False)            # sqrt: (3, -4) -> (.6, -.8)
    after = normalize_vlad(V, torch.ones(1, 2), intra=True, l2=False, power_after_intra=True)
    torch.testing.assert_close(before, torch.tensor([[0.6, -0.8, 1.0, 0.0]]))
    u = 337.0**-0.5  # intra first: (9, -16) / sqrt(337), then the signed square root
    torch.testing.assert_close(after, torch.tensor([[(9 * u) ** 0.5, -((16 * u) ** 0.5), 1.0, 0.0]]))
