"""``BatchedEKF.predict_update`` (one fused kernel per step), static-shape compiling and the
float32 option, against predict-then-update in float64."""

from __future__ import annotations

import pytest
import torch

import ssavlad_torch.compiling as compiling
from ssavlad_torch.ekf import BatchedEKF
from ssavlad_torch.ekf.batch_last import to_batch_last
from ssavlad_torch.motion import DiffDrive
from ssavlad_torch.observation import PositionFix

MOTION = DiffDrive(0.3, k_x=2e-3, k_y=3e-3, k_s_theta=1e-3, k_theta_theta=4e-3, input_var=1e-6)
R = 0.04 * torch.eye(2, dtype=torch.float64)


def _inputs(B: int, T: int, seed: int):
    gen = torch.Generator().manual_seed(seed)
    u = 0.05 + 0.02 * torch.randn(B, T, 2, generator=gen, dtype=torch.float64)
    z = 0.3 * torch.randn(B, T, 2, generator=gen, dtype=torch.float64)
    z[0, 3, 1] = float("nan")  # a missing component
    z[1, 4] = 40.0  # an outlier the gate rejects
    mask = torch.rand(B, T, generator=gen) > 0.3
    x0 = 0.1 * torch.randn(B, 3, generator=gen, dtype=torch.float64)
    return u, z, mask, x0


def _run(ekf: BatchedEKF, u, z, mask, fused: bool, dtype=torch.float64) -> list[torch.Tensor]:
    out = []
    for t in range(u.shape[1]):
        args = (z[:, t].to(dtype), PositionFix(), R.to(dtype), mask[:, t])
        if fused:
            d = ekf.predict_update(MOTION, u[:, t].to(dtype), *args, gate=0.999, diagnostics=True)
        else:
            ekf.predict(MOTION, u[:, t].to(dtype))
            d = ekf.update(*args, gate=0.999, diagnostics=True)
        out += [ekf.x.clone(), ekf.P.clone(), d.nis, d.accepted, ekf.nan_components.clone()]
    return out


@pytest.mark.parametrize("layout,compile",
                         [("batch_first", False), ("batch_last", False), ("batch_last", True)])
def test_predict_update_equals_predict_then_update(layout: str, compile: bool, monkeypatch) -> None:
    """Bit for bit the same as ``predict`` then ``update`` on every path (the compiled one runs its
    fused kernel eagerly here), and equal to the batch-first float64 reference to rounding; the
    kernels are compiled with static shapes."""
    calls = []
    monkeypatch.setattr(compiling.torch, "compile", lambda fn, **kw: calls.append(kw) or fn)
    monkeypatch.setattr(compiling, "_RUNNERS", {})
    B, T = 5, 12
    u, z, mask, x0 = _inputs(B, T, seed=3)
    P0 = 0.05 * torch.eye(3, dtype=torch.float64)
    kw = dict(layout=layout, compile=compile)
    got = _run(BatchedEKF(x0, P0, **kw), u, z, mask, fused=True)
    want = _run(BatchedEKF(x0, P0, **kw), u, z, mask, fused=False)
    ref = _run(BatchedEKF(x0, P0, layout="batch_first"), u, z, mask, fused=False)
    for g, w, r in zip(got, want, ref):
        assert torch.equal(g.nan_to_num(7.0), w.nan_to_num(7.0))
        torch.testing.assert_close(g, r, rtol=1e-12, atol=1e-12, equal_nan=True)
    assert not bool(got[-2].all()) and int(got[-1].sum()) >= 1  # the gate and the NaN were exercised
    assert bool(calls and all(c.get("dynamic") is False for c in calls)) == compile


def test_to_batch_last_copies_only_what_is_not_batch_last() -> None:
    """The same values stored batch-last (a stack of the columns), any dtype; a tensor stored so
    already is used as it is."""
    for a in (torch.arange(12.0).view(6, 2), torch.rand(5, 3) > 0.5, torch.arange(4).view(1, 4)):
        b = to_batch_last(a)
        assert torch.equal(a, b) and b.dtype == a.dtype and b.T.is_contiguous()
        assert to_batch_last(b) is b


def test_predict_update_takes_batch_last_inputs_as_they_are(monkeypatch) -> None:
    """Inputs given batch-last (no copy) give the same bits as the usual (B, k) ones."""
    monkeypatch.setattr(compiling.torch, "compile", lambda fn, **kw: fn)
    monkeypatch.setattr(compiling, "_RUNNERS", {})
    u, z, mask, x0 = _inputs(5, 6, seed=5)
    P0 = 0.05 * torch.eye(3, dtype=torch.float64)
    ub, zb = (a.permute(1, 2, 0).contiguous().permute(2, 0, 1) for a in (u, z))  # each step (2, B)
    assert ub[:, 0].T.is_contiguous() and not u[:, 0].T.is_contiguous()
    got = _run(BatchedEKF(x0, P0, layout="batch_last", compile=True), ub, zb, mask, fused=True)
    want = _run(BatchedEKF(x0, P0, layout="batch_last", compile=True), u, z, mask, fused=True)
    for g, w in zip(got, want):
        assert torch.equal(g.nan_to_num(7.0), w.nan_to_num(7.0))


def test_float32_stays_close_to_float64(device: torch.device) -> None:
    """The float32 filter on the same inputs (on ``--device``): the documented accuracy cost
    (docs/benchmarks.md, ``eval/bench_ekf.py --dtypes float64,float32``) holds on this run too."""
    B, T = 64, 60
    u, z, mask, x0 = _inputs(B, T, seed=4)
    P0 = 0.05 * torch.eye(3, dtype=torch.float64)
    f64 = [t.cpu() for t in _run(BatchedEKF(x0, P0, layout="batch_last"), u, z, mask, fused=True)]
    ekf32 = BatchedEKF(x0, P0, layout="batch_last", dtype=torch.float32, device=device)
    f32 = [t.cpu() for t in _run(ekf32, u.to(device), z.to(device), mask.to(device), fused=True,
                                 dtype=torch.float32)]
    for t in range(T):
        x64, x32 = f64[5 * t], f32[5 * t].double()
        P64, P32 = f64[5 * t + 1], f32[5 * t + 1].double()
        assert f32[5 * t].dtype == torch.float32
        assert float((x32 - x64).abs().max()) < 1e-4
        assert float((torch.linalg.matrix_norm(P32 - P64) / torch.linalg.matrix_norm(P64)).max()) < 1e-4
        assert torch.equal(f64[5 * t + 3], f32[5 * t + 3])  # the same measurements accepted


@pytest.mark.slow
def test_compiled_predict_update_matches_eager_across_batch_sizes() -> None:
    """Compiled for one batch size, then another, then the first again (static kernels, one per
    size): every run equals the eager float64 filter."""
    for B in (200, 300, 200):
        u, z, mask, x0 = _inputs(B, 8, seed=B)
        P0 = 0.05 * torch.eye(3, dtype=torch.float64)
        got = _run(BatchedEKF(x0, P0, layout="batch_last", compile=True), u, z, mask, fused=True)
        want = _run(BatchedEKF(x0, P0, layout="batch_last"), u, z, mask, fused=False)
        for g, w in zip(got, want):
            torch.testing.assert_close(g, w, rtol=0, atol=1e-10, equal_nan=True)
