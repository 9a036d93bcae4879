"""WSN fix calibration: the error statistics of a fix source against known poses, and the
measurement covariance ``R`` the EKF gives its fixes.

Centroid fixes (Eq. 7) are biased and strongly correlated in time: their errors' covariance
(:func:`fix_covariance`) understates what an EKF fed every fix should assume. The integrated
autocorrelation time (:func:`correlation_time`) measures how many consecutive fixes carry the
information of one independent fix, and :func:`calibrate_fix_covariance` returns ``R = tau * cov``.
"""

from __future__ import annotations

from typing import Any, Sequence

import torch

from .._checks import as_tensor

__all__ = ["fix_covariance", "correlation_time", "calibrate_fix_covariance"]


def fix_covariance(
    fixes: torch.Tensor, truth: torch.Tensor, valid: torch.Tensor, *, center: bool = True
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Empirical (calibrated) covariance of position fixes against ground truth.

    Use it on a simulation (or a calibration run) to set the measurement covariance ``R`` of the
    fixes in the EKF. The errors of centroid fixes are biased and correlated in time, so an EKF fed
    every step at this covariance is over-confident; inflate it or subsample the fixes.

    Args:
        fixes: (..., 2) estimated positions.
        truth: (..., 2) true positions.
        valid: (...) bool, the samples to use (also requires finite fixes and truth).
        center: subtract the mean error (covariance) or not (second moment about zero).

    Returns:
        ``(cov (2, 2), bias (2,), n)``: the covariance, the mean error and the sample count.

    Example:
        >>> fixes = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
        >>> cov, bias, n = fix_covariance(fixes, torch.zeros(3, 2), torch.ones(3, dtype=torch.bool))
        >>> cov, bias, n
        (tensor([[ 0.3333, -0.1667],
                [-0.1667,  0.3333]]), tensor([0.6667, 0.6667]), 3)
    """
    fixes = as_tensor(fixes, "fixes")
    truth = as_tensor(truth, "truth", device=fixes.device)
    valid = as_tensor(valid, "valid", device=fixes.device).bool()
    if fixes.shape != truth.shape or fixes.shape[-1:] != (2,):
        raise ValueError(
            "fixes/truth: expected the same shape (..., 2), "
            f"got {tuple(fixes.shape)} and {tuple(truth.shape)}"
        )
    if valid.shape != fixes.shape[:-1]:
        raise ValueError(f"valid: expected shape {tuple(fixes.shape[:-1])}, got {tuple(valid.shape)}")
    dtype = fixes.dtype if fixes.is_floating_point() else torch.float64
    err = (fixes.to(dtype) - truth.to(dtype)).reshape(-1, 2)
    use = valid.reshape(-1) & torch.isfinite(err).all(-1)
    e = err[use]
    n = int(e.shape[0])
    if n < 2:
        raise ValueError(f"fix_covariance: need at least 2 valid samples, got {n}")
    bias = e.mean(0)
    d = e - bias if center else e
    cov = d.T @ d / (n - 1 if center else n)
    return cov, bias, n


def correlation_time(errors: torch.Tensor, *, max_lag: int = 60, cutoff: float = 0.05) -> float:
    """Integrated autocorrelation time of a sequence of fix errors, in samples.

    ``tau = 1 + 2 sum_k rho_k`` over lags k = 1.. until the autocorrelation (averaged over the
    components) first drops below ``cutoff``. The mean of n correlated fixes carries the information
    of n / tau independent ones, so an EKF fed every sample should use ``tau * cov`` as R (the centroid
    of slowly changing connected anchors is strongly correlated in time: tau ~ 10 s at 1 Hz).

    Args:
        errors: (N, m) consecutive errors of one source (fix minus truth), evenly spaced in time.

    Returns:
        tau >= 1.

    Example (alternating errors are uncorrelated at lag 1; errors held for two samples are not):
        >>> correlation_time(torch.tensor([[1.0], [-1.0], [1.0], [-1.0], [1.0], [-1.0]]))
        1.0
        >>> round(correlation_time(torch.tensor([[1.0], [1.0], [-1.0], [-1.0]])), 4)
        1.6667
    """
    e = as_tensor(errors, "errors").to(torch.float64)
    if e.ndim != 2 or e.shape[0] < 3:
        raise ValueError(f"errors: expected shape (N >= 3, m), got {tuple(e.shape)}")
    e = e - e.mean(0)
    var = (e * e).mean(0)
    if bool((var <= 0).all()):
        return 1.0
    tau = 1.0
    for k in range(1, min(max_lag, e.shape[0] - 1) + 1):
        rho = float(((e[:-k] * e[k:]).mean(0) / var.clamp_min(1e-300)).mean())
        if rho < cutoff:
            break
        tau += 2.0 * rho
    return tau


def calibrate_fix_covariance(errors: Sequence[torch.Tensor]) -> tuple[torch.Tensor, dict[str, Any]]:
    """The EKF's R for a fix source from its errors on calibration runs with known poses.

    ``R = tau * cov``: the errors' covariance (pooled over the runs, :func:`fix_covariance`) times
    their integrated autocorrelation time (:func:`correlation_time`, averaged over the runs
    weighted by their length): n correlated fixes carry the information of n / tau independent ones.

    Args:
        errors: one (N_i, 2) tensor per calibration run of consecutive fix errors (fix minus the
            point the filter compares it with), N_i >= 3.

    Returns:
        ``(R (2, 2), info)`` with info ``cov`` (2 x 2 list), ``bias`` (2,), ``tau_samples``, ``n``.

    Example:
        >>> errors = torch.tensor([[1.0, 1.0], [1.0, 1.0], [-1.0, -1.0], [-1.0, -1.0]])
        >>> R, info = calibrate_fix_covariance([errors])
        >>> round(info["tau_samples"], 4), info["n"], R
        (1.6667, 4, tensor([[2.2222, 2.2222],
                [2.2222, 2.2222]], dtype=torch.float64))
    """
    if not errors:
        raise ValueError("calibrate_fix_covariance: no calibration errors")
    taus = [(correlation_time(e), len(e)) for e in errors]
    e = torch.cat([as_tensor(x, "errors").to(torch.float64) for x in errors])
    cov, bias, n = fix_covariance(e, torch.zeros_like(e), torch.ones(len(e), dtype=torch.bool))
    tau = sum(t * m for t, m in taus) / sum(m for _, m in taus)
    return cov * tau, {"cov": cov.tolist(), "bias": bias.tolist(), "tau_samples": tau, "n": n}
