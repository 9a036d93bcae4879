"""Observation models: values, analytic Jacobians vs autograd (known map and SLAM), inverses."""

from __future__ import annotations

import math

import pytest
import torch
from torch.autograd.functional import jacobian

from ssavlad_torch.geometry import wrap_angle
from ssavlad_torch.observation import (
    Biased,
    LandmarkPose,
    OffsetPositionFix,
    PoseFix,
    PositionFix,
    RangeBearing,
)


def _states(n: int = 3, B: int = 8) -> torch.Tensor:
    gen = torch.Generator().manual_seed(0)
    x = 3.0 * torch.randn(B, n, generator=gen, dtype=torch.float64)
    x[:, 2] = (torch.rand(B, generator=gen, dtype=torch.float64) * 2 - 1) * math.pi
    return x


def _check_jacobian(model, x: torch.Tensor, idx: torch.Tensor | None) -> None:
    H = model.jacobian(x, idx)
    assert H.shape == (x.shape[0], model.dim, x.shape[1])
    for b in range(x.shape[0]):
        lm = None if idx is None else idx[b:b + 1]
        Ha = jacobian(lambda xx: model.h(xx[None], lm)[0], x[b])
        torch.testing.assert_close(H[b], Ha, rtol=1e-9, atol=1e-9)


def test_wrap_angle() -> None:
    a = torch.tensor([0.0, math.pi, -math.pi, 3 * math.pi, -3 * math.pi + 1e-9, 7.0, -7.0],
                     dtype=torch.float64)
    w = wrap_angle(a)
    assert bool(((w > -math.pi) & (w <= math.pi)).all())
    assert float(w[1]) == math.pi and float(w[2]) == math.pi
    torch.testing.assert_close(torch.cos(w), torch.cos(a))
    torch.testing.assert_close(torch.sin(w), torch.sin(a))


def test_fix_models_and_residual_wrap() -> None:
    x = _states()
    torch.testing.assert_close(PositionFix().h(x), x[:, :2])
    _check_jacobian(PositionFix(), x, None)
    _check_jacobian(PoseFix(), x, None)
    y = PoseFix().residual(torch.tensor([[0.0, 0.0, math.pi - 0.1]]),
                           torch.tensor([[0.0, 0.0, -math.pi + 0.1]]))
    torch.testing.assert_close(y, torch.tensor([[0.0, 0.0, -0.2]]))


def test_range_bearing_values_jacobian_inverse() -> None:
    lm = torch.tensor([[1.0, 1.0], [-2.0, 0.5], [0.0, -3.0]], dtype=torch.float64)
    model = RangeBearing(lm)
    x = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, math.pi / 2]], dtype=torch.float64)
    z = model.h(x, torch.tensor([0, 0]))
    torch.testing.assert_close(z,
                               torch.tensor([[math.sqrt(2), math.pi / 4], [1.0, 0.0]], dtype=torch.float64))
    xs = _states()
    idx = torch.arange(8) % 3
    _check_jacobian(model, xs, idx)
    torch.testing.assert_close(model.inverse(xs, model.h(xs, idx)), lm[idx])


def test_landmark_pose_eq20_values_jacobian_inverse() -> None:
    poses = torch.tensor([[2.0, 1.0, 0.3], [-1.0, 4.0, 3.0]], dtype=torch.float64)
    model = LandmarkPose(poses)
    x = torch.tensor([[1.0, 1.0, math.pi / 2]], dtype=torch.float64)
    # landmark 1 m along world +x = 1 m to the robot's right (-y in the robot frame)
    torch.testing.assert_close(model.h(x, torch.tensor([0])),
                               torch.tensor([[0.0, -1.0, 0.3 - math.pi / 2]], dtype=torch.float64))
    xs = _states()
    idx = torch.arange(8) % 2
    _check_jacobian(model, xs, idx)
    torch.testing.assert_close(model.inverse(xs, model.h(xs, idx)), poses[idx, :2])


@pytest.mark.parametrize("kind", ["range_bearing", "landmark_pose"])
def test_slam_mode_jacobians_and_inverse_jacobians(kind: str) -> None:
    L = 4
    x = _states(3 + 2 * L)
    idx = torch.tensor([0, 1, 2, 3, 3, 2, 1, 0])
    if kind == "range_bearing":
        model = RangeBearing()
    else:
        model = LandmarkPose(landmark_theta=torch.tensor([0.1, -0.5, 2.0, 3.0], dtype=torch.float64))
    assert model.in_state
    _check_jacobian(model, x, idx)
    H = model.jacobian(x, idx)
    for b in range(8):  # nonzero only on the pose and on the sighted landmark's columns
        cols = set(H[b].abs().sum(0).nonzero().flatten().tolist())
        assert cols <= {0, 1, 2, 3 + 2 * int(idx[b]), 4 + 2 * int(idx[b])}
        assert {3 + 2 * int(idx[b]), 4 + 2 * int(idx[b])} <= cols
    pose = x[:, :3]
    z = model.h(x, idx)
    Gx, Gz = model.inverse_jacobians(pose, z)
    for b in range(8):
        Ja = jacobian(lambda p: model.inverse(p[None], z[b:b + 1])[0], pose[b])
        Jz = jacobian(lambda zz: model.inverse(pose[b:b + 1], zz[None])[0], z[b])
        torch.testing.assert_close(Gx[b], Ja)
        torch.testing.assert_close(Gz[b], Jz)


def test_landmark_pose_slam_needs_orientations() -> None:
    with pytest.raises(ValueError, match="landmark_theta"):
        LandmarkPose()


def test_missing_landmark_index_is_an_error() -> None:
    with pytest.raises(ValueError, match="landmark"):
        RangeBearing(torch.zeros(2, 2)).h(torch.zeros(3, 3))


def test_offset_position_fix_values_and_jacobian() -> None:
    x = _states(n=5)
    gen = torch.Generator().manual_seed(1)
    off = torch.randn(x.shape[0], 2, generator=gen, dtype=torch.float64)
    model = OffsetPositionFix(off)
    z = model.h(x)
    for b in range(x.shape[0]):  # the point o (body frame) in the world: p + R(theta) o
        c, s = math.cos(float(x[b, 2])), math.sin(float(x[b, 2]))
        want = [float(x[b, 0]) + c * float(off[b, 0]) - s * float(off[b, 1]),
                float(x[b, 1]) + s * float(off[b, 0]) + c * float(off[b, 1])]
        torch.testing.assert_close(z[b], torch.tensor(want, dtype=torch.float64))
        Ha = jacobian(lambda xx: OffsetPositionFix(off[b:b + 1]).h(xx[None])[0], x[b])
        torch.testing.assert_close(model.jacobian(x)[b], Ha, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(OffsetPositionFix(torch.zeros_like(off)).h(x), PositionFix().h(x))
    with pytest.raises(ValueError, match="offset"):
        OffsetPositionFix(torch.zeros(3))
    with pytest.raises(ValueError, match="trajectories"):
        model.h(x[:2])


def test_offset_position_fix_takes_its_offset_per_event() -> None:
    """One model for a whole stream: the offset comes with each update (the second argument of
    ``h`` / ``jacobian``), bit for bit what a model built with that offset gives."""
    x = _states(n=5)
    off = torch.randn(x.shape[0], 2, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    per_event, built = OffsetPositionFix(), OffsetPositionFix(off)
    assert torch.equal(per_event.h(x, off), built.h(x))
    assert torch.equal(per_event.jacobian(x, off), built.jacobian(x))
    assert torch.equal(built.h(x, -off), OffsetPositionFix(-off).h(x))  # the update's offset wins
    with pytest.raises(ValueError, match="offset"):
        per_event.h(x)
    with pytest.raises(ValueError, match="offset"):
        per_event.h(x, torch.zeros(x.shape[0], 3))
    with pytest.raises(ValueError, match="trajectories"):
        per_event.jacobian(x, off[:2])
    wrapped = torch.cat([x, torch.randn(x.shape[0], 2, generator=torch.Generator().manual_seed(5),
                                        dtype=torch.float64)], 1)
    assert torch.equal(Biased(per_event, 3).h(wrapped, off),
                       Biased(built, 3).h(wrapped))  # Biased forwards it
    assert torch.equal(Biased(per_event, 3).jacobian(wrapped, off), Biased(built, 3).jacobian(wrapped))


def test_biased_fix_adds_state_columns() -> None:
    x = torch.cat([_states(n=3, B=5),
                   torch.randn(5, 4, generator=torch.Generator().manual_seed(3), dtype=torch.float64)], 1)
    off = torch.randn(5, 2, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    for inner in (PositionFix(), OffsetPositionFix(off)):
        model = Biased(inner, 5)  # the bias is columns 5-6 of the 7
        torch.testing.assert_close(model.h(x), inner.h(x) + x[:, 5:7])
        for b in range(x.shape[0]):
            sub = inner if isinstance(inner, PositionFix) else OffsetPositionFix(off[b:b + 1])
            Ha = jacobian(lambda xx: Biased(sub, 5).h(xx[None])[0], x[b])
            torch.testing.assert_close(model.jacobian(x)[b], Ha, rtol=1e-9, atol=1e-9)
    with pytest.raises(ValueError, match="outside the state"):
        Biased(PositionFix(), 6).h(x)
    with pytest.raises(ValueError, match="landmark model"):
        Biased(RangeBearing(), 3)
