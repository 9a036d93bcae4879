"""The EKF's kernels and execution paths: the batch-last kernels against the general (matmul) path and
the motion model's matrices, the compiled kernels against eager and their eager fallback, and the
per-event input (``update(event=...)``) on every path. The filter's equations: test_ekf.py."""

from __future__ import annotations

import pytest
import torch
from ekf_inputs import B_WHEEL, K, run_sequence, sequence_inputs

import ssavlad_torch.compiling as compiling
from ssavlad_torch.ekf import BatchedEKF
from ssavlad_torch.ekf.motion_adapter import transition_grids
from ssavlad_torch.motion import DiffDrive
from ssavlad_torch.observation import OffsetPositionFix, PositionFix, RangeBearing


def test_batch_last_kernel_equals_batched_matmul_path() -> None:
    """The unrolled pose-only kernels and the general (matmul, LAPACK) path give the same filter,
    also when the state carries extra (here: unused landmark) columns."""
    B, T = 5, 30
    u, z, mask, landmarks, lm_idx, x0 = sequence_inputs(B, T, seed=3)
    motion = DiffDrive(B_WHEEL, k_x=K[0], k_y=K[1], k_s_theta=K[2], k_theta_theta=K[3], input_var=1e-6)
    P0 = 0.05 * torch.eye(3, dtype=torch.float64)
    fast = BatchedEKF(x0, P0, layout="batch_last")
    general = BatchedEKF(x0, P0, layout="batch_first")
    augmented = BatchedEKF(x0, P0, num_landmarks=1)
    xf = run_sequence(fast, motion, u, z, mask, landmarks, lm_idx)
    xg = run_sequence(general, motion, u, z, mask, landmarks, lm_idx)
    xa = run_sequence(augmented, motion, u, z, mask, landmarks, lm_idx)
    for t in range(T):
        torch.testing.assert_close(xf[t], xg[t], rtol=0, atol=1e-12)
        torch.testing.assert_close(xf[t], xa[t][:, :3], rtol=0, atol=1e-12)
    torch.testing.assert_close(fast.P, general.P, rtol=0, atol=1e-12)
    torch.testing.assert_close(fast.P, augmented.P[:, :3, :3], rtol=0, atol=1e-12)

@pytest.mark.parametrize("input_var", [0.0, 1e-6])
def test_motion_grids_equal_the_motion_models_matrices(input_var: float) -> None:
    """The batch-last kernels' F and Q (built from DiffDrive.step_terms with the unrolled algebra)
    equal DiffDrive.jacobians / noise bit for bit, so both layouts and propagate agree."""
    gen = torch.Generator().manual_seed(13)
    m = DiffDrive(B_WHEEL, k_x=K[0], k_y=K[1], k_s_theta=K[2], k_theta_theta=K[3], input_var=input_var,
                  input_var_per_m=1e-4 if input_var else 0.0)
    x = torch.randn(40, 3, generator=gen, dtype=torch.float64)
    u = 0.05 * torch.randn(40, 2, generator=gen, dtype=torch.float64)
    pose, Fe, Qe = transition_grids(m, x, u)
    assert torch.equal(torch.stack(pose, 1), m.f(x, u))
    for grid, mat in ((Fe, m.jacobians(x, u)[0]), (Qe, m.noise(x, u))):
        for i in range(3):
            for j in range(3):
                assert torch.equal(torch.as_tensor(grid[i][j], dtype=torch.float64).expand(40), mat[:, i, j])

@pytest.mark.slow
def test_compiled_kernels_match_eager() -> None:
    """Compiled (``fullgraph``, static shapes) equals eager; no kernel fell back to eager."""
    fallbacks = sum(compiling.FALLBACKS.values())
    B, T = 6, 20
    u, z, mask, landmarks, lm_idx, x0 = sequence_inputs(B, T, seed=9)
    motion = DiffDrive(B_WHEEL, k_x=K[0], k_y=K[1], k_s_theta=K[2], k_theta_theta=K[3])
    P0 = 0.05 * torch.eye(3, dtype=torch.float64)
    eager = BatchedEKF(x0, P0, layout="batch_last")
    comp = BatchedEKF(x0, P0, layout="batch_last", compile=True)
    xe = run_sequence(eager, motion, u, z, mask, landmarks, lm_idx)
    xc = run_sequence(comp, motion, u, z, mask, landmarks, lm_idx)
    for t in range(T):
        torch.testing.assert_close(xe[t], xc[t], rtol=0, atol=1e-10)
    zz = z[:, 0, :2].clone()
    zz[0, 1] = float("nan")
    R = 0.04 * torch.eye(2, dtype=torch.float64)
    de = eager.update(zz, PositionFix(), R, gate=0.99, diagnostics=True)
    dc = comp.update(zz, PositionFix(), R, gate=0.99, diagnostics=True)
    for f in ("innovation", "S", "nis", "dof", "active", "accepted", "log_likelihood", "n_nan"):
        torch.testing.assert_close(getattr(de, f), getattr(dc, f), rtol=0, atol=1e-10, equal_nan=True)
    torch.testing.assert_close(eager.P, comp.P, rtol=0, atol=1e-10)
    assert torch.equal(eager.nan_components, comp.nan_components)
    assert sum(compiling.FALLBACKS.values()) == fallbacks  # the compiled kernels ran


def test_compile_failure_falls_back_to_eager(broken_compile, caplog) -> None:
    B, T = 4, 10
    u, z, mask, landmarks, lm_idx, x0 = sequence_inputs(B, T, seed=10)
    motion = DiffDrive(B_WHEEL)
    P0 = 0.05 * torch.eye(3, dtype=torch.float64)
    with caplog.at_level("WARNING", logger="ssavlad_torch.compiling"):
        comp = BatchedEKF(x0, P0, layout="batch_last", compile=True)
        xc = run_sequence(comp, motion, u, z, mask, landmarks, lm_idx)
    xe = run_sequence(BatchedEKF(x0, P0, layout="batch_last"), motion, u, z, mask, landmarks, lm_idx)
    assert torch.equal(xc[-1], xe[-1])
    warned = [r.message.split()[3] for r in caplog.records if "running eagerly" in r.message]
    assert len(warned) >= 2 and len(set(warned)) == len(warned)  # once per kernel, then eager for good
    counted = broken_compile.FALLBACKS
    assert set(counted) == set(warned) and set(counted.values()) == {1}  # counted once per kernel

def _run_offset_fixes(ekf: BatchedEKF, motion, u, z, mask, offsets, per_event: bool) -> list[torch.Tensor]:
    """Predict, then a gated offset fix per step: with the offset as ``event`` of one model
    (``per_event``), or as a new OffsetPositionFix per step."""
    model = OffsetPositionFix()  # its offset comes per update, as event
    R = torch.tensor([[0.05, 0.01], [0.01, 0.04]], dtype=torch.float64)
    out = []
    for t in range(u.shape[1]):
        ekf.predict(motion, u[:, t])
        if per_event:
            d = ekf.update(z[:, t], model, R, mask[:, t], gate=0.999, event=offsets[:, t], diagnostics=True)
        else:
            d = ekf.update(z[:, t], OffsetPositionFix(offsets[:, t]), R, mask[:, t], gate=0.999,
                           diagnostics=True)
        out += [ekf.x.clone(), ekf.P.clone(), d.nis, d.accepted, d.innovation]
    return out


@pytest.mark.parametrize("mode", ["batch_first", "batch_last", "fused"])
def test_event_input_equals_offset_fix_on_every_path(mode: str, monkeypatch) -> None:
    """``update(event=...)`` hands a per-event input to a model that is not a landmark model: on
    the batch-first, batch-last and fused (compiled; here eager) paths the result is bit for bit
    that of today's OffsetPositionFix(offset), and equals per-trajectory filters and the other
    layouts to rounding."""
    monkeypatch.setattr(compiling.torch, "compile", lambda fn, **kwargs: fn)  # the fused kernel, eagerly
    monkeypatch.setattr(compiling, "_RUNNERS", {})
    B, T = 6, 25
    u, z, mask, _, _, x0 = sequence_inputs(B, T, seed=11)
    z = z[..., :2]
    offsets = torch.randn(B, T, 2, generator=torch.Generator().manual_seed(12), dtype=torch.float64)
    motion = DiffDrive(B_WHEEL, k_x=K[0], k_y=K[1], k_s_theta=K[2], k_theta_theta=K[3], input_var=1e-6)
    P0 = 0.05 * torch.eye(3, dtype=torch.float64)
    kw = dict(layout="batch_first" if mode == "batch_first" else "batch_last", compile=mode == "fused")
    got = _run_offset_fixes(BatchedEKF(x0, P0, **kw), motion, u, z, mask, offsets, per_event=True)
    want = _run_offset_fixes(BatchedEKF(x0, P0, **kw), motion, u, z, mask, offsets, per_event=False)
    for g, w in zip(got, want):
        assert torch.equal(g.nan_to_num(7.0), w.nan_to_num(7.0))
    other_layout = "batch_last" if mode == "batch_first" else "batch_first"
    other = _run_offset_fixes(BatchedEKF(x0, P0, layout=other_layout), motion, u, z, mask, offsets,
                              per_event=True)
    for g, o in zip(got, other):
        torch.testing.assert_close(g, o, rtol=0, atol=1e-12, equal_nan=True)
    for b in range(B):
        single = _run_offset_fixes(BatchedEKF(x0[b:b + 1], P0, **kw), motion, u[b:b + 1], z[b:b + 1],
                                   mask[b:b + 1], offsets[b:b + 1], per_event=True)
        for g, s1 in zip(got, single):
            torch.testing.assert_close(g[b:b + 1], s1, rtol=0, atol=1e-12, equal_nan=True)

def test_event_and_landmark_arguments_are_checked() -> None:
    ekf = BatchedEKF(torch.zeros(2, 3), torch.eye(3))
    z, R = torch.zeros(2, 2), torch.eye(2)
    with pytest.raises(ValueError, match="event: expected shape"):
        ekf.update(z, OffsetPositionFix(), R, event=torch.zeros(3, 2))
    with pytest.raises(ValueError, match="event: 1 of 4 values"):
        ekf.update(z, OffsetPositionFix(), R, event=torch.tensor([[0.0, float("nan")], [0.0, 0.0]]))
    with pytest.raises(ValueError, match="event: RangeBearing is a landmark model"):
        ekf.update(z, RangeBearing(torch.zeros(3, 2)), R, landmark=torch.tensor([0, 1]),
                   event=torch.zeros(2, 2))
    with pytest.raises(ValueError, match="landmark: PositionFix is not a landmark model"):
        ekf.update(z, PositionFix(), R, landmark=torch.tensor([0, 1]))

@pytest.mark.slow
def test_compiled_event_input_matches_eager() -> None:
    """The compiled fused update receives ``event`` too (with input noise in the compiled predict)."""
    B, T = 6, 15
    u, z, mask, _, _, x0 = sequence_inputs(B, T, seed=14)
    offsets = torch.randn(B, T, 2, generator=torch.Generator().manual_seed(15), dtype=torch.float64)
    motion = DiffDrive(B_WHEEL, k_x=K[0], k_y=K[1], k_s_theta=K[2], k_theta_theta=K[3], input_var=1e-6)
    P0 = 0.05 * torch.eye(3, dtype=torch.float64)
    runs = [_run_offset_fixes(BatchedEKF(x0, P0, layout="batch_last", compile=c), motion, u, z[..., :2], mask,
                              offsets, per_event=True) for c in (False, True)]
    for e, c in zip(*runs):
        torch.testing.assert_close(e, c, rtol=0, atol=1e-10, equal_nan=True)
