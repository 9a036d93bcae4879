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


def _region_weights(d2: torch.Tensor, mask: torch.Tensor, radii: torch.Tensor, sigma: float,
                    nearest: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """The regional kernel's function run eagerly, normalised as sphere_weights_compiled does."""
    from ssavlad_torch.encoders.sphere_fused import sphere_weights_region

    limit = radii * radii * (1.0 + 32.0 * torch.finfo(d2.dtype).eps)
    g2 = torch.tensor((0.5 / math.log(2.0)) / sigma**2, dtype=d2.dtype)
    E, f, unc, near = sphere_weights_region(d2, limit, g2, mask, nearest)
    W = E * f
    if near is not None:
        W = W.scatter_add(-1, near, unc.unsqueeze(-1).to(W.dtype))
    return W, unc


@pytest.mark.parametrize("scale", [1e-3, 0.25, 1e9])
def test_regional_weight_function_matches_the_loop_and_the_eager_kernel(sift_like, scale: float) -> None:
    """The function that regional compilation compiles (run eagerly here; the slow test compiles it)."""
    x, C, radii, med = sift_like
    sigma = scale * med
    x32, C32, r32 = x.float(), C.float(), radii.float()
    d2 = squared_distances(x32, C32)
    mask = torch.ones(2, 300, dtype=torch.bool)
    mask[1, 250:] = False
    W, unc = _region_weights(d2.reshape(-1, 12), mask.reshape(-1), r32, sigma)
    W_eager, miss = ssa_weights(d2, mask, r32, sigma)
    torch.testing.assert_close(W.view(2, 300, 12), W_eager, rtol=0, atol=1e-6)
    assert torch.equal(W.view(2, 300, 12) == 0, W_eager == 0)  # the same entries exactly 0
    assert torch.equal(unc.view(2, 300).sum(1), miss)
    ref = np.stack([loop_weights(x[b].numpy(), C.numpy(), radii.numpy(), sigma) for b in range(2)])
    ref[1, 250:] = 0.0
    d2_64 = squared_distances(x32.double(), C32.double())
    near = ((d2_64 - r32.double() ** 2).abs() <= 1e-5 * r32.double() ** 2).any(-1).numpy()
    np.testing.assert_allclose(W.view(2, 300, 12).double().numpy()[~near], ref[~near], rtol=0, atol=2e-5)
    Wn, _ = _region_weights(d2.reshape(-1, 12), mask.reshape(-1), r32, sigma, nearest=True)
    torch.testing.assert_close(Wn.view(2, 300, 12), ssa_weights(d2, mask, r32, sigma, "nearest")[0],
                               rtol=0, atol=1e-6)


def test_regional_weight_function_keeps_the_eager_non_finite_rows(sift_like) -> None:
    """Unchecked NaN / overflowing rows give the same NaN (or finite) weights as the eager kernel."""
    x, C, radii, med = sift_like
    x32 = x[0].float().clone()
    x32[3, 1], x32[7] = math.nan, 1e20  # a NaN row, and a finite row whose |x|^2 overflows
    d2 = squared_distances(x32.unsqueeze(0), C.float())
    mask = torch.ones(1, 300, dtype=torch.bool)
    W, unc = _region_weights(d2.reshape(-1, 12), mask.reshape(-1), radii.float(), med)
    W_eager, miss = ssa_weights(d2, mask, radii.float(), med)
    assert torch.equal(torch.isnan(W.view(1, 300, 12)), torch.isnan(W_eager))
    assert bool(torch.isnan(W[3]).all() and torch.isnan(W[7]).all())
    torch.testing.assert_close(W.view(1, 300, 12), W_eager, rtol=0, atol=1e-6, equal_nan=True)
    assert torch.equal(unc.view(1, 300).sum(1), miss)


def test_compile_weights_falls_back_to_eager_once(sift_like, broken_compile, caplog) -> None:
    """Where torch.compile fails (here: a compiler that raises), SSA-VLAD runs eagerly: one warning,
    one count in FALLBACKS, the eager vectors."""
    from collections import Counter

    compiling = broken_compile
    x, C, radii, med = sift_like
    cb = Codebook(C.float(), radii.float(), stats={"nn_dist_median": med})
    enc = SSAVLAD(cb, compile_weights=True, max_elems=2000)  # several chunks, two chunk sizes
    with caplog.at_level("WARNING", logger="ssavlad_torch.compiling"):
        v = enc(x.float(), None)
        enc(x.float(), None)
    torch.testing.assert_close(v, SSAVLAD(cb)(x.float(), None), rtol=0, atol=1e-6)
    assert [r.getMessage().split(" (")[0] for r in caplog.records] == [
        "torch.compile failed for sphere_weights_region"]
    assert compiling.FALLBACKS == Counter({"sphere_weights_region": 1})


def test_compile_weights_equals_eager_with_one_kernel_for_every_chunk_size(sift_like, device,
                                                                           request) -> None:
    """The compiled kernel (C++ on CPU, Triton on CUDA): vectors equal eager's to 1e-6 for chunks of
    several sizes (one compiled graph for all of them), W to the float64 loop, outside entries 0."""
    if device.type == "cpu" and not request.config.getoption("--runslow"):
        pytest.skip("slow on CPU (compiles a C++ kernel, 6-10 s): run with --runslow (gpu_check.sh runs it)")
    from ssavlad_torch import compiling
    from ssavlad_torch.encoders.sphere_fused import sphere_weights_compiled

    x, C, radii, med = sift_like
    cb = Codebook(C.float(), radii.float(), stats={"nn_dist_median": med})
    x32 = x.float().to(device)
    mask = torch.ones(2, 300, dtype=torch.bool, device=device)
    mask[1, 200:] = False
    graphs = [compiling.recompiles()]
    for max_elems, no_sphere in ((1 << 21, "drop"), (2000, "drop"), (1300, "nearest"), (600, "drop")):
        comp = SSAVLAD(cb, compile_weights=True, max_elems=max_elems, no_sphere=no_sphere).to(device)
        eager = SSAVLAD(cb, max_elems=max_elems, no_sphere=no_sphere).to(device)
        torch.testing.assert_close(comp(x32, mask), eager(x32, mask), rtol=0, atol=1e-6)
        assert torch.equal(comp.last.no_sphere, eager.last.no_sphere)
        graphs.append(compiling.recompiles())
    # chunks of 600, 166, 108 and 50 rows (and the smaller last ones): one graph per no_sphere mode
    assert graphs[1] - graphs[0] <= 1 and graphs[2] == graphs[1] and graphs[4] == graphs[3]
    d2 = squared_distances(x32, C.float().to(device))
    W, miss = sphere_weights_compiled(d2, torch.ones_like(mask), radii.float().to(device), med)
    W = W.cpu()
    ref = np.stack([loop_weights(x[b].numpy(), C.numpy(), radii.numpy(), med) for b in range(2)])
    r2 = radii.float().double() ** 2
    d2_64 = squared_distances(x.float().double(), C.float().double())
    near = ((d2_64 - r2).abs() <= 1e-5 * r2).any(-1).numpy()
    np.testing.assert_allclose(W.double().numpy()[~near], ref[~near], rtol=0, atol=2e-5)
    assert np.all(W.numpy()[(d2_64 > r2 * (1 + 1e-5)).numpy()] == 0.0)


def test_compiled_rules_mixed_with_eager_ones_in_one_pass(sift_like, monkeypatch) -> None:
    """encode_multi with regional-kernel rules (run eagerly here: torch.compile as the identity)
    among eager ones sharing the distance block: each equals its own eager encoder."""
    from ssavlad_torch import compiling
    from ssavlad_torch.encoders import Hard, Ranked, Sphere, encode_multi

    monkeypatch.setattr(compiling.torch, "compile", lambda fn, **kwargs: fn)
    monkeypatch.setattr(compiling, "_RUNNERS", {})
    x, C, radii, med = sift_like
    x32, C32, r32 = x.float(), C.float(), radii.float()
    mask = torch.ones(2, 300, dtype=torch.bool)
    mask[0, 280:] = False
    rules = [Sphere(r32, med, "drop", True), Ranked(3), Sphere(r32, 0.5 * med), Hard(),
             Sphere(r32, 2 * med, "nearest", True), Sphere(r32, med)]
    for max_elems in (700, 1 << 21):  # chunked over descriptors, and one chunk
        outs = encode_multi(x32, mask, C32, rules, max_elems=max_elems)
        for o, rule in zip(outs, rules):
            alone = encode_multi(x32, mask, C32, [rule if not isinstance(rule, Sphere) else
                                                  Sphere(rule.radii, rule.sigma, rule.no_sphere)])[0]
            torch.testing.assert_close(o.vlad, alone.vlad, rtol=0, atol=1e-6)
            assert torch.equal(o.no_sphere, alone.no_sphere)
