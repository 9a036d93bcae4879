"""The common time grid and the odometry on it.

:func:`make_grid` integrates each trajectory's velocity odometry into wheel travels per grid step
of ``dt`` seconds (the inputs of the prediction, Eq. 12) and pads the trajectories to a common
length with a validity mask. :func:`bin_times` maps event times to grid steps,
:func:`dead_reckoning` integrates the grid's travels alone, and :func:`odometry_offsets` gives the
body-frame point a windowed fix describes.

Shapes: B trajectories, T grid steps, E events per trajectory.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np
import torch

from .._checks import as_tensor, check_shape
from ..datasets.types import Odometry
from ..motion import DiffDrive, travels_from_velocity

__all__ = ["TimeGrid", "make_grid", "bin_times", "odometry_offsets", "dead_reckoning"]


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
        """B."""
        return self.t.shape[0]

    @property
    def num_steps(self) -> int:
        """T (the longest trajectory's)."""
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


def _integrate(od: Odometry, t0: float, t1: float, dt: float, max_hold: float,
               wheel_base: float) -> tuple[np.ndarray, torch.Tensor, int]:
    """One trajectory's grid: times (K,), wheel travels (K, 2) and the number of capped gaps."""
    t = od.t
    K = int(math.floor((t1 - t0) / dt + 1e-9)) + 1
    g = t0 + dt * np.arange(K)
    hold = np.minimum(np.diff(t), max_hold)
    capped = int((np.diff(t) > max_hold).sum())
    # Travel and turn accumulated up to each command time, then the held command up to each grid time.
    cs = np.concatenate([[0.0], np.cumsum(od.v[:-1] * hold)])
    cw = np.concatenate([[0.0], np.cumsum(od.omega[:-1] * hold)])
    j = np.clip(np.searchsorted(t, g, side="right") - 1, 0, len(t) - 1)
    since = np.clip(g - t[j], 0.0, max_hold)
    before = g < t[0]
    S = np.where(before, 0.0, cs[j] + od.v[j] * since)
    W = np.where(before, 0.0, cw[j] + od.omega[j] * since)
    dS = np.diff(S, prepend=S[0])
    dW = np.diff(W, prepend=W[0])
    return g, travels_from_velocity(torch.from_numpy(dS), torch.from_numpy(dW), 1.0, wheel_base), capped


def make_grid(
    odometry: Sequence[Odometry],
    *,
    dt: float,
    wheel_base: float,
    t_start: Sequence[float] | None = None,
    t_end: Sequence[float] | None = None,
    max_hold: float = 1.0,
    stamp: str = "start",
    device: torch.device | str | None = None,
) -> TimeGrid:
    """Integrate velocity odometry onto a grid of ``dt`` seconds, one row per trajectory.

    Commands are piecewise constant: ``v[i], omega[i]`` hold from ``t[i]`` to ``t[i+1]`` (at most
    ``max_hold`` s, then the robot is taken to stand still). The travel of a step is the integral of
    the commands over it, converted to wheel travels with
    :func:`~ssavlad_torch.motion.travels_from_velocity`.

    Args:
        odometry: one :class:`~ssavlad_torch.datasets.types.Odometry` per trajectory.
        dt: grid step (s), > 0.
        wheel_base: b (m).
        t_start, t_end: per-trajectory grid start / end (default: first / last odometry time).
        max_hold: the longest time (s) a command is held.
        stamp: ``"start"`` (the :class:`~ssavlad_torch.datasets.types.Odometry` convention, default):
            message i's command drives ``(t[i], t[i+1]]``; ``"end"``: it reports the motion of the
            interval before it, ``(t[i-1], t[i]]`` (a velocity measured from the encoders and sent
            when the interval ends), so ``v[i+1], omega[i+1]`` drive ``(t[i], t[i+1]]``. The two
            differ only where the messages are unevenly spaced or the command changes, most at
            gaps.
        device: where the grid tensors live.

    Returns:
        A :class:`TimeGrid` (float64), T the longest trajectory's number of steps.

    >>> od = Odometry(t=np.array([0.0, 1.0, 2.0]), v=np.array([1.0, 1.0, 0.0]), omega=np.zeros(3))
    >>> g = make_grid([od], dt=0.5, wheel_base=0.2)
    >>> g.t.tolist(), g.u[0, :, 0].tolist()
    ([[0.0, 0.5, 1.0, 1.5, 2.0]], [0.0, 0.5, 0.5, 0.5, 0.5])
    >>> make_grid([od], dt=0.5, wheel_base=0.2, stamp="end").u[0, :, 0].tolist()  # v[2] = 0 drives (1, 2]
    [0.0, 0.5, 0.5, 0.0, 0.0]
    """
    if not dt > 0:
        raise ValueError(f"dt: expected > 0, got {dt}")
    if stamp not in ("start", "end"):
        raise ValueError(f"stamp: expected 'start' or 'end', got {stamp!r}")
    B = len(odometry)
    if B == 0:
        raise ValueError("odometry: need at least one trajectory")
    rows_t, rows_u = [], []
    capped = 0
    for b, od in enumerate(odometry):
        if len(od) < 2:
            raise ValueError(f"odometry[{b}]: need at least 2 samples, got {len(od)}")
        if bool((np.diff(od.t) < 0).any()):
            raise ValueError(f"odometry[{b}]: times are not sorted")
        t0 = float(od.t[0]) if t_start is None else float(t_start[b])
        t1 = float(od.t[-1]) if t_end is None else float(t_end[b])
        if stamp == "end":  # v[i + 1] drives (t[i], t[i + 1]]; the last command is held beyond
            od = Odometry(t=od.t, v=np.append(od.v[1:], od.v[-1]),
                          omega=np.append(od.omega[1:], od.omega[-1]))
        if not t1 > t0:
            raise ValueError(f"trajectory {b}: grid end {t1} is not after its start {t0}")
        g, u, n_capped = _integrate(od, t0, t1, dt, max_hold, wheel_base)
        rows_t.append(g)
        rows_u.append(u)
        capped += n_capped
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
    """Grid step of each event: the first step whose time is >= the event time.

    Args:
        grid: B trajectories.
        t: (B, E) event times (s).
        valid: (B, E) bool.

    Returns:
        (B, E) long, -1 for invalid events and events outside a trajectory's grid.

    >>> od = Odometry(t=np.array([0.0, 2.0]), v=np.zeros(2), omega=np.zeros(2))
    >>> g = make_grid([od], dt=1.0, wheel_base=0.2)
    >>> bin_times(g, torch.tensor([[0.0, 0.3, 1.0, 2.5]]), torch.ones(1, 4, dtype=torch.bool)).tolist()
    [[0, 1, 1, -1]]
    """
    g = torch.where(grid.valid, grid.t, torch.full_like(grid.t, float("inf")))
    t = t.to(device=g.device, dtype=torch.float64)
    safe = torch.where(valid, t, torch.zeros_like(t))
    k = torch.searchsorted(g.contiguous(), safe.contiguous(), side="left")
    n = grid.valid.sum(1, keepdim=True)
    inside = valid & (safe >= g[:, :1]) & (k < n)
    return torch.where(inside, k, torch.full_like(k, -1))


def odometry_offsets(odometry: Odometry, t: np.ndarray, lag: float) -> np.ndarray:
    """Where the robot was ``lag`` seconds before each time ``t``, in its body frame at ``t``:
    (E, 2), from the odometry alone (piecewise-constant commands integrated exactly by
    :meth:`~ssavlad_torch.motion.DiffDrive.pose_trajectory`; before the first command the robot is
    taken as still).

    A fix that averages over the window ``(t - w, t]`` (the WSN centroid) measures, for steady
    motion, the point half a window back: ``lag = w / 2``, about ``(-v w / 2, 0)``. Fed as
    :class:`~ssavlad_torch.fusion.Stream` ``offset``, the filter compares it with that point, not
    the current position.

    >>> line = Odometry(t=np.arange(0.0, 10.0, 0.1), v=np.full(100, 0.4), omega=np.zeros(100))
    >>> odometry_offsets(line, np.array([5.0]), 2.0).round(12).tolist()
    [[-0.8, 0.0]]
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
    """Odometry alone from ``x0`` (B, 3): poses (B, T, 3) at the grid steps (closed form, the mean
    of Eq. 12 without updates)."""
    x0 = as_tensor(x0, "x0", dtype=torch.float64, device=grid.u.device)
    check_shape(x0, "x0", ("B", 3), B=grid.batch_size)
    return motion.pose_trajectory(x0, grid.u[:, 1:])
