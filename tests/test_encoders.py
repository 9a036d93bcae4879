"""VLAD / RNN-VLAD / SSA-VLAD against loops written straight from the paper, plus module behaviour."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from ssavlad_torch.codebook import Codebook, train_codebook
from ssavlad_torch.encoders import RNNVLAD, SSAVLAD, VLAD, fit_pca, normalize_vlad, ssa_vlad
from ssavlad_torch.features import extract_folder, pad_descriptors

TOL = dict(rtol=0, atol=1e-10)


# ----------------------------------------------------------------------------------------------
# plain references, one descriptor and one center at a time
# ----------------------------------------------------------------------------------------------
def ref_weights_vlad(xn: np.ndarray, C: np.ndarray) -> np.ndarray:
    d = np.array([np.sqrt(((xn - c) ** 2).sum()) for c in C])
    w = np.zeros(len(C))
    w[int(np.argmin(d))] = 1.0
    return w


def ref_weights_rnn(xn: np.ndarray, C: np.ndarray, r: int, decay: float) -> np.ndarray:
    d = np.array([np.sqrt(((xn - c) ** 2).sum()) for c in C])
    w = np.zeros(len(C))
    for j, k in enumerate(np.argsort(d, kind="stable")[:r]):
        w[k] = decay**j
    return w / w.sum()


def ref_weights_ssa(xn: np.ndarray, C: np.ndarray, radii: np.ndarray, sigma: float,
                    no_sphere: str) -> np.ndarray:
    d = np.array([np.sqrt(((xn - c) ** 2).sum()) for c in C])
    attrib = d <= radii  # Eq. 2
    if not attrib.any():  # inside no hypersphere
        return ref_weights_vlad(xn, C) if no_sphere == "nearest" else np.zeros(len(C))
    w = np.where(attrib, np.exp(-(d**2) / (2 * sigma**2)), 0.0)  # Eq. 3 (data scaled so no underflow)
    return w / w.sum()  # Eq. 4


def ref_encode(x: np.ndarray, C: np.ndarray, weights, *, power=0.5, intra=False, mass=False,
               l2=True) -> np.ndarray:
    """Eqs. 5-6 and VLFeat's post-processing order, with loops."""
    K, D = C.shape
    V, M = np.zeros((K, D)), np.zeros(K)
    for xn in x:
        w = weights(xn)
        for k in range(K):
            if w[k] > 0:
                V[k] += w[k] * (xn - C[k])
                M[k] += w[k]
    for k in range(K):
        if mass and M[k] > 0:
            V[k] /= M[k]
        if power is not None:
            V[k] = np.sign(V[k]) * np.abs(V[k]) ** power
        if intra:
            V[k] /= max(np.linalg.norm(V[k]), 1e-12)
    v = V.ravel()
    return v / max(np.linalg.norm(v), 1e-12) if l2 else v


def ref_batch(x: torch.Tensor, mask: torch.Tensor, C: torch.Tensor, weights, **norm) -> torch.Tensor:
    C_ = C.numpy()
    rows = [ref_encode(x[b][mask[b]].numpy(), C_, weights, **norm) for b in range(x.shape[0])]
    return torch.from_numpy(np.stack(rows))


@pytest.fixture(scope="module")
def toy() -> tuple[torch.Tensor, torch.Tensor, Codebook]:
    g = torch.Generator().manual_seed(0)
    C = torch.randn(12, 6, generator=g, dtype=torch.float64) * 2
    train = (C[torch.randint(0, 12, (3000,), generator=g)]
             + torch.randn(3000, 6, generator=g, dtype=torch.float64))
    cb = Codebook(C).fit_stats(train)
    x = (C[torch.randint(0, 12, (5, 40), generator=g)]
         + 1.3 * torch.randn(5, 40, 6, generator=g, dtype=torch.float64))
    x[2, 10] = 50.0  # a descriptor far outside every hypersphere
    mask = torch.rand(5, 40, generator=g) > 0.25
    mask[3] = False  # an image with no descriptor
    return x, mask, cb


NORMS = [dict(power=p, intra=i, mass=m, l2=n2)
         for p, i, m, n2 in itertools.product([0.5, None, 0.3], [False, True], [False, True], [True, False])]


@pytest.mark.parametrize("norm", NORMS[::3] + [NORMS[-1]], ids=str)
def test_all_encoders_match_loops(toy, norm) -> None:
    x, mask, cb = toy
    C, radii = cb.centers, cb.radii
    torch.testing.assert_close(VLAD(cb, **norm)(x, mask),
                               ref_batch(x, mask, C, lambda v: ref_weights_vlad(v, C.numpy()), **norm), **TOL)
    got = RNNVLAD(cb, r=3, **norm)(x, mask)
    torch.testing.assert_close(got, ref_batch(x, mask, C, lambda v: ref_weights_rnn(v, C.numpy(), 3, 0.5),
                                              **norm), **TOL)
    for no_sphere in ("drop", "nearest"):
        enc = SSAVLAD(cb, sigma=1.7, no_sphere=no_sphere, **norm)
        ref = ref_batch(x, mask, C, lambda v: ref_weights_ssa(v, C.numpy(), radii.numpy(), 1.7, no_sphere),
                        **norm)
        torch.testing.assert_close(enc(x, mask), ref, **TOL)


def test_ssa_quantile_radius_and_coverage_count(toy) -> None:
    x, mask, cb = toy
    enc = SSAVLAD(cb, sigma=2.0, radius=0.5)
    r = cb.radius(0.5).numpy()
    ref = ref_batch(x, mask, cb.centers, lambda v: ref_weights_ssa(v, cb.centers.numpy(), r, 2.0, "drop"))
    torch.testing.assert_close(enc(x, mask), ref, **TOL)
    d = torch.cdist(x, cb.centers)
    expect = ((d > cb.radius(0.5)).all(-1) & mask).sum(1)
    assert torch.equal(enc.last.no_sphere, expect) and int(expect.sum()) > 0
    assert enc.coverage == pytest.approx(1 - int(expect.sum()) / int(mask.sum()))


def test_real_corridor_sift_matches_loops(corridor_dir: Path) -> None:
    ref_fs = extract_folder(corridor_dir / "ref", progress=False, num_workers=0)
    cb = train_codebook(ref_fs.stack(), 16, seed=0).to(dtype=torch.float64)
    q = extract_folder(sorted((corridor_dir / "query").glob("*.jpg"))[:4], progress=False)
    x, mask = q.padded(dtype=torch.float64)
    C = cb.centers
    sigma = 0.25 * cb.stats["nn_dist_median"]
    torch.testing.assert_close(VLAD(cb)(x, mask),
                               ref_batch(x, mask, C, lambda v: ref_weights_vlad(v, C.numpy())), **TOL)
    torch.testing.assert_close(RNNVLAD(cb)(x, mask),
                               ref_batch(x, mask, C, lambda v: ref_weights_rnn(v, C.numpy(), 3, 0.5)), **TOL)
    enc = SSAVLAD(cb)  # sigma="auto"
    assert float(enc.sigma) == pytest.approx(sigma)
    ref = ref_batch(x, mask, C, lambda v: ref_weights_ssa(v, C.numpy(), cb.radii.numpy(), sigma, "drop"))
    torch.testing.assert_close(enc(x, mask), ref, **TOL)


@pytest.mark.parametrize("cls", [VLAD, RNNVLAD, SSAVLAD])
def test_batched_padding_permutation_and_chunking(toy, cls) -> None:
    x, mask, cb = toy
    enc = cls(cb, sigma=1.5) if cls is SSAVLAD else cls(cb)
    full = enc(x, mask)
    for b in range(x.shape[0]):  # batched == per image, each without padding
        one = enc(x[b : b + 1, mask[b]], None)
        torch.testing.assert_close(full[b : b + 1], one, **TOL)
    g = torch.Generator().manual_seed(1)
    pad = torch.randn(5, 17, 6, generator=g, dtype=torch.float64) * 100
    pad[0, 0] = float("nan")  # padding may hold anything, NaN included
    xp = torch.cat([x, pad], 1)
    mp = torch.cat([mask, torch.zeros(5, 17, dtype=torch.bool)], 1)
    torch.testing.assert_close(enc(xp, mp), full, **TOL)
    perm = torch.randperm(xp.shape[1], generator=g)
    torch.testing.assert_close(enc(xp[:, perm], mp[:, perm]), full, **TOL)
    small = cls(cb, sigma=1.5, max_elems=7) if cls is SSAVLAD else cls(cb, max_elems=7)  # chunks over N too
    torch.testing.assert_close(small(x, mask), full, **TOL)


def test_limits(toy) -> None:
    x, mask, cb = toy
    inf_cb = Codebook(cb.centers, torch.full((cb.K,), float("inf"), dtype=torch.float64), stats=cb.stats)
    hard = VLAD(cb)(x, mask)
    # radii -> inf, sigma -> 0: hard VLAD
    torch.testing.assert_close(SSAVLAD(inf_cb, sigma=1e-6)(x, mask), hard, **TOL)
    # sigma -> inf: uniform weights over the attributed centers
    r = cb.radii.numpy()

    def uniform(v):
        att = np.sqrt(((v - cb.centers.numpy()) ** 2).sum(1)) <= r
        return att / att.sum() if att.any() else np.zeros(len(r))

    torch.testing.assert_close(SSAVLAD(cb, sigma=1e12)(x, mask), ref_batch(x, mask, cb.centers, uniform),
                               **TOL)
    # RNN-VLAD with r=1: VLAD
    torch.testing.assert_close(RNNVLAD(cb, r=1)(x, mask), hard, **TOL)


def test_ssa_weights_do_not_underflow_at_sift_scale() -> None:
    # d2 ~ 1e5 and a small sigma: exp(-d2 / 2 sigma^2) is 0 in float64, the shifted form is not.
    C = torch.tensor([[0.0, 0.0], [330.0, 0.0]], dtype=torch.float64)
    cb = Codebook(C, torch.tensor([1e4, 1e4], dtype=torch.float64))
    x = torch.tensor([[[160.0, 300.0]]], dtype=torch.float64)
    assert float(torch.exp(-(x[0, 0] ** 2).sum() / (2 * 5.0**2))) == 0.0
    enc = ssa_vlad(x, None, C, cb.radii, 5.0, power=None, l2=False)
    d2 = ((x[0, 0] - C) ** 2).sum(1)
    w1 = 1 / (1 + np.exp(-(float(d2[1] - d2[0])) / 50.0))  # weight of center 0, from the difference
    expect = torch.cat([w1 * (x[0, 0] - C[0]), (1 - w1) * (x[0, 0] - C[1])])
    torch.testing.assert_close(enc.vlad[0], expect, **TOL)
    assert bool(torch.isfinite(enc.vlad).all())


def test_normalisation_steps_by_hand() -> None:
    V = torch.tensor([[[3.0, -4.0], [0.0, 0.0], [1.0, 1.0]]], dtype=torch.float64)
    mass = torch.tensor([[2.0, 0.0, 4.0]], dtype=torch.float64)
    raw = normalize_vlad(V, mass, power=None, l2=False)
    assert raw.tolist() == [[3.0, -4.0, 0.0, 0.0, 1.0, 1.0]]
    m = normalize_vlad(V, mass, power=None, mass_norm=True, l2=False)
    assert m.tolist() == [[1.5, -2.0, 0.0, 0.0, 0.25, 0.25]]
    p = normalize_vlad(V, mass, power=0.5, l2=False)
    torch.testing.assert_close(p, torch.tensor([[3**0.5, -2.0, 0, 0, 1, 1]], dtype=torch.float64))
    i = normalize_vlad(V, mass, power=None, intra=True, l2=False)
    torch.testing.assert_close(i, torch.tensor([[0.6, -0.8, 0, 0, 2**-0.5, 2**-0.5]], dtype=torch.float64))
    g = normalize_vlad(V, mass, power=None)
    torch.testing.assert_close(g, torch.tensor([[3.0, -4.0, 0, 0, 1, 1]], dtype=torch.float64) / 27**0.5)
    # VLFeat order: mass, then power, then intra, then global L2
    both = normalize_vlad(V, mass, power=0.5, intra=True, mass_norm=True)
    a = torch.tensor([1.5**0.5, -(2.0**0.5)]) / (1.5 + 2.0) ** 0.5
    expect = torch.cat([a, torch.zeros(2), torch.tensor([2**-0.5, 2**-0.5])]).double() / 2**0.5
    torch.testing.assert_close(both[0], expect)


def test_empty_images_give_zero_vectors_and_are_reported(toy) -> None:
    x, mask, cb = toy
    for enc in (VLAD(cb), RNNVLAD(cb), SSAVLAD(cb, sigma=1.0)):
        v = enc(x, mask)
        assert enc.last.empty.tolist() == [False, False, False, True, False]
        assert torch.all(v[3] == 0) and torch.all(torch.isfinite(v))
        x0, m0 = pad_descriptors([np.zeros((0, 6)), np.zeros((0, 6))], dtype=torch.float64)
        v0 = enc(x0, m0)
        assert v0.shape == (2, 72) and torch.all(v0 == 0) and enc.last.empty.all()


def test_pca_whitening_against_numpy_and_state_dict(toy, tmp_path: Path) -> None:
    x, mask, cb = toy
    g = torch.Generator().manual_seed(3)
    xt = (cb.centers[torch.randint(0, 12, (40, 30), generator=g)]
          + torch.randn(40, 30, 6, generator=g, dtype=torch.float64))
    enc = SSAVLAD(cb, sigma=1.5)
    raw = enc(xt, None)
    evals = enc.fit_pca(xt, None, dim=10)
    # reference: numpy SVD of the centred training vectors
    c = raw.numpy() - raw.numpy().mean(0)
    _, s, vt = np.linalg.svd(c, full_matrices=False)
    np.testing.assert_allclose(evals.numpy(), (s[:10] ** 2) / (len(c) - 1), rtol=1e-8)
    proj = (c @ enc.pca_proj.numpy().T)
    np.testing.assert_allclose(np.cov(proj.T), np.eye(10), atol=1e-6)  # whitened
    np.testing.assert_allclose(np.abs(enc.pca_proj.numpy() * np.sqrt(evals.numpy())[:, None]),
                               np.abs(vt[:10]), atol=1e-8)
    out = enc(x, mask)
    assert out.shape == (5, 10) and enc.out_dim == 10
    torch.testing.assert_close(out.norm(dim=1)[[0, 1, 2, 4]], torch.ones(4, dtype=torch.float64))
    assert torch.all(out[3] == 0)
    # state_dict round trip into a fresh module (PCA buffers created on load)
    torch.save(enc.state_dict(), tmp_path / "enc.pt")
    fresh = SSAVLAD(cb, sigma=1.0)
    fresh.load_state_dict(torch.load(tmp_path / "enc.pt", weights_only=True))
    torch.testing.assert_close(fresh(x, mask), out, **TOL)
    assert float(fresh.sigma) == 1.5
    with pytest.raises(ValueError, match="PCA of 40 vectors"):
        fit_pca(raw, 40)


def test_dtype_moves_inference_mode_and_compile(toy) -> None:
    x, mask, cb = toy
    cb32 = cb.to(dtype=torch.float32)
    x32 = x.float()
    for cls in (VLAD, RNNVLAD, SSAVLAD):
        enc = (cls(cb32, check_inputs=False) if cls is not SSAVLAD
               else cls(cb32, sigma=1.5, check_inputs=False))
        with torch.inference_mode():
            ref = enc(x32, mask)
        assert ref.dtype == torch.float32
        d = enc.double()
        assert d.centers.dtype == torch.float64
        torch.testing.assert_close(d(x, mask).float(), ref, rtol=1e-4, atol=1e-5)
        # .half(): buffers in float16, compute in float32 (SIFT d2 overflows float16), output float16.
        h = cls(cb32).half() if cls is not SSAVLAD else cls(cb32, sigma=1.5).half()
        out = h(x32.half(), mask)
        assert out.dtype == torch.float16 and torch.isfinite(out).all()
        rounded = Codebook(h.centers.float(), None if cls is not SSAVLAD else h.radii.float(), stats=cb.stats)
        f32 = cls(rounded) if cls is not SSAVLAD else cls(rounded, sigma=float(h.sigma))
        torch.testing.assert_close(out.float(), f32(x32.half().float(), mask), rtol=0, atol=1e-3)
        d.float()
        torch._dynamo.reset()
        compiled = torch.compile(enc, fullgraph=True)
        with torch.inference_mode():
            torch.testing.assert_close(compiled(x32, mask), ref, rtol=1e-4, atol=1e-5)


def test_errors_name_the_culprit(toy) -> None:
    x, mask, cb = toy
    with pytest.raises(ValueError, match=r"x: expected shape \(B, N, D=6\).*got \(5, 40, 7\)"):
        VLAD(cb)(torch.randn(5, 40, 7, dtype=torch.float64), mask)
    with pytest.raises(ValueError, match=r"mask: expected shape \(B, N\)=\(5, 40\)"):
        VLAD(cb)(x, mask[:, :3])
    bad = x.clone()
    bad[1, 2, 0] = float("nan")
    bad[4, 0, 1] = float("inf")
    m = mask.clone()
    m[1, 2] = m[4, 0] = True
    with pytest.raises(ValueError, match=r"image\(s\) \[1, 4\] hold NaN or inf"):
        SSAVLAD(cb, sigma=1.0)(bad, m)
    with pytest.raises(ValueError, match="sigma"):
        SSAVLAD(cb, sigma=0.0)
    with pytest.raises(ValueError, match="r: expected 1 <= r <= K=12"):
        RNNVLAD(cb, r=13)
    with pytest.raises(ValueError, match="fit_stats"):
        SSAVLAD(Codebook(cb.centers), sigma=1.0)
    with pytest.raises(ValueError, match="no_sphere"):
        SSAVLAD(cb, sigma=1.0, no_sphere="skip")  # type: ignore[arg-type]


_MEM_SCRIPT = r"""
import json, resource, torch
from ssavlad_torch.codebook import Codebook
from ssavlad_torch.encoders import {cls}
torch.manual_seed(0)
B, N, K, D = 64, 2000, 256, 128
x = torch.rand(B, N, D)
cb = Codebook(torch.rand(K, D), torch.full((K,), 5.0), stats={{"nn_dist_median": 4.0}})
enc = {cls}(cb)
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
with torch.inference_mode():
    v = enc(x, None)
after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({{"before_kb": before, "after_kb": after, "shape": list(v.shape)}}))
"""


@pytest.mark.parametrize("cls", ["VLAD", "SSAVLAD"])
def test_peak_memory_is_bounded(cls: str) -> None:
    # (B, N, K, D) float32 would be 64*2000*256*128*4 B = 16.8 GB; even one dense (B, N, K) W is 131 MB.
    out = subprocess.run([sys.executable, "-c", _MEM_SCRIPT.format(cls=cls)], capture_output=True, text=True,
                         check=True)
    r = json.loads(out.stdout.strip().splitlines()[-1])
    grew_mb = (r["after_kb"] - r["before_kb"]) / 1024
    assert r["shape"] == [64, 256 * 128]
    assert grew_mb < 200, f"encoding raised peak RSS by {grew_mb:.0f} MB"


def test_encode_multi_shares_one_distance_pass(toy, monkeypatch) -> None:
    import ssavlad_torch.encoders as E
    from ssavlad_torch.encoders import aggregation, assignment

    x, mask, cb = toy
    sigmas = [0.5, 1.5, 4.0]
    calls, preps = [], []
    real, real_prep = aggregation._distances, E.sphere_prepare
    # patched where they are looked up: the driver (aggregation) and the Sphere rule (assignment)
    monkeypatch.setattr(aggregation, "_distances", lambda *a: calls.append(1) or real(*a))
    monkeypatch.setattr(assignment, "sphere_prepare", lambda *a: preps.append(1) or real_prep(*a))
    outs = E.encode_multi(x, mask, cb.centers,
                          [E.Hard(), E.Ranked(3)] + [E.Sphere(cb.radii, s) for s in sigmas])
    assert len(calls) == 1  # one chunk here: one distance matrix for all five encodings
    assert len(preps) == 1  # and one hypersphere attribution for the three sigmas
    monkeypatch.setattr(aggregation, "_distances", real)
    monkeypatch.setattr(assignment, "sphere_prepare", real_prep)
    torch.testing.assert_close(outs[0].vlad, VLAD(cb)(x, mask), **TOL)
    torch.testing.assert_close(outs[1].vlad, RNNVLAD(cb)(x, mask), **TOL)
    for s, o in zip(sigmas, outs[2:]):
        torch.testing.assert_close(o.vlad, SSAVLAD(cb, sigma=s)(x, mask), **TOL)


def test_pca_whitening_eigenvalue_regularisation() -> None:
    g = torch.Generator().manual_seed(0)
    v = torch.randn(30, 12, generator=g, dtype=torch.float64)
    v = v * torch.linspace(3, 0.01, 12, dtype=torch.float64)
    mean, plain, ev = fit_pca(v, 5, whiten=False)
    _, reg, ev2 = fit_pca(v, 5, whiten=True, reg=0.5)
    assert torch.allclose(ev, ev2)
    # each whitened row is the unit component over sqrt(eigenvalue + 0.5 * mean eigenvalue)
    scale = (ev + 0.5 * ev.mean() + 1e-9).sqrt()
    assert torch.allclose(reg * scale.unsqueeze(1), plain, atol=1e-10)
    _, w0, _ = fit_pca(v, 5, whiten=True)
    assert torch.allclose(w0 * (ev + 1e-9).sqrt().unsqueeze(1), plain, atol=1e-10)   # reg 0: plain
    with pytest.raises(ValueError, match="reg"):
        fit_pca(v, 5, reg=-1.0)


def test_argmin_first_is_min_with_ties_and_inf() -> None:
    from ssavlad_torch.encoders.assignment import argmin_first

    g = torch.Generator().manual_seed(5)
    for dtype in (torch.float32, torch.float64):
        s = torch.randint(0, 6, (7, 50, 9), generator=g).to(dtype)  # many exact ties
        s[0, :, 0] = float("inf")
        s[1, 3] = float("inf")
        s[1, 3, 8] = 2.0
        got = argmin_first(s, torch.empty_like(s))
        assert torch.equal(got, s.min(-1, keepdim=True).indices)  # the first minimum, as torch.min
        assert torch.equal(got, torch.from_numpy(np.argmin(s.numpy(), -1))[..., None])


def test_ranked_by_argmin_is_the_stable_sort_with_ties_and_inf() -> None:
    # RNN-VLAD's r picks against a plain loop: per row, np.argsort(kind="stable")[:r], i.e. the r
    # smallest, ties to the lower index, as r passes of torch.min. Small integers make many exact
    # ties; +inf entries and rows; every r up to K. (A row with fewer than r - 1 finite entries
    # repeats the first +inf, as the torch.min passes do; scores of finite descriptors are finite.)
    from ssavlad_torch.encoders.assignment import ranked_by_argmin

    g = torch.Generator().manual_seed(7)
    for dtype, K in itertools.product((torch.float32, torch.float64), (1, 2, 9, 64)):
        for s in (torch.randint(0, 4, (3, 40, K), generator=g).to(dtype),    # exact ties
                  torch.randn(3, 40, K, generator=g, dtype=dtype)):          # none (almost surely)
            s[0, :3] = float("inf")                                          # whole rows of +inf
            s[1, :, 0] = float("inf")
            for r in sorted({1, min(2, K), min(3, K), K}):
                rows = s.reshape(-1, K).numpy()
                want = np.stack([np.argsort(row, kind="stable")[:r] for row in rows])
                got = ranked_by_argmin(s.clone(), r, torch.empty_like(s)).reshape(-1, r)
                ok = torch.from_numpy(np.isfinite(rows).sum(1) >= r - 1)
                assert ok.sum() > 100 and torch.equal(got[ok], torch.from_numpy(want)[ok]), (dtype, K, r)
    assert ranked_by_argmin(torch.empty(0, 5, 4), 2).shape == (0, 5, 2)  # no rows


def test_rnn_and_vlad_ties_follow_the_stable_loop() -> None:
    # Small integers: every GEMM sum is exact, so duplicated centers and lattice points give exact
    # distance ties, broken towards the lower center index (np.argsort stable, np.argmin).
    g = torch.Generator().manual_seed(6)
    C = torch.randint(0, 4, (6, 5), generator=g).double()
    C = torch.cat([C, C[:3]])
    x = torch.randint(0, 4, (3, 30, 5), generator=g).double()
    mask = torch.ones(3, 30, dtype=torch.bool)
    cb, raw = Codebook(C), dict(power=None)  # no signed sqrt: it would magnify rounding of exact zeros
    got = RNNVLAD(cb, r=3, **raw)(x, mask)
    ref = ref_batch(x, mask, C, lambda v: ref_weights_rnn(v, C.numpy(), 3, 0.5), **raw)
    torch.testing.assert_close(got, ref, **TOL)
    ref = ref_batch(x, mask, C, lambda v: ref_weights_vlad(v, C.numpy()), **raw)
    torch.testing.assert_close(VLAD(cb, **raw)(x, mask), ref, **TOL)


def test_encode_multi_in_any_order_equals_each_encoder(toy) -> None:
    # The driver lets the block's last reader overwrite it and shares one attribution per radii;
    # rules that read the block after a hypersphere preparation must still see the distances.
    from ssavlad_torch.encoders import Hard, Ranked, Sphere, encode_multi

    x, mask, cb = toy
    other = cb.radius(0.5)
    rules = [Sphere(cb.radii, 1.5), Ranked(3), Sphere(other, 1.0), Hard(), Sphere(cb.radii, 0.7),
             Sphere(cb.radii, 2.0, "nearest")]
    for max_elems in (7, 1 << 21):  # chunked over descriptors, and one chunk
        outs = encode_multi(x, mask, cb.centers, rules, max_elems=max_elems)
        torch.testing.assert_close(outs[1].vlad, RNNVLAD(cb)(x, mask), **TOL)
        torch.testing.assert_close(outs[3].vlad, VLAD(cb)(x, mask), **TOL)
        for o, (radius, s, ns) in zip([outs[0], outs[2], outs[4], outs[5]],
                                      [("max", 1.5, "drop"), (0.5, 1.0, "drop"), ("max", 0.7, "drop"),
                                       ("max", 2.0, "nearest")]):
            enc = SSAVLAD(cb, sigma=s, radius=radius, no_sphere=ns)
            torch.testing.assert_close(o.vlad, enc(x, mask), **TOL)
            assert torch.equal(o.no_sphere, enc.last.no_sphere)
