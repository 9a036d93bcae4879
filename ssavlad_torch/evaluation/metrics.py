"""Position error statistics over valid samples, batched over trajectories."""

from __future__ import annotations

import numpy as np
import torch

from .._checks import as_tensor

__all__ = ["position_errors", "error_stats", "stat_values", "STAT_NAMES"]

STAT_NAMES = ("rmse", "mean", "median", "std", "p95", "max", "n")


def position_errors(est_xy: torch.Tensor, true_xy: torch.Tensor,
                    valid: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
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
        raise ValueError(f"est_xy/true_xy: expected the same shape (..., 2), got {tuple(est_xy.shape)} "
                         f"and {tuple(true_xy.shape)}")
    err = torch.linalg.vector_norm(est_xy - true_xy, dim=-1)
    ok = torch.isfinite(err)
    if valid is not None:
        valid = as_tensor(valid, "valid", device=est_xy.device).bool()
        if valid.shape != err.shape:
            raise ValueError(f"valid: expected shape {tuple(err.shape)}, got {tuple(valid.shape)}")
        ok = ok & valid
    return torch.where(ok, err, torch.full_like(err, float("nan"))), ok


def error_stats(err: torch.Tensor, valid: torch.Tensor | None = None, dim: int | None = -1, *,
                ddof: int) -> dict[str, torch.Tensor]:
    """RMSE, mean, median, std, 95th percentile, max and count of ``err`` over the valid samples:
    the one statistics function behind every table.

    Args:
        err: (...) errors (NaN / inf samples are left out); valid: (...) bool (None: all).
        dim: the sample dimension reduced (None: all samples pooled).
        ddof: the std's delta degrees of freedom, explicit: 1 (sample std) in every table of this
            project; with a single sample the std is 0.

    Returns:
        A dict of tensors with the reduced shape (NaN where there are no samples; ``n`` counts).

    >>> s = error_stats(torch.tensor([1.0, 2.0, 3.0, float("nan")]), dim=None, ddof=1)
    >>> [round(float(s[k]), 4) for k in ("mean", "std", "rmse", "median", "max")], int(s["n"])
    ([2.0, 1.0, 2.1602, 2.0, 3.0], 3)
    """
    err = as_tensor(err, "err")
    if not err.is_floating_point():
        err = err.to(torch.float64)
    finite = torch.isfinite(err)
    valid = finite if valid is None else as_tensor(valid, "valid", device=err.device).bool() & finite
    if dim is None:
        err, valid, dim = err.reshape(-1), valid.reshape(-1), -1
    d = dim
    n = valid.sum(d)
    e = torch.where(valid, err, torch.zeros_like(err))
    nf = n.to(err.dtype)
    safe = nf.clamp_min(1)
    mean = e.sum(d) / safe
    rmse = torch.sqrt((e * e).sum(d) / safe)
    ss = (torch.where(valid, (err - mean.unsqueeze(d)) ** 2, torch.zeros_like(err))).sum(d)
    std = torch.where(nf > ddof, torch.sqrt(ss / (nf - ddof).clamp_min(1)), torch.zeros_like(mean))
    mx = torch.where(valid, err, torch.full_like(err, -float("inf"))).amax(d) if err.shape[d] > 0 else mean
    masked = torch.where(valid, err, torch.full_like(err, float("nan")))
    if err.shape[d] > 0:
        median = torch.nanquantile(masked, 0.5, dim=d)
        p95 = torch.nanquantile(masked, 0.95, dim=d)
    else:
        median = p95 = torch.full_like(mean, float("nan"))
    nan = torch.full_like(mean, float("nan"))
    empty = n == 0
    pick = lambda v: torch.where(empty, nan, v)  # noqa: E731
    return {"rmse": pick(rmse), "mean": pick(mean), "median": pick(median), "std": pick(std),
            "p95": pick(p95), "max": pick(mx), "n": n}


def stat_values(err: np.ndarray | torch.Tensor, prefix: str, *, ddof: int = 1) -> dict[str, float]:
    """:func:`error_stats` of all samples as the tidy rows' metrics: ``{prefix}_mean``, ``_std``,
    ``_max``, ``_rmse``, ``_median``, ``_p95`` (NaN without samples) and ``_n``."""
    s = error_stats(torch.as_tensor(np.asarray(err, dtype=np.float64)), dim=None, ddof=ddof)
    return {f"{prefix}_{k}": float(s[k]) for k in ("mean", "std", "max", "rmse", "median", "p95", "n")}
