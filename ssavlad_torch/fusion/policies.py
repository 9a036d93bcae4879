"""Per-source policies of the filter run, and the hooks through which :func:`~ssavlad_torch.fusion.run_filter`
calls them.

A policy is a frozen configuration (:class:`AdaptiveNoise`, :class:`GaussMarkov`, :class:`Reacquire`).
For one run, :meth:`start` gives its :class:`Hook`: a small object that holds the run's mutable
per-trajectory state and overrides one of the two points at which the runner calls every hook:

- :meth:`Hook.elapse`, the time update of the hook's own state columns over the elapsed time, after
  the motion prediction (Eq. 12): :class:`GaussMarkov` decays its bias columns;
- :meth:`Hook.update`, around one measurement update (Eq. 13): it gets the nominal R and a function
  that runs the update with a given R, so it may change R before and act on the diagnostics after.
  :class:`AdaptiveNoise` scales R and learns the scale; :class:`Reacquire` counts gate rejections
  and inflates the pose covariance.

Shapes: B trajectories, m measurement components.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from ..ekf import BatchedEKF, UpdateDiagnostics

__all__ = ["Hook", "AdaptiveNoise", "GaussMarkov", "Reacquire"]

#: Runs one measurement update (Eq. 13) with the given (m, m) or (B, m, m) covariance.
Apply = Callable[[torch.Tensor], UpdateDiagnostics]


class Hook:
    """One policy's state during one run. The runner calls both points for every hook; each policy
    overrides the one it needs (the defaults do nothing)."""

    def elapse(self, ekf: BatchedEKF, elapsed: torch.Tensor) -> None:
        """Time update over ``elapsed`` (B,) seconds, after the prediction to the current step."""

    def update(self, ekf: BatchedEKF, R: torch.Tensor, apply: Apply) -> UpdateDiagnostics:
        """One update of a stream this hook belongs to: ``apply(R)`` runs it with covariance ``R``
        ((m, m) or (B, m, m)) and returns its diagnostics."""
        return apply(R)


# -- adaptive measurement noise ---------------------------------------------------------------------
@dataclass(frozen=True)
class AdaptiveNoise:
    """Innovation-based adaptive measurement noise (covariance matching; Mehra 1972, Mohamed &
    Schwarz 1999) for a source whose nominal R may be too optimistic, e.g. retrieval fixes whose
    quality changes with lighting, or fixes with time-correlated errors.

    Each applied or gated update gives an unbiased estimate of the noise scale,
    ``r = (y^T R^-1 y - tr(R^-1 H P H^T)) / m`` (``H P H^T = S - lambda R``). Its exponential moving
    average over about ``window`` updates, clipped to ``[1, max_scale]``, becomes the factor
    ``lambda`` by which the next updates of that trajectory multiply R: a source that has been
    inconsistent recently is trusted less, and regains its nominal weight once it agrees again.
    """

    window: int = 10
    max_scale: float = 100.0

    def __post_init__(self) -> None:
        if self.window < 1 or not self.max_scale >= 1:
            raise ValueError(f"AdaptiveNoise: expected window >= 1 and max_scale >= 1, got {self.window}, "
                             f"{self.max_scale}")

    def start(self, B: int, dtype: torch.dtype, device: torch.device) -> "_AdaptiveHook":
        """The hook of one run over B trajectories: factor and running estimate start at 1."""
        return _AdaptiveHook(self, torch.ones(B, dtype=dtype, device=device),
                             torch.ones(B, dtype=dtype, device=device))


class _AdaptiveHook(Hook):
    """:class:`AdaptiveNoise` during a run: the current R factor ``scale`` and the running
    noise-scale estimate ``ema``, both (B,)."""

    def __init__(self, config: AdaptiveNoise, scale: torch.Tensor, ema: torch.Tensor) -> None:
        self.config, self.scale, self.ema = config, scale, ema

    def update(self, ekf: BatchedEKF, R: torch.Tensor, apply: Apply) -> UpdateDiagnostics:
        R = self.scale.view(-1, 1, 1) * R
        d = apply(R)
        self._learn(d, R)
        return d

    def _learn(self, d: UpdateDiagnostics, R: torch.Tensor) -> None:
        """One covariance-matching step for the trajectories that had an active update; ``R`` is
        the (B, m, m) covariance the update used."""
        y = torch.nan_to_num(d.innovation)
        Rb = R.expand(y.shape[0], *R.shape[-2:]) if R.ndim == 2 else R
        present = ~torch.isnan(d.innovation)
        eye = torch.eye(Rb.shape[-1], dtype=Rb.dtype, device=Rb.device)
        # Missing components: decoupled unit rows, contributing 0 below.
        pm = (present.unsqueeze(-1) & present.unsqueeze(-2)).to(Rb.dtype)
        Rp = Rb * pm + eye * (1 - pm)
        HPH = (d.S - Rp) * pm
        # R here is already scale * R_nominal: the estimate relative to it is rescaled to R_nominal.
        Ry = torch.linalg.solve(Rp, y.unsqueeze(-1)).squeeze(-1)
        RH = torch.linalg.solve(Rp, HPH)
        r = ((y * Ry).sum(-1) - RH.diagonal(dim1=-2, dim2=-1).sum(-1)) / d.dof.clamp_min(1).to(y.dtype)
        r = (self.scale * r).clamp(0.0, self.config.max_scale)
        a = 1.0 / self.config.window
        self.ema = torch.where(d.active, (1 - a) * self.ema + a * r, self.ema)
        self.scale = self.ema.clamp(1.0, self.config.max_scale)


# -- time-correlated fix errors ---------------------------------------------------------------------
@dataclass(frozen=True)
class GaussMarkov:
    """A source's time-correlated error as a first-order Gauss-Markov process, one per fix
    component: ``b(t + d) = exp(-d / tau) b(t) + w``, stationary standard deviation ``sigma`` (so
    ``Var w = sigma^2 (1 - exp(-2 d / tau))``). :func:`~ssavlad_torch.fusion.run_filter` keeps it
    in the state (two columns after the landmarks) and adds it to the stream's fixes
    (:class:`~ssavlad_torch.observation.Biased`); the stream's R is then the white part only.
    The sweep sets ``sigma`` from a share of the calibrated WSN error variance and ``tau`` from its
    config (``filter.wsn.bias``; :func:`~ssavlad_torch.wsn.calibrate_fix_covariance`).

    Attributes:
        sigma: stationary standard deviation per component (m): a float, or (B,) one per trajectory
            (e.g. candidate models side by side in one batch).
        tau: correlation time (s): a float or (B,).

    >>> phi, q = GaussMarkov(sigma=2.0, tau=10.0).transition(torch.tensor([0.0, 10.0], dtype=torch.float64))
    >>> phi.tolist(), round(float(q[1]), 6)
    ([1.0, 0.36787944117144233], 3.458659)
    """

    sigma: float | torch.Tensor
    tau: float | torch.Tensor

    def __post_init__(self) -> None:
        for name in ("sigma", "tau"):
            v = torch.as_tensor(getattr(self, name), dtype=torch.float64)
            if v.ndim > 1 or not bool(((v > 0) & torch.isfinite(v)).all()):
                raise ValueError(f"GaussMarkov.{name}: expected finite values > 0 (a float or (B,)), got {v}")

    def transition(self, elapsed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(phi, q)`` (B,) of :meth:`~ssavlad_torch.ekf.BatchedEKF.markov_step` over ``elapsed``
        (B,) seconds."""
        tau = torch.as_tensor(self.tau, dtype=elapsed.dtype, device=elapsed.device)
        sigma = torch.as_tensor(self.sigma, dtype=elapsed.dtype, device=elapsed.device)
        phi = torch.exp(-elapsed / tau)
        return phi, sigma * sigma * (1.0 - phi * phi)

    def variance(self, B: int) -> torch.Tensor:
        """(B,) stationary variance per trajectory."""
        sigma = torch.as_tensor(self.sigma, dtype=torch.float64)
        return (sigma * sigma).expand(B)

    def take(self, index: torch.Tensor) -> "GaussMarkov":
        """The model of the trajectories ``index`` (per-trajectory parameters are indexed)."""
        pick = lambda v: v[index] if torch.is_tensor(v) and v.ndim == 1 else v  # noqa: E731
        return GaussMarkov(pick(self.sigma), pick(self.tau))

    def start(self, column: int, B: int, name: str) -> "_BiasHook":
        """The hook of one run over B trajectories whose bias is state columns ``column``,
        ``column + 1``; ``name`` (the stream's) labels errors."""
        for p in ("sigma", "tau"):
            v = getattr(self, p)
            if torch.is_tensor(v) and v.ndim == 1 and v.shape[0] != B:
                raise ValueError(f"{name}.bias.{p}: {v.shape[0]} values for {B} trajectories")
        return _BiasHook(self, int(column))


class _BiasHook(Hook):
    """:class:`GaussMarkov` during a run: its bias columns ``column``, ``column + 1``."""

    def __init__(self, config: GaussMarkov, column: int) -> None:
        self.config, self.column = config, column

    def elapse(self, ekf: BatchedEKF, elapsed: torch.Tensor) -> None:
        # Exact over any number of steps: the motion leaves the bias columns alone.
        ekf.markov_step(*self.config.transition(elapsed), columns=slice(self.column, self.column + 2))


# -- re-acquisition after a heading loss ------------------------------------------------------------
@dataclass(frozen=True)
class Reacquire:
    """Re-acquisition after a heading loss: once a trajectory's gated measurements have been
    rejected ``after`` times in a row (accepted ones reset the count), its pose covariance is
    inflated by ``diag(var_xy, var_xy, var_theta)`` so the next measurements pass the gate.
    """

    after: int = 5
    var_xy: float = 0.25
    var_theta: float = 0.25

    def __post_init__(self) -> None:
        if self.after < 1:
            raise ValueError(f"Reacquire.after: expected >= 1, got {self.after}")

    def start(self, B: int, dtype: torch.dtype, device: torch.device) -> "_ReacquireHook":
        """The hook of one run over B trajectories, shared by all its gated streams (a rejection
        run counts across them)."""
        Q = torch.diag(torch.tensor([self.var_xy, self.var_xy, self.var_theta], dtype=dtype))
        zeros = torch.zeros(B, dtype=torch.long, device=device)
        return _ReacquireHook(self, Q, zeros, zeros.clone())


class _ReacquireHook(Hook):
    """:class:`Reacquire` during a run: the (3, 3) inflation ``Q``, each trajectory's current run
    of rejections ``rejected_run`` (B,) and its number of inflations ``count`` (B,)."""

    def __init__(self, config: Reacquire, Q: torch.Tensor, rejected_run: torch.Tensor,
                 count: torch.Tensor) -> None:
        self.config, self.Q, self.rejected_run, self.count = config, Q, rejected_run, count

    def update(self, ekf: BatchedEKF, R: torch.Tensor, apply: Apply) -> UpdateDiagnostics:
        d = apply(R)
        run = self.rejected_run
        rej = d.active & ~d.accepted
        run = torch.where(d.accepted, torch.zeros_like(run), run + rej.long())
        trig = run >= self.config.after
        if bool(trig.any()):
            ekf.add_pose_noise(self.Q, trig)
            self.count = self.count + trig.long()
            run = torch.where(trig, torch.zeros_like(run), run)
        self.rejected_run = run
        return d
