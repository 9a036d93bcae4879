"""Condition changes between traversals: illumination (gain, gamma), optical blur, sensor noise, and
the lateral offset of the route (applied by :mod:`.robot`).

Image changes are applied in the order light reaches the sensor: blur (optics) of the rendered
radiance, then exposure ``gain * x ** gamma``, then additive Gaussian sensor noise, then clipping
and 8-bit quantisation. Every step is element-wise or a fixed-order sum of shifted copies, so the
result is bit-identical for a given seed whatever the thread count.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

__all__ = ["Condition", "apply_condition", "gaussian_blur", "to_uint8"]


@dataclass(frozen=True)
class Condition:
    """How one traversal differs from the database run.

    Attributes:
        gain: illumination / exposure gain (1: unchanged).
        gamma: tone curve exponent (1: linear).
        noise_std: standard deviation of additive sensor noise, in [0, 1] intensity units.
        blur_sigma: Gaussian blur (pixels; 0: sharp).
        lateral_offset: sideways offset of the route (m, positive to the left of travel).
        speed_scale: speed relative to the configured robot speed.
    """

    gain: float = 1.0
    gamma: float = 1.0
    noise_std: float = 0.0
    blur_sigma: float = 0.0
    lateral_offset: float = 0.0
    speed_scale: float = 1.0

    def __post_init__(self) -> None:
        for name in ("gain", "gamma", "speed_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"condition.{name}: expected > 0, got {getattr(self, name)}")
        for name in ("noise_std", "blur_sigma"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"condition.{name}: expected >= 0, got {getattr(self, name)}")

    @property
    def is_identity(self) -> bool:
        """Whether the images are unchanged (the route offset and speed do not count)."""
        return self.gain == 1 and self.gamma == 1 and self.noise_std == 0 and self.blur_sigma == 0


def gaussian_blur(images: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur of (B, H, W) images with reflected borders (radius ceil(3 sigma))."""
    if sigma <= 0:
        return images
    radius = max(1, int(math.ceil(3.0 * sigma)))
    x = torch.arange(-radius, radius + 1, dtype=torch.float64)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    k = (k / k.sum()).tolist()
    out = images
    for dim in (-1, -2):
        n = out.shape[dim]
        if n <= radius:
            raise ValueError(f"gaussian_blur: image side {n} too small for sigma {sigma}")
        pad = torch.cat(
            [out.narrow(dim, 1, radius).flip(dim), out, out.narrow(dim, n - 1 - radius, radius).flip(dim)],
            dim,
        )
        acc = torch.zeros_like(out)
        for j, w in enumerate(k):  # fixed-order sum over the 2r+1 taps: deterministic
            acc = acc + w * pad.narrow(dim, j, n)
        out = acc
    return out


def apply_condition(images: torch.Tensor, cond: Condition, *, generator: torch.Generator) -> torch.Tensor:
    """Apply a traversal's image changes to rendered (B, H, W) float images in [0, 1].

    Args:
        images: rendered views.
        cond: the changes.
        generator: source of the sensor noise (CPU generator; draws are made on the CPU so a seed
            gives the same noise on any device).

    Returns:
        (B, H, W) float32 in [0, 1].
    """
    out = gaussian_blur(images.to(torch.float32), float(cond.blur_sigma))
    if cond.gamma != 1:
        out = out.clamp_min(0.0) ** float(cond.gamma)
    if cond.gain != 1:
        out = out * float(cond.gain)
    if cond.noise_std > 0:
        noise = torch.randn(out.shape, generator=generator, dtype=torch.float32)
        out = out + float(cond.noise_std) * noise.to(out.device)
    return out.clamp(0.0, 1.0)


def to_uint8(images: torch.Tensor) -> np.ndarray:
    """(B, H, W) float in [0, 1] -> uint8 NumPy array (round half up)."""
    return torch.floor(images.clamp(0.0, 1.0) * 255.0 + 0.5).to(torch.uint8).cpu().numpy()
