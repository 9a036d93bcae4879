"""Inputs shared by the EKF tests (test_ekf.py, test_ekf_kernels.py): the wheel base and motion-noise
gains, random wheel travels, and a sequence of position fixes and range-bearing sightings."""

from __future__ import annotations

import torch

from ssavlad_torch.ekf import BatchedEKF
from ssavlad_torch.observation import PositionFix, RangeBearing

B_WHEEL = 0.3
K = (2e-3, 3e-3, 1e-3, 4e-3)


def random_inputs(gen: torch.Generator, B: int, T: int) -> torch.Tensor:
    """Wheel travels (B, T, 2): forward 0-3 cm per step, turning both ways, some exact straights."""
    s = 0.03 * torch.rand(B, T, generator=gen, dtype=torch.float64)
    dth = 0.2 * (torch.rand(B, T, generator=gen, dtype=torch.float64) - 0.5)
    dth[:, ::7] = 0.0
    return torch.stack([s - 0.5 * B_WHEEL * dth, s + 0.5 * B_WHEEL * dth], -1)

def run_sequence(ekf: BatchedEKF, motion, u, z, mask, landmarks, lm_idx) -> list[torch.Tensor]:
    rb = RangeBearing(landmarks)
    out = []
    for t in range(u.shape[1]):
        ekf.predict(motion, u[:, t])
        ekf.update(z[:, t, :2], PositionFix(), 0.04 * torch.eye(2, dtype=torch.float64), mask[:, t],
                   gate=0.999)
        ekf.update(z[:, t, 2:], rb, torch.diag(torch.tensor([0.02, 0.01], dtype=torch.float64)), mask[:, t],
                   landmark=lm_idx[:, t], gate=0.999)
        out.append(ekf.x.clone())
    return out

def sequence_inputs(B: int, T: int, seed: int = 2):
    gen = torch.Generator().manual_seed(seed)
    u = random_inputs(gen, B, T)
    landmarks = 5.0 * torch.randn(6, 2, generator=gen, dtype=torch.float64)
    lm_idx = torch.randint(0, 6, (B, T), generator=gen)
    z = torch.cat([0.3 * torch.randn(B, T, 2, generator=gen, dtype=torch.float64),
                   3.0 + torch.rand(B, T, 1, generator=gen, dtype=torch.float64),
                   torch.rand(B, T, 1, generator=gen, dtype=torch.float64) - 0.5], -1)
    z[:, 5, 0] = float("nan")
    mask = torch.rand(B, T, generator=gen) > 0.3
    x0 = 0.1 * torch.randn(B, 3, generator=gen, dtype=torch.float64)
    return u, z, mask, landmarks, lm_idx, x0
