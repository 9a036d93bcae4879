"""Fusion runner: odometry on a common time grid, measurement streams binned onto it, one batched EKF.

1. :func:`make_grid` integrates each trajectory's odometry into wheel travels per grid step of
   ``dt`` seconds and pads the trajectories to a common length with a validity mask.
2. A :class:`Stream` holds time-stamped measurements of one source for every trajectory (position
   fixes from vision retrieval or the WSN centroid, pose fixes, landmark sightings), each with its
   own covariance. Events are binned onto the grid: an event at time ``t`` is applied at the end of
   the step that contains it (the first grid time >= ``t``); several events of a stream in one step
   become "slots", applied one after the other.
3. :func:`run_filter` runs the :class:`~ssavlad_torch.ekf.BatchedEKF` over all trajectories at once
   (seeds are just more trajectories: :meth:`TimeGrid.repeat`, :meth:`Stream.repeat`), and returns
   the pose estimates, covariances and per-stream diagnostics (NIS, accepted / rejected counts), plus
   the landmark estimates in EKF-SLAM mode.
4. Per-source :class:`Perturbation` switches a source off, drops a fraction of its events, or
   corrupts a fraction with outliers (seeded), to test the robustness claim.

A heading loss (a long stretch without landmarks, after which the gate rejects the true sightings)
is handled by :class:`Reacquire`: after ``after`` consecutive gate rejections the pose covariance is
inflated so the next measurements are accepted again.

Shapes: B trajectories, T grid steps, S slots per step, m measurement components, L landmarks.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace
from typing import Mapping, Sequence

import numpy as np
import torch
from tqdm import tqdm

from ._checks import as_tensor, check_choice, check_shape
from .datasets.types import Odometry, Sightings
from .ekf import BatchedEKF
from .motion import DiffDrive, travels_from_velocity
from .observation import Biased, ObservationModel, OffsetPositionFix, PositionFix

__all__ = [
    "TimeGrid",
    "make_grid",
    "Stream",
    "Perturbation",
    "Reacquire",
    "AdaptiveNoise",
    "GaussMarkov",
    "FilterResult",
    "run_filter",
    "dead_reckoning",
    "bin_times",
    "odometry_offsets",
]

logger = logging.getLogger(__name__)

_COMPOSITE_ENTRIES = 1 << 20  # trajectories x steps of one composite prediction (its temporaries)


# -- time grid --------------------------------------------------------------------------------------
@dataclass
class TimeGrid:
    """A common time grid for B trajectories.

    Attributes:
        t: (B, T) float64 time of each grid step (s); step k covers ``(t[k-1], t[k]]``; NaN padding.
        u: (B, T, 2) wheel travels (S_L, S_R) over each step (m); step 0 has none (initial state).
        valid: (B, T) bool, False on padding.
        dt: step length (s).
        wheel_base: b (m) used to convert (v, omega) odometry to wheel travels.
        stats: what integration repaired, e.g. ``capped_gaps`` (odometry gaps longer than
            ``max_hold`` across which the robot is taken to stand still).
    """

    t: torch.Tensor
    u: torch.Tensor
    valid: torch.Tensor
    dt: float
    wheel_base: float
    stats: dict[str, int] = field(default_factory=dict)

    @property
    def batch_size(self) -> int:
        return self.t.shape[0]

    @property
    def num_steps(self) -> int:
        return self.t.shape[1]

    def take(self, index: torch.Tensor | Sequence[int]) -> "TimeGrid":
        """The grid of the trajectories ``index`` (any order, repeats allowed): row i is trajectory
        ``index[i]``. Builds batches of scenarios x trajectories."""
        i = torch.as_tensor(index, dtype=torch.long, device=self.t.device)
        return replace(self, t=self.t[i], u=self.u[i], valid=self.valid[i])

    def repeat(self, n: int) -> "TimeGrid":
        """The grid of ``n`` copies of every trajectory (trajectory-major: copy c of trajectory b
        is row ``b * n + c``), e.g. for seeds."""
        return self.take(torch.arange(self.batch_size).repeat_interleave(n))


def make_grid(
    odometry: Sequence[Odometry],
    *,
    dt: float,
    wheel_base: float,
    t_start: Sequence[float] | None = None,
    t_end: Sequence[float] | None = None,
    max_hold: float = 1.0,
    device: torch.device | str | None = None,
) -> TimeGrid:
    """Integrate velocity odometry onto a grid of ``dt`` seconds, one row per trajectory.

    Commands are piecewise constant: ``v[i], omega[i]`` hold from ``t[i]`` to ``t[i+1]`` (at most
    ``max_hold`` s, then the robot is taken to stand still). The travel of a step is the integral of
    the commands over it, converted to wheel travels with :func:`~ssavlad_torch.motion.travels_from_velocity`.

    Args:
        odometry: one :class:`~ssavlad_torch.datasets.types.Odometry` per trajectory.
        dt: grid step (s), > 0.
        wheel_base: b (m).
        t_start, t_end: per-trajectory grid start / end (default: first / last odometry time).
        max_hold: the longest time (s) a command is held.
        device: where the grid tensors live.

    Returns:
        A :class:`TimeGrid` (float64).
    """
    if not dt > 0:
        raise ValueError(f"dt: expected > 0, got {dt}")
    B = len(odometry)
    if B == 0:
        raise ValueError("odometry: need at least one trajectory")
    rows_t, rows_u = [], []
    capped = 0
    for b, od in enumerate(odometry):
        if len(od) < 2:
            raise ValueError(f"odometry[{b}]: need at least 2 samples, got {len(od)}")
        t = od.t
        if bool((np.diff(t) < 0).any()):
            raise ValueError(f"odometry[{b}]: times are not sorted")
        t0 = float(t[0]) if t_start is None else float(t_start[b])
        t1 = float(t[-1]) if t_end is None else float(t_end[b])
        if not t1 > t0:
            raise ValueError(f"trajectory {b}: grid end {t1} is not after its start {t0}")
        K = int(math.floor((t1 - t0) / dt + 1e-9)) + 1
        g = t0 + dt * np.arange(K)
        hold = np.minimum(np.diff(t), max_hold)
        capped += int((np.diff(t) > max_hold).sum())
        cs = np.concatenate([[0.0], np.cumsum(od.v[:-1] * hold)])
        cw = np.concatenate([[0.0], np.cumsum(od.omega[:-1] * hold)])
        j = np.clip(np.searchsorted(t, g, side="right") - 1, 0, len(t) - 1)
        since = np.clip(g - t[j], 0.0, max_hold)
        before = g < t[0]
        S = np.where(before, 0.0, cs[j] + od.v[j] * since)
        W = np.where(before, 0.0, cw[j] + od.omega[j] * since)
        dS = np.diff(S, prepend=S[0])
        dW = np.diff(W, prepend=W[0])
        rows_t.append(g)
        rows_u.append(travels_from_velocity(torch.from_numpy(dS), torch.from_numpy(dW), 1.0, wheel_base))
    T = max(len(g) for g in rows_t)
    tt = torch.full((B, T), float("nan"), dtype=torch.float64)
    uu = torch.zeros(B, T, 2, dtype=torch.float64)
    valid = torch.zeros(B, T, dtype=torch.bool)
    for b, (g, u) in enumerate(zip(rows_t, rows_u)):
        tt[b, : len(g)] = torch.from_numpy(g)
        uu[b, : len(g)] = u
        valid[b, : len(g)] = True
    return TimeGrid(t=tt.to(device), u=uu.to(device), valid=valid.to(device), dt=float(dt),
                    wheel_base=float(wheel_base), stats={"capped_gaps": capped})


def bin_times(grid: TimeGrid, t: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Grid step of each event: the first step whose time is >= the event time (B, E) long, -1 for
    invalid events and events outside a trajectory's grid."""
    g = torch.where(grid.valid, grid.t, torch.full_like(grid.t, float("inf")))
    t = t.to(device=g.device, dtype=torch.float64)
    safe = torch.where(valid, t, torch.zeros_like(t))
    k = torch.searchsorted(g.contiguous(), safe.contiguous(), side="left")
    n = grid.valid.sum(1, keepdim=True)
    inside = valid & (safe >= g[:, :1]) & (k < n)
    return torch.where(inside, k, torch.full_like(k, -1))


# -- measurement streams ----------------------------------------------------------------------------
def _pad(seqs: Sequence, name: str, trailing: tuple[int, ...], dtype: torch.dtype, fill: float) -> torch.Tensor:
    arrs = [torch.as_tensor(np.asarray(s) if not torch.is_tensor(s) else s).to(dtype) for s in seqs]
    for b, a in enumerate(arrs):
        if tuple(a.shape[1:]) != trailing:
            raise ValueError(f"{name}[{b}]: expected shape (E, {', '.join(map(str, trailing))}), got {tuple(a.shape)}"
                             if trailing else f"{name}[{b}]: expected shape (E,), got {tuple(a.shape)}")
    E = max([a.shape[0] for a in arrs] + [0])
    out = torch.full((len(arrs), E, *trailing), fill, dtype=dtype)
    for b, a in enumerate(arrs):
        out[b, : a.shape[0]] = a
    return out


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
            raise ValueError(f"AdaptiveNoise: expected window >= 1 and max_scale >= 1, got {self.window}, {self.max_scale}")


@dataclass(frozen=True)
class GaussMarkov:
    """A source's time-correlated error as a first-order Gauss-Markov process, one per fix
    component: ``b(t + d) = exp(-d / tau) b(t) + w``, stationary standard deviation ``sigma`` (so
    ``Var w = sigma^2 (1 - exp(-2 d / tau))``). :func:`run_filter` keeps it in the state (two
    columns after the landmarks) and adds it to the stream's fixes
    (:class:`~ssavlad_torch.observation.Biased`); the stream's R is then the white part only.
    :func:`~ssavlad_torch.wsn.fit_gauss_markov` fits both from errors with known truth.

    Attributes:
        sigma: stationary standard deviation per component (m): a float, or (B,) one per trajectory
            (e.g. candidate models side by side in one batch).
        tau: correlation time (s): a float or (B,).
    """

    sigma: float | torch.Tensor
    tau: float | torch.Tensor

    def __post_init__(self) -> None:
        for name in ("sigma", "tau"):
            v = torch.as_tensor(getattr(self, name), dtype=torch.float64)
            if v.ndim > 1 or not bool(((v > 0) & torch.isfinite(v)).all()):
                raise ValueError(f"GaussMarkov.{name}: expected finite values > 0 (a float or (B,)), got {v}")

    def transition(self, elapsed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(phi, q)`` of :meth:`~ssavlad_torch.ekf.BatchedEKF.markov_step` over ``elapsed`` (B,)
        seconds."""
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


@dataclass
class Stream:
    """Time-stamped measurements of one source, for every trajectory (padded).

    Build with :meth:`from_lists` (one array per trajectory). ``model`` is the observation model
    (:class:`~ssavlad_torch.observation.PositionFix` for vision / WSN fixes, ``PoseFix``,
    ``RangeBearing`` or ``LandmarkPose`` for sightings, with a known map or in SLAM mode).

    Attributes:
        name: the source's name (``"wsn"``, ``"vision"``, ``"landmarks"``), keys the diagnostics.
        t: (B, E) event times (s).
        z: (B, E, m) measurements (NaN components are missing).
        R: (m, m) shared or (B, E, m, m) per-event covariance.
        valid: (B, E) bool.
        model: the observation model.
        landmark: (B, E) landmark index for landmark models, else None.
        gate: chi-square gate probability for this stream, or None.
        adaptive: innovation-based R scaling (:class:`AdaptiveNoise`), or None.
        offset: (B, E, 2) for a :class:`~ssavlad_torch.observation.PositionFix` stream whose fixes
            measure a point at a body-frame offset from the robot (a windowed WSN centroid: see
            :func:`odometry_offsets`); each update then uses
            :class:`~ssavlad_torch.observation.OffsetPositionFix`. None: the fixes are of the robot.
        bias: the fixes' time-correlated error as a state (:class:`GaussMarkov`, position fixes
            only), or None (R covers the whole error).
    """

    name: str
    t: torch.Tensor
    z: torch.Tensor
    R: torch.Tensor
    valid: torch.Tensor
    model: ObservationModel
    landmark: torch.Tensor | None = None
    gate: float | None = None
    adaptive: AdaptiveNoise | None = None
    offset: torch.Tensor | None = None
    bias: GaussMarkov | None = None

    def __post_init__(self) -> None:
        if self.bias is not None and not isinstance(self.model, PositionFix):
            raise ValueError(f"{self.name}: a bias state applies to PositionFix streams, not {type(self.model).__name__}")

    @classmethod
    def from_lists(
        cls,
        name: str,
        t: Sequence,
        z: Sequence,
        R,
        model: ObservationModel,
        *,
        landmark: Sequence | None = None,
        gate: float | None = None,
        adaptive: AdaptiveNoise | None = None,
        offset: Sequence | None = None,
        bias: GaussMarkov | None = None,
    ) -> "Stream":
        """Pad per-trajectory arrays: ``t[b]`` (E_b,), ``z[b]`` (E_b, m), ``landmark[b]`` (E_b,),
        ``offset[b]`` (E_b, 2); ``R`` is (m, m) or a list of (E_b, m, m)."""
        m = model.dim
        tt = _pad(t, f"{name}.t", (), torch.float64, float("nan"))
        zz = _pad(z, f"{name}.z", (m,), torch.float64, float("nan"))
        if zz.shape[:2] != tt.shape:
            raise ValueError(f"{name}: t and z differ in length per trajectory")
        valid = ~torch.isnan(tt)
        lens = valid.sum(1)
        valid = torch.arange(tt.shape[1])[None, :] < lens[:, None]
        if not isinstance(R, (list, tuple)):  # one (m, m) for every event; a list is per trajectory
            RR = as_tensor(np.asarray(R) if not torch.is_tensor(R) else R, f"{name}.R", dtype=torch.float64)
            check_shape(RR, f"{name}.R", (m, m))
        else:
            RR = _pad(R, f"{name}.R", (m, m), torch.float64, 0.0)
        lm = None
        if model.uses_landmark:
            if landmark is None:
                raise ValueError(f"{name}: {type(model).__name__} needs landmark indices")
            lm = _pad(landmark, f"{name}.landmark", (), torch.long, -1)
        off = None
        if offset is not None:
            if not isinstance(model, PositionFix):
                raise ValueError(f"{name}: offsets apply to PositionFix streams, not {type(model).__name__}")
            off = _pad(offset, f"{name}.offset", (2,), torch.float64, 0.0)
            if off.shape[:2] != tt.shape:
                raise ValueError(f"{name}: t and offset differ in length per trajectory")
            bad = (~torch.isfinite(off).all(-1) & valid).nonzero()
            if len(bad):
                b, e = (int(v) for v in bad[0])
                raise ValueError(f"{name}.offset[{b}][{e}]: not finite ({len(bad)} such events)")
        return cls(name=name, t=tt, z=zz, R=RR, valid=valid, model=model, landmark=lm, gate=gate, adaptive=adaptive,
                   offset=off, bias=bias)

    @classmethod
    def from_sightings(
        cls,
        name: str,
        sightings: Sequence[Sightings | None],
        model: ObservationModel,
        R,
        *,
        gate: float | None = None,
    ) -> "Stream":
        """A landmark stream from per-trajectory :class:`~ssavlad_torch.datasets.types.Sightings`.

        For a 2-component model (:class:`~ssavlad_torch.observation.RangeBearing`) ``z`` is
        (range, bearing); for a 3-component one (:class:`~ssavlad_torch.observation.LandmarkPose`,
        Eq. 20) it is the landmark's position in the robot frame ``r (cos b, sin b)`` and
        ``rel_theta`` (NaN where the sensor gives none: that component is then missing).
        """
        if model.dim not in (2, 3) or not model.uses_landmark:
            raise ValueError(f"model: expected RangeBearing or LandmarkPose, got {model!r}")
        ts, zs, ls = [], [], []
        for s in sightings:
            if s is None:
                s = Sightings(t=np.zeros(0), landmark=np.zeros(0, np.int64), range=np.zeros(0), bearing=np.zeros(0))
            if model.dim == 2:
                z = np.stack([s.range, s.bearing], 1)
            else:
                z = np.stack([s.range * np.cos(s.bearing), s.range * np.sin(s.bearing), s.rel_theta], 1)
            ts.append(s.t)
            zs.append(z)
            ls.append(s.landmark)
        return cls.from_lists(name, ts, zs, R, model, landmark=ls, gate=gate)

    @property
    def per_event_R(self) -> bool:
        return self.R.ndim == 4

    def take(self, index: torch.Tensor | Sequence[int]) -> "Stream":
        """The stream of the trajectories ``index``, matching :meth:`TimeGrid.take`."""
        i = torch.as_tensor(index, dtype=torch.long)
        sel = lambda a: None if a is None else a[i]  # noqa: E731
        return replace(self, t=sel(self.t), z=sel(self.z), valid=sel(self.valid), landmark=sel(self.landmark),
                       R=sel(self.R) if self.per_event_R else self.R, offset=sel(self.offset),
                       bias=None if self.bias is None else self.bias.take(i))

    def repeat(self, n: int) -> "Stream":
        """``n`` copies of every trajectory, matching :meth:`TimeGrid.repeat`."""
        return self.take(torch.arange(self.t.shape[0]).repeat_interleave(n))


@dataclass(frozen=True)
class Perturbation:
    """Per-source corruption for robustness tests (seeded by :func:`run_filter`'s ``seed``).

    :func:`run_filter` takes one per stream (applied to every trajectory) or a sequence of B, one
    per trajectory, so different scenarios run side by side in one batch.

    Attributes:
        enabled: False switches the source off.
        drop_rate: fraction of events dropped at random.
        outlier_rate: fraction of (kept) events corrupted by additive noise.
        outlier_std: standard deviation of that noise per component (a float or one per component);
            e.g. 5 m on a position fix.
        silent_after: the source goes silent at this time (s, on the stream's clock): later events
            are dropped (a failing source), ``None``: never.
        seed: a trajectory's own random seed for its drops and outliers (so its draws do not depend
            on which other trajectories share the batch); ``None``: the run's generator.
    """

    enabled: bool = True
    drop_rate: float = 0.0
    outlier_rate: float = 0.0
    outlier_std: float | tuple[float, ...] = 5.0
    silent_after: float | None = None
    seed: int | None = None

    def __post_init__(self) -> None:
        for name in ("drop_rate", "outlier_rate"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"Perturbation.{name}: expected in [0, 1], got {v}")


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


@dataclass
class FilterResult:
    """Output of :func:`run_filter`.

    Attributes:
        t: (B, T) grid times; valid (B, T) its mask.
        x: (B, T, 3) pose estimates after the updates of each step.
        P: (B, T, 3, 3) pose covariances (None unless ``record_cov``).
        nis: per stream, (B, T, S) NIS of each slot (NaN where none).
        accepted: per stream, (B, T, S) bool.
        counts: per stream, a dict of (B,) long tensors: ``events`` (given), ``off`` (source
            switched off), ``silenced`` (after ``silent_after``), ``dropped`` (perturbation), ``corrupted`` (perturbation), ``outside``
            (no grid step), ``applied`` (reached the filter), ``accepted``, ``rejected`` (gate or a
            failed Cholesky), ``missing`` (nothing present, e.g. an uninitialised SLAM landmark's
            first sighting).
        reacquisitions: (B,) how often :class:`Reacquire` inflated each trajectory.
        landmarks, landmark_cov, landmark_initialized: SLAM estimates (B, L, 2), (B, L, 2, 2),
            (B, L); None without SLAM.
        filter: the final :class:`~ssavlad_torch.ekf.BatchedEKF`.
    """

    t: torch.Tensor
    valid: torch.Tensor
    x: torch.Tensor
    P: torch.Tensor | None
    nis: dict[str, torch.Tensor]
    accepted: dict[str, torch.Tensor]
    counts: dict[str, dict[str, torch.Tensor]]
    reacquisitions: torch.Tensor
    landmarks: torch.Tensor | None
    landmark_cov: torch.Tensor | None
    landmark_initialized: torch.Tensor | None
    filter: BatchedEKF


@dataclass
class _Binned:
    stream: Stream
    z: torch.Tensor           # (B, T, S, m)
    R: torch.Tensor           # (m, m) or (B, T, S, m, m)
    landmark: torch.Tensor | None  # (B, T, S)
    offset: torch.Tensor | None    # (B, T, S, 2)
    has: torch.Tensor         # (B, T, S)
    n_slots: np.ndarray       # (T,) slots used at each step (max over trajectories)
    counts: dict[str, torch.Tensor]


def _perturb(
    stream: Stream, p: Perturbation | Sequence[Perturbation | None] | None, gen: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """Apply a perturbation (one for all trajectories, or one per trajectory): returns the (possibly
    corrupted) z, the kept-event mask and counts."""
    valid, z = stream.valid, stream.z
    B, m = valid.shape[0], z.shape[-1]
    zeros = torch.zeros(B, dtype=torch.long)
    counts = {"events": valid.sum(1), "off": zeros.clone(), "silenced": zeros.clone(), "dropped": zeros.clone(),
              "corrupted": zeros.clone()}
    if p is None:
        return z, valid, counts
    rows = [p] * B if isinstance(p, Perturbation) else list(p)
    if len(rows) != B:
        raise ValueError(f"perturb[{stream.name!r}]: expected one Perturbation or {B} (one per trajectory), got {len(rows)}")
    rows = [r if r is not None else Perturbation() for r in rows]
    col = lambda f: torch.tensor([f(r) for r in rows], dtype=torch.float64)[:, None]  # noqa: E731
    enabled = col(lambda r: float(r.enabled)) > 0
    off = valid & ~enabled
    counts["off"] = off.sum(1)
    keep = valid & enabled
    silent = col(lambda r: math.inf if r.silent_after is None else r.silent_after)
    late = keep & (stream.t >= silent)
    counts["silenced"] = late.sum(1)
    keep = keep & ~late
    seeded = [i for i, r in enumerate(rows) if r.seed is not None]
    row_gens = {i: torch.Generator().manual_seed(int(rows[i].seed)) for i in seeded}

    def draw(fn, shape):  # (B, ...) random numbers; seeded rows from their own generator
        out = fn(shape, generator=gen, dtype=torch.float64)
        for i, g in row_gens.items():  # once per run, not per step
            out[i] = fn(shape[1:], generator=g, dtype=torch.float64)
        return out

    drop_rate = col(lambda r: r.drop_rate)
    if bool((drop_rate > 0).any()):
        drop = (draw(torch.rand, valid.shape) < drop_rate) & keep
        counts["dropped"] = drop.sum(1)
        keep = keep & ~drop
    outlier_rate = col(lambda r: r.outlier_rate)
    if bool((outlier_rate > 0).any()):
        bad = (draw(torch.rand, valid.shape) < outlier_rate) & keep
        std = torch.stack([torch.as_tensor(r.outlier_std, dtype=torch.float64).expand(m) for r in rows])  # (B, m)
        noise = draw(torch.randn, z.shape) * std[:, None, :]
        z = torch.where(bad[..., None], z + noise, z)
        for d in stream.model.angle_dims:  # keep corrupted angles in range
            z[..., d] = torch.atan2(torch.sin(z[..., d]), torch.cos(z[..., d]))
        counts["corrupted"] = bad.sum(1)
    return z, keep, counts


def _bin(grid: TimeGrid, stream: Stream, p: Perturbation | Sequence[Perturbation | None] | None,
         gen: torch.Generator) -> _Binned:
    B, T = grid.batch_size, grid.num_steps
    if stream.t.shape[0] != B:
        raise ValueError(f"stream {stream.name!r}: has {stream.t.shape[0]} trajectories, the grid {B}")
    z, keep, counts = _perturb(stream, p, gen)
    step = bin_times(grid, stream.t, keep.to(grid.t.device)).cpu()
    counts["outside"] = (keep & (step < 0)).sum(1)
    n_out = int(counts["outside"].sum())
    if n_out:
        logger.info("stream %r: %d of %d events fall outside their trajectory's grid and are not used",
                    stream.name, n_out, int(keep.sum()))
    use = step >= 0
    m = stream.model.dim
    # Slot = rank of the event among its trajectory's events in the same step.
    b_idx = torch.arange(B)[:, None].expand_as(step)
    key = torch.where(use, b_idx * (T + 1) + step, torch.full_like(step, B * (T + 1)))
    flat = key.reshape(-1)
    order = torch.argsort(flat, stable=True)
    sk = flat[order]
    first = torch.searchsorted(sk, sk, side="left")
    rank = torch.empty_like(flat)
    rank[order] = torch.arange(flat.numel()) - first
    slot = rank.reshape(step.shape)
    S = int(slot[use].max()) + 1 if bool(use.any()) else 0
    bb, ee = use.nonzero(as_tuple=True)
    kk, ss = step[bb, ee], slot[bb, ee]
    zb = torch.full((B, T, S, m), float("nan"), dtype=torch.float64)
    zb[bb, kk, ss] = z[bb, ee]
    has = torch.zeros(B, T, S, dtype=torch.bool)
    has[bb, kk, ss] = True
    if stream.per_event_R:
        Rb = torch.zeros(B, T, S, m, m, dtype=torch.float64)
        Rb[..., range(m), range(m)] = 1.0
        Rb[bb, kk, ss] = stream.R[bb, ee]
    else:
        Rb = stream.R
    lm = None
    if stream.landmark is not None:
        lm = torch.zeros(B, T, S, dtype=torch.long)
        lm[bb, kk, ss] = stream.landmark[bb, ee]
    off = None
    if stream.offset is not None:
        off = torch.zeros(B, T, S, 2, dtype=torch.float64)
        off[bb, kk, ss] = stream.offset[bb, ee]
    n_slots = has.any(0).sum(-1).numpy() if S else np.zeros(T, dtype=np.int64)
    counts["applied"] = use.sum(1)
    return _Binned(stream, zb, Rb, lm, off, has, n_slots, counts)


def run_filter(
    grid: TimeGrid,
    motion: DiffDrive,
    x0: torch.Tensor,
    P0: torch.Tensor,
    streams: Sequence[Stream] = (),
    *,
    perturb: Mapping[str, Perturbation | Sequence[Perturbation | None]] | None = None,
    seed: int = 0,
    num_landmarks: int = 0,
    reacquire: Reacquire | None = None,
    record_cov: bool = True,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
    layout: str = "auto",
    compile: bool = False,
    progress: bool = False,
) -> FilterResult:
    """Run the batched EKF over every trajectory of ``grid`` with the given measurement streams.

    Each step: predict with the step's wheel travels (Eq. 12), then the updates of each stream's
    slots in the order the streams are given (Eq. 13, gated per stream). A stream with ``offset``
    updates through :class:`~ssavlad_torch.observation.OffsetPositionFix`. A stream with ``bias``
    (:class:`GaussMarkov`) gets two bias columns in the state, after the landmarks, decayed over the
    elapsed time before each step's updates and added to its fixes
    (:class:`~ssavlad_torch.observation.Biased`).

    Args:
        grid: from :func:`make_grid` (B trajectories, T steps).
        motion: the motion model.
        x0: (B, 3) initial poses; P0: (B, 3, 3) or (3, 3).
        streams: measurement sources (:class:`Stream`), each with B trajectories.
        perturb: per stream name, a :class:`Perturbation` for every trajectory, or a sequence of B
            (one per trajectory, ``None`` for none).
        seed: seeds the perturbations.
        num_landmarks: EKF-SLAM state size (streams whose model is in SLAM mode need it).
        reacquire: heading-loss handling (None: off).
        record_cov: keep the pose covariance of every step. This predicts one step at a time;
            False predicts the steps between measurements together (exact, see
            :meth:`~ssavlad_torch.ekf.BatchedEKF.predict_steps`, and several times faster).
        dtype, device, layout, compile: of the filter (:class:`~ssavlad_torch.ekf.BatchedEKF`).
        progress: show a tqdm bar over time steps.

    Returns:
        :class:`FilterResult`.
    """
    names = [s.name for s in streams]
    if len(set(names)) != len(names):
        raise ValueError(f"streams: names must be unique, got {names}")
    for k in (perturb or {}):
        check_choice(k, "perturb", names)
    if any(s.model.in_state for s in streams) and num_landmarks == 0:
        raise ValueError("num_landmarks: a stream's model is in SLAM mode; give the number of landmarks")
    gen = torch.Generator().manual_seed(int(seed))
    binned = [_bin(grid, s, (perturb or {}).get(s.name), gen) for s in streams]
    dev = torch.device(device) if device is not None else grid.t.device
    B, T = grid.batch_size, grid.num_steps
    # Bias states (Stream.bias): two columns per biased stream after the landmarks, stationary prior.
    biased = [bs for bs in binned if bs.stream.bias is not None]
    bias_col: dict[str, int] = {}
    bias_cov = None
    for bs in biased:
        for name in ("sigma", "tau"):
            v = getattr(bs.stream.bias, name)
            if torch.is_tensor(v) and v.ndim == 1 and v.shape[0] != B:
                raise ValueError(f"{bs.stream.name}.bias.{name}: {v.shape[0]} values for {B} trajectories")
    if biased:
        start = as_tensor(x0, "x0").shape[1] + 2 * int(num_landmarks)
        bias_col = {bs.stream.name: start + 2 * i for i, bs in enumerate(biased)}
        var = torch.stack([bs.stream.bias.variance(B) for bs in biased for _ in range(2)], 1)  # (B, 2 E)
        bias_cov = torch.diag_embed(var)
    ekf = BatchedEKF(as_tensor(x0, "x0"), P0, num_landmarks=num_landmarks, bias_cov=bias_cov, dtype=dtype, device=dev,
                     layout=layout, compile=compile)
    # Grid times with padding holding the last valid time: a window's elapsed time ends at the
    # trajectory's last valid step.
    last = torch.where(grid.valid, torch.arange(T, device=grid.valid.device), 0).cummax(1).values
    t_grid = torch.nan_to_num(grid.t.gather(1, last), nan=0.0).to(device=dev, dtype=dtype)
    u = grid.u.to(device=dev, dtype=dtype)
    valid = grid.valid.to(dev)
    all_valid = grid.valid.all(0).cpu().numpy()
    for bs in binned:
        bs.z, bs.has = bs.z.to(device=dev, dtype=dtype), bs.has.to(dev)
        bs.R = bs.R.to(device=dev, dtype=dtype)
        if bs.landmark is not None:
            bs.landmark = bs.landmark.to(dev)
        if bs.offset is not None:
            bs.offset = bs.offset.to(device=dev, dtype=dtype)
    nis = {bs.stream.name: torch.full(bs.has.shape, float("nan"), dtype=dtype, device=dev) for bs in binned}
    acc = {bs.stream.name: torch.zeros(bs.has.shape, dtype=torch.bool, device=dev) for bs in binned}
    rejected_run = torch.zeros(B, dtype=torch.long, device=dev)
    reacq = torch.zeros(B, dtype=torch.long, device=dev)
    if reacquire is not None:
        Q_re = torch.diag(torch.tensor([reacquire.var_xy, reacquire.var_xy, reacquire.var_theta], dtype=dtype))
    # adaptive noise: per stream, the current R factor and the running noise-scale estimate (B,)
    scale = {bs.stream.name: torch.ones(B, dtype=dtype, device=dev) for bs in binned if bs.stream.adaptive}
    ema = {name: torch.ones(B, dtype=dtype, device=dev) for name in scale}
    # Steps without a measurement in any trajectory are predicted together, in one composite step
    # (exact: DiffDrive.propagate) up to the next step that has one; with record_cov, one by one.
    busy = np.zeros(T, dtype=bool)
    for bs in binned:
        busy |= bs.n_slots > 0
    busy[0] = busy[-1] = True
    ends = np.arange(T) if record_cov else np.flatnonzero(busy)
    max_window = max(1, _COMPOSITE_ENTRIES // max(B, 1))  # steps per composite prediction
    logger.debug("run_filter: %d trajectories, %d steps, %d with measurements", B, T, int(busy.sum()))
    xs, Ps = [], []
    bar = tqdm(total=T, disable=not progress, desc="filter", unit="step")
    prev = 0
    for k in ends.tolist():
        if k == prev + 1:
            ekf.predict(motion, u[:, k], None if all_valid[k] else valid[:, k])
        elif k > prev:  # steps prev+1 .. k at once; the poses in between are recorded as predicted
            for a in range(prev + 1, k + 1, max_window):  # (B, W, 3, 3) temporaries: bounded
                sl = slice(a, min(a + max_window, k + 1))
                poses = ekf.predict_steps(motion, u[:, sl], None if all_valid[sl].all() else valid[:, sl])
                xs.extend(poses.unbind(1))
            xs.pop()  # step k's pose is recorded after its updates
        bar.update(k - prev + (k == 0))
        if k > prev:
            elapsed = t_grid[:, k] - t_grid[:, prev]
            for bs in biased:  # exact over any number of steps: the motion leaves the bias alone
                c = bias_col[bs.stream.name]
                ekf.markov_step(*bs.stream.bias.transition(elapsed), columns=slice(c, c + 2))
        prev = k
        for bs in binned:
            for s in range(int(bs.n_slots[k])):
                R = bs.R if not bs.stream.per_event_R else bs.R[:, k, s]
                lm = None if bs.landmark is None else bs.landmark[:, k, s]
                ad = bs.stream.adaptive
                if ad is not None:
                    R = scale[bs.stream.name].view(-1, 1, 1) * R
                model = bs.stream.model if bs.offset is None else OffsetPositionFix(bs.offset[:, k, s])
                if bs.stream.bias is not None:
                    model = Biased(model, bias_col[bs.stream.name])
                d = ekf.update(bs.z[:, k, s], model, R, bs.has[:, k, s], gate=bs.stream.gate,
                               landmark=lm, diagnostics=True)
                nis[bs.stream.name][:, k, s] = d.nis
                acc[bs.stream.name][:, k, s] = d.accepted
                if ad is not None:
                    scale[bs.stream.name], ema[bs.stream.name] = _adapt(
                        scale[bs.stream.name], ema[bs.stream.name], d, R, ad)
                if reacquire is not None and bs.stream.gate is not None:
                    rej = d.active & ~d.accepted
                    rejected_run = torch.where(d.accepted, torch.zeros_like(rejected_run), rejected_run + rej.long())
                    trig = rejected_run >= reacquire.after
                    if bool(trig.any()):
                        ekf.add_pose_noise(Q_re, trig)
                        reacq = reacq + trig.long()
                        rejected_run = torch.where(trig, torch.zeros_like(rejected_run), rejected_run)
        xs.append(ekf.x[:, :3].clone())
        if record_cov:
            Ps.append(ekf.P[:, :3, :3].clone())
    bar.close()
    counts = {}
    for bs in binned:
        c = {k: v.to(dev) for k, v in bs.counts.items()}
        name = bs.stream.name
        present = bs.has & ~torch.isnan(bs.z).all(-1)
        c["accepted"] = acc[name].sum((1, 2))
        c["rejected"] = (present & ~acc[name] & ~torch.isnan(nis[name])).sum((1, 2))
        c["missing"] = (bs.has & torch.isnan(nis[name])).sum((1, 2))
        counts[name] = c
    lms = lcov = linit = None
    if num_landmarks:
        lms, lcov = ekf.landmarks()
        linit = ekf.initialized.clone()
    x = torch.stack(xs, 1)
    return FilterResult(
        t=grid.t.to(dev), valid=valid, x=x, P=torch.stack(Ps, 1) if record_cov else None, nis=nis, accepted=acc,
        counts=counts, reacquisitions=reacq, landmarks=lms, landmark_cov=lcov, landmark_initialized=linit, filter=ekf,
    )


def _adapt(scale: torch.Tensor, ema: torch.Tensor, d, R: torch.Tensor, ad: AdaptiveNoise):
    """One covariance-matching step (see :class:`AdaptiveNoise`) for the trajectories that had an
    active update; returns the new (scale, ema)."""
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
    r = (scale * r).clamp(0.0, ad.max_scale)
    a = 1.0 / ad.window
    ema = torch.where(d.active, (1 - a) * ema + a * r, ema)
    return ema.clamp(1.0, ad.max_scale), ema


def odometry_offsets(odometry: Odometry, t: np.ndarray, lag: float) -> np.ndarray:
    """Where the robot was ``lag`` seconds before each time ``t``, in its body frame at ``t``:
    (E, 2), from the odometry alone (piecewise-constant commands integrated exactly by
    :meth:`DiffDrive.pose_trajectory`; before the first command the robot is taken as still).

    A fix that averages over the window ``(t - w, t]`` (the WSN centroid) measures, for steady
    motion, the point half a window back: ``lag = w / 2``, about ``(-v w / 2, 0)``. Fed as
    :class:`Stream` ``offset``, the filter compares it with that point, not the current position.
    """
    if not lag >= 0:
        raise ValueError(f"lag: expected >= 0, got {lag}")
    if len(odometry) == 0:
        raise ValueError("odometry: no commands to integrate")
    f64 = torch.float64
    tk, v, w = (torch.as_tensor(a, dtype=f64) for a in (odometry.t, odometry.v, odometry.omega))
    # The arc of a (v, omega) command does not depend on the wheel base: any will do.
    drive = DiffDrive(1.0)
    knots = drive.pose_trajectory(torch.zeros(1, 3, dtype=f64),
                                  travels_from_velocity(v[:-1], w[:-1], torch.diff(tk), 1.0)[None])[0]

    def pose_at(q: torch.Tensor) -> torch.Tensor:  # (E,) -> (E, 3): the last command time, then a partial arc
        q = q.clamp(float(tk[0]), float(tk[-1]))
        i = (torch.searchsorted(tk, q, right=True) - 1).clamp(0, len(tk) - 1)
        part = travels_from_velocity(v[i], w[i], q - tk[i], 1.0)
        return drive.pose_trajectory(knots[i], part[:, None])[:, 1]

    q = torch.as_tensor(np.asarray(t, dtype=np.float64))
    p1, p0 = pose_at(q), pose_at(q - lag)
    d = p0[:, :2] - p1[:, :2]
    c, s_ = torch.cos(p1[:, 2]), torch.sin(p1[:, 2])
    return torch.stack([c * d[:, 0] + s_ * d[:, 1], -s_ * d[:, 0] + c * d[:, 1]], 1).numpy()


def dead_reckoning(grid: TimeGrid, motion: DiffDrive, x0: torch.Tensor) -> torch.Tensor:
    """Odometry alone from ``x0`` (B, 3): poses (B, T, 3) at the grid steps (closed form)."""
    x0 = as_tensor(x0, "x0", dtype=torch.float64, device=grid.u.device)
    check_shape(x0, "x0", ("B", 3), B=grid.batch_size)
    return motion.pose_trajectory(x0, grid.u[:, 1:])
