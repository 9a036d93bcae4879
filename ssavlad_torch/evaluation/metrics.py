"""Position error statistics over valid samples, batched over trajectories."""

from __future__ import annotations

import torch

from .._checks import as_tensor

__all__ = ["position_errors", "error_stats", "STAT_NAMES"]

STAT_NAMES = ("rmse", "mean", "median", "std", "max", "n")


def position_errors(est_xy: torch.Tensor, true_xy: torch.Tensor, valid: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Euclidean position errors.

    Args:
        est_xy: (..., 2) estimates (NaN where none).
        true_xy: (..., 2) ground truth (NaN where none).
        valid: (...) bool, the samples to use (also requires finite estimate and truth).

    Returns:
        ``(err, valid)``: errors (...) (NaN where not valid) and the combined mask.
    """
    est_xy = as_tensor(est_xy, "est_xy")
    true_xy = as_tensor(true_xy, "true_xy", device=est_xy.device)
    if est_xy.shape != true_xy.shape or est_xy.shape[-1:] != (2,):
        raise ValueError(f"est_xy/true_xy: expected the same shape (..., 2), got {tuple(est_xy.shape)} and {tuple(true_xy.shape)}")
    err = torch.linalg.vector_norm(est_xy - true_xy, dim=-1)
    ok = torch.isfinite(err)
    if valid is not None:
        valid = as_tensor(valid, "valid", device=est_xy.device).bool()
        if valid.shape != err.shape:
            raise ValueError(f"valid: expected shape {tuple(err.shape)}, got {tuple(valid.shape)}")
        ok = ok & valid
    return torch.where(ok, err, torch.full_like(err, float("nan"))), ok


def error_stats(err: torch.Tensor, valid: torch.Tensor, dim: int | None = -1) -> dict[str, torch.Tensor]:
    """RMSE, mean, median, std (population), max and count of ``err`` over the valid samples.

    Args:
        err: (...) errors; valid: (...) bool.
        dim: the sample dimension reduced (None: all samples pooled).

    Returns:
        A dict of tensors with the reduced shape (NaN where there are no samples).
    """
    err = as_tensor(err, "err")
    valid = as_tensor(valid, "valid", device=err.device).bool() & torch.isfinite(err)
    if dim is None:
        err, valid, dim = err.reshape(-1), valid.reshape(-1), -1
    d = dim
    n = valid.sum(d)
    e = torch.where(valid, err, torch.zeros_like(err))
    nf = n.to(err.dtype)
    safe = nf.clamp_min(1)
    mean = e.sum(d) / safe
    rmse = torch.sqrt((e * e).sum(d) / safe)
    var = (torch.where(valid, (err - mean.unsqueeze(d)) ** 2, torch.zeros_like(err))).sum(d) / safe
    mx = torch.where(valid, err, torch.full_like(err, -float("inf"))).amax(d)
    median = torch.nanquantile(torch.where(valid, err, torch.full_like(err, float("nan"))), 0.5, dim=d) \
        if err.shape[d] > 0 else torch.full_like(mean, float("nan"))
    nan = torch.full_like(mean, float("nan"))
    empty = n == 0
    return {
        "rmse": torch.where(empty, nan, rmse),
        "mean": torch.where(empty, nan, mean),
        "median": torch.where(empty, nan, median),
        "std": torch.where(empty, nan, torch.sqrt(var)),
        "max": torch.where(empty, nan, mx),
        "n": n,
    }
