"""The iterated extended Kalman smoother (IEKS) for EKF-SLAM: Gauss-Newton on a whole run.

An RTS smoother over one linearisation cannot change an EKF-SLAM map: landmarks are static, so
their smoothed estimate is the final filtered one. Iterating can (Bell 1994, "The iterated Kalman
smoother as a Gauss-Newton method"): iteration i + 1 runs the Kalman filter on the model
linearised about iteration i's smoothed trajectory and map (the reference), then the RTS smoother
(:func:`~ssavlad_torch.ekf.smoother.rts_smooth`) over the full state, pose and landmark columns.
Its smoothed estimate is the minimiser of the linearised batch problem, so the iteration is
Gauss-Newton on the negative log posterior of the whole run, and its fixed point satisfies the
batch normal equations (tested with autograd).

The batch problem is posed on the steps the filter visits (:func:`~ssavlad_torch.fusion.runner._schedule`:
every step with a sighting of any trajectory, and the first and last): the poses ``p_j`` there and
the landmarks ``m``, with

- the prior ``p_0 ~ N(x0, P0)``;
- a motion factor per window between visited steps, ``p_j = f_W(p_j-1, u) + w``, ``f_W`` the
  composite dead reckoning and ``w ~ N(0, Qc)``, ``Qc`` the window's accumulated noise (Eq. 12,
  :meth:`~ssavlad_torch.motion.DiffDrive.propagate`, evaluated along the reference);
- a range-bearing factor per sighting it uses, ``z = h(p_j, m_l) + v``, ``v ~ N(0, R)`` (Eq. 13).

The affine models of a pass about the reference ``x_ref``: ``f_W(p_ref) + Phi (p - p_ref)`` and
``h(x_ref) + H (x - x_ref)`` with ``Phi``, ``H`` at the reference (headings wrapped). A first
sighting places its landmark by the affine model's inverse about the reference's landmark,
``m = m_ref + H_m^-1 (z - h(x_ref) - H_p (p - p_ref))``, the exact flat-prior update of the affine
model (:func:`~ssavlad_torch.ekf.slam.initialize` with ``G_x = -H_m^-1 H_p``, ``G_z = H_m^-1``).

The gate is applied at the reference: a sighting is used if its NIS at the smoothed estimate,
with the smoothed covariance, is within the stream's chi-square gate, so sightings the online
filter rejected can come back. First sightings always place their landmark.

Plain Gauss-Newton steps can overshoot (a large heading error: the cost rises, and the iteration
may not converge). ``step="line_search"`` (Saerkkae and Svensson 2020, "Levenberg-Marquardt and
line-search extended Kalman smoothers", ICASSP) takes, per trajectory, the first of
``x_ref + alpha (x_gn - x_ref)``, ``alpha = 1, 1/2, 1/4, ...`` (trajectory and map) whose batch cost,
with the sightings the pass used and the motion noise along it (``IEKSResult.costs``), is below
the reference's; a trajectory whose cost falls at no
alpha keeps its estimate and stops. The returned covariances are the last pass's, linearised at
its reference: for a trajectory that stopped they are those of its estimate exactly (its last
pass ran about it), else (``max_iterations`` reached) those of the previous reference, as for
the plain IEKS.

Memory: the pass records the filtered state and covariance of every visited step, (B, K, n, n)
with ``n = 3 + 2 L``; the smoother recomputes the predicted covariances from them.
Batched over trajectories, any device, the state's dtype (float64).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ..ekf import batch_first, slam, state
from ..ekf.gating import chi2_quantile
from ..ekf.smoother import rts_smooth
from ..geometry import POSE_DIM, landmark_columns, wrap_angle
from ..motion import process_noise
from ..observation import RangeBearing
from .grid import TimeGrid
from .ieks_step import line_search, step_sizes
from .runner import FilterResult, _schedule
from .streams import Stream, _bin, _Binned

__all__ = ["IEKSResult", "ieks_slam"]

logger = logging.getLogger(__name__)


@dataclass
class IEKSResult:
    """Output of :func:`ieks_slam`.

    Attributes:
        x: (B, T, 3) smoothed poses at every grid step (between visited steps: dead reckoning from
            the smoothed pose of the window's start).
        visited: (K,) the visited grid steps; poses: (B, K, 3) the smoothed poses there.
        landmarks, landmark_cov, landmark_initialized: the map (B, L, 2), (B, L, 2, 2), (B, L).
        used: (B, T, S) bool, the sightings the last pass updated with (first sightings excluded).
        iterations: passes run (iteration 0, the start, excluded); converged: whether every
            trajectory stopped by the rule (:func:`ieks_slam`'s ``tolerance``), robot_converged
            (B,) each one's; steps: the largest Gauss-Newton step of each iteration (over the
            trajectories not yet stopped); costs: per iteration, each trajectory's negative log
            posterior at the new estimate (its motion noise along it, the sightings the pass
            used): stationary at a fixed point; alphas (line search): per iteration each
            trajectory's step length (0: kept its estimate); robot_steps: per iteration each
            trajectory's Gauss-Newton step (0 once it stopped).
        counts: per stream name, ``accepted`` / ``rejected`` / ``initialized`` (B,) of the last pass.
        reacquisitions: (B,) zeros (the smoother does not re-acquire).
        seconds: wall time of the iterations.
    """

    x: torch.Tensor
    visited: torch.Tensor
    poses: torch.Tensor
    landmarks: torch.Tensor
    landmark_cov: torch.Tensor
    landmark_initialized: torch.Tensor
    used: torch.Tensor
    iterations: int
    converged: bool
    steps: list[float] = field(default_factory=list)
    costs: list[list[float]] = field(default_factory=list)
    alphas: list[list[float]] = field(default_factory=list)
    robot_steps: list[list[float]] = field(default_factory=list)
    robot_converged: list[bool] = field(default_factory=list)
    counts: dict[str, dict[str, torch.Tensor]] = field(default_factory=dict)
    reacquisitions: torch.Tensor | None = None
    seconds: float = 0.0

    def summary(self) -> dict:
        """The JSON entry of the iterations."""
        return {"iterations": self.iterations, "converged": self.converged,
                "robot_converged": self.robot_converged, "alphas": self.alphas,
                "robot_steps": self.robot_steps,
                "steps": [float(s) for s in self.steps], "costs": self.costs,
                "seconds": round(self.seconds, 3)}


class _AffineRangeBearing:
    """Range-bearing sightings (SLAM mode) on the affine model about ``x_ref`` (B, n), for one
    sighted landmark per trajectory, ``landmark`` (B,); ``ref_ok`` (B,) False: no reference for it
    (its first sighting is then placed by the nonlinear inverse at the estimate)."""

    dim = 2
    angle_dims = (1,)
    uses_landmark = True
    in_state = True

    def __init__(self, x_ref: torch.Tensor, landmark: torch.Tensor, ref_ok: torch.Tensor) -> None:
        self._rb = RangeBearing()
        self.x_ref, self.landmark, self.ref_ok = x_ref, landmark, ref_ok
        self.H = self._rb.jacobian(x_ref, landmark)  # (B, 2, n)
        self.h_ref = self._rb.h(x_ref, landmark)

    def _dx(self, x: torch.Tensor) -> torch.Tensor:
        d = x - self.x_ref
        return torch.cat([d[:, :2], wrap_angle(d[:, 2:3]), d[:, 3:]], 1)

    def h(self, x: torch.Tensor, landmark: torch.Tensor | None = None) -> torch.Tensor:
        zhat = self.h_ref + (self.H @ self._dx(x)[:, :, None])[:, :, 0]
        return torch.stack([zhat[:, 0], wrap_angle(zhat[:, 1])], -1)

    def jacobian(self, x: torch.Tensor, landmark: torch.Tensor | None = None) -> torch.Tensor:
        return self.H

    def residual(self, z: torch.Tensor, zhat: torch.Tensor) -> torch.Tensor:
        return self._rb.residual(z, zhat)

    def _blocks(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``H_m^-1`` (B, 2, 2) (closed form: no error where a row has no reference) and ``H_p``."""
        B = self.H.shape[0]
        cols = landmark_columns(self.landmark)
        Hm = self.H.gather(2, cols[:, None, :].expand(B, 2, 2))
        det = Hm[:, 0, 0] * Hm[:, 1, 1] - Hm[:, 0, 1] * Hm[:, 1, 0]
        adj = torch.stack([torch.stack([Hm[:, 1, 1], -Hm[:, 0, 1]], -1),
                           torch.stack([-Hm[:, 1, 0], Hm[:, 0, 0]], -1)], 1)
        return adj / det[:, None, None], self.H[:, :, :POSE_DIM]

    def inverse(self, x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        Hm_inv, Hp = self._blocks()
        y = self._rb.residual(z, self.h_ref) - (Hp @ self._dx(x)[:, :POSE_DIM, None])[:, :, 0]
        m_ref = self.x_ref.gather(1, landmark_columns(self.landmark))
        m = m_ref + (Hm_inv @ y[:, :, None])[:, :, 0]
        return torch.where(self.ref_ok[:, None], m, self._rb.inverse(x, z))

    def inverse_jacobians(self, x: torch.Tensor, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        Hm_inv, Hp = self._blocks()
        Gx, Gz = self._rb.inverse_jacobians(x, z)
        ok = self.ref_ok[:, None, None]
        return torch.where(ok, -Hm_inv @ Hp, Gx), torch.where(ok, Hm_inv, Gz)


@dataclass
class _Pass:
    """One filter pass's records at the K visited steps: filtered x (B, K, n), P (B, K, n, n),
    predicted x (B, K, n), the windows' Phi and Qc (B, K, 3, 3); used / init (B, T, S) bool;
    the final ``initialized`` (B, L)."""

    x: torch.Tensor
    P: torch.Tensor
    x_prior: torch.Tensor
    Phi: torch.Tensor
    Qc: torch.Tensor
    used: torch.Tensor
    init: torch.Tensor
    initialized: torch.Tensor


def _reference_windows(motion, grid: TimeGrid, visited: torch.Tensor,
                       pose_ref: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Every window's time update along the reference, at once: the window into visited step j
    runs dead reckoning from ``pose_ref[:, j - 1]`` (B, K, 3); per window its end pose
    ``f_W(p_ref)`` (B, K, 3), composite Jacobian ``Phi = I + sum_i E_i`` and noise
    ``Qc = sum_i A_i Q_i A_i^T``, ``A_i = I + sum_{i' > i} E_i'`` (as
    :meth:`~ssavlad_torch.motion.DiffDrive.propagate`, by segmented sums over the grid)."""
    B, T = grid.batch_size, grid.num_steps
    K, dev, dt = visited.numel(), pose_ref.device, pose_ref.dtype
    mask = grid.valid.to(dev)
    u = grid.u.to(device=dev, dtype=dt).masked_fill(~mask[..., None], 0.0)
    pre = _fill_windows(motion, grid, visited, pose_ref)[:, :-1]  # the pose before steps 1 .. T - 1
    t = motion.step_terms(pre.reshape(-1, 3), u[:, 1:].reshape(-1, 2))
    Q = (process_noise(t).reshape(B, T - 1, 3, 3) * mask[:, 1:, None, None].to(dt))
    e = torch.stack(t.F_theta, -1).reshape(B, T - 1, 2)
    end = torch.stack(t.pose, -1).reshape(B, T - 1, 3)
    group = torch.zeros(T, dtype=torch.long, device=dev)
    group[visited[1:]] = 1
    group = torch.cumsum(group, 0)[:-1]  # step i + 1 belongs to the window into visited step group[i] + 1
    total = torch.zeros(B, K, 2, dtype=dt, device=dev).index_add_(1, group + 1, e)
    cum = torch.cumsum(e, 1)
    before = torch.cat([torch.zeros(B, 1, 2, dtype=dt, device=dev), cum], 1)[:, visited[:-1]]
    after = total[:, group + 1] - (cum - before[:, group])  # sum over the window's later steps
    A = torch.eye(3, dtype=dt, device=dev).repeat(B, T - 1, 1, 1)
    A[..., :2, 2] = after
    Qc = torch.zeros(B, K, 3, 3, dtype=dt, device=dev).index_add_(1, group + 1, A @ Q @ A.transpose(-1, -2))
    Phi = torch.eye(3, dtype=dt, device=dev).repeat(B, K, 1, 1)
    Phi[..., :2, 2] = total
    f_end = torch.cat([pose_ref[:, :1], end[:, visited[1:] - 1]], 1)
    return f_end, Phi, batch_first.sym(Qc)


def _predict(x, P, pose_ref_prev, f_end, Phi, Qc):
    """The affine time update ``p <- f_W(p_ref) + Phi (p - p_ref)`` of one window (B, ...)."""
    d = x[:, :POSE_DIM] - pose_ref_prev
    d = torch.cat([d[:, :2], wrap_angle(d[:, 2:])], 1)
    pose = f_end + (Phi @ d[:, :, None])[:, :, 0]
    pose = torch.cat([pose[:, :2], wrap_angle(pose[:, 2:])], 1)
    return batch_first.compose(x, P, pose, Phi, Qc)


def _sight(bs: _Binned, k: int, s: int, x, P, initialized, x_ref, ref_ok, accept):
    """One slot's sightings on the affine model: updates where ``accept`` (B,) allows, first
    sightings placed. Returns ``x, P, initialized, used (B,), init (B,)``."""
    B = x.shape[0]
    lm, z = bs.landmark[:, k, s], bs.z[:, k, s]
    R = bs.R[:, k, s] if bs.stream.per_event_R else bs.R.expand(B, 2, 2)
    present = bs.has[:, k, s, None] & ~torch.isnan(z)
    init, act = slam.first_sightings(initialized, lm, present)
    act = act & accept[:, None]
    model = _AffineRangeBearing(x_ref, lm, ref_ok.gather(1, lm[:, None])[:, 0])
    used = torch.zeros_like(init)
    if bool(act.any()):
        a = None if bool(act.all()) else act.to(x.dtype)
        x_new, P_new, _, _, ok, _, _ = batch_first.update(model, lm, x, P, z, R, a)
        used = act.any(-1) & ok
        x, P = torch.where(used[:, None], x_new, x), torch.where(used[:, None, None], P_new, P)
    if bool(init.any()):
        x_in, P_in = slam.initialize(model, x, P, z, R, lm)
        x, P = torch.where(init[:, None], x_in, x), torch.where(init[:, None, None], P_in, P)
        onehot = torch.nn.functional.one_hot(lm, initialized.shape[1]).bool()
        initialized = initialized | (onehot & init[:, None])
    return x, P, initialized, used, init


def _affine_pass(schedule, bs: _Binned, grid: TimeGrid, motion, x0, P0, L: int, pose_ref, lm_ref, lm_ok,
                 accept) -> _Pass:
    """The Kalman filter on the affine models about the reference: poses (B, K, 3) at the visited
    steps, landmarks (B, L, 2) (``lm_ok`` (B, L): which have one); ``accept`` (B, T, S)."""
    dt, dev = pose_ref.dtype, pose_ref.device
    x, P, _ = state.initial_state(x0, P0, L, None, dt, dev)
    B, n = x.shape
    K = len(schedule)
    visited = torch.as_tensor([st.k for st in schedule], device=dev)
    f_end, Phis, Qcs = _reference_windows(motion, grid, visited, pose_ref)
    xs = torch.zeros(B, K, n, dtype=dt, device=dev)
    Ps = torch.zeros(B, K, n, n, dtype=dt, device=dev)
    xp = torch.zeros_like(xs)
    used = torch.zeros(bs.has.shape, dtype=torch.bool, device=dev)
    inits = torch.zeros_like(used)
    initialized = torch.zeros(B, L, dtype=torch.bool, device=dev)
    lm_flat = lm_ref.reshape(B, 2 * L)
    ok_flat = lm_ok.repeat_interleave(2, 1)
    for j, step in enumerate(schedule):
        if j:
            x, P = _predict(x, P, pose_ref[:, j - 1], f_end[:, j], Phis[:, j], Qcs[:, j])
        xp[:, j] = x
        for _, s in step.updates:
            x_ref = torch.cat([pose_ref[:, j], torch.where(ok_flat, lm_flat, x[:, POSE_DIM:])], 1)
            x, P, initialized, used[:, step.k, s], inits[:, step.k, s] = _sight(
                bs, step.k, s, x, P, initialized, x_ref, lm_ok, accept[:, step.k, s])
        xs[:, j], Ps[:, j] = x, P
    return _Pass(xs, Ps, xp, Phis, Qcs, used, inits, initialized)


def _reference_gate(bs: _Binned, visited: torch.Tensor, xs: torch.Tensor, Ps: torch.Tensor,
                    gate: float | None, chunk: int = 512) -> torch.Tensor:
    """(B, T, S) bool: the sightings whose NIS at the smoothed estimates ``xs`` (B, K, n) with
    covariances ``Ps`` (B, K, n, n) is within the gate (all where ``gate`` is None)."""
    B, K, n = xs.shape
    S = bs.has.shape[2]
    out = torch.zeros(bs.has.shape, dtype=torch.bool, device=xs.device)
    if gate is None:
        return out | bs.has.to(xs.device)
    thr = chi2_quantile(float(gate), 2)
    rb = RangeBearing()
    zero = torch.zeros(1, dtype=torch.long, device=xs.device)
    for a in range(0, K, chunk):  # bounds the (B, chunk, S, 5, 5) gathers
        steps = visited[a:a + chunk]
        c = steps.numel()
        lm = bs.landmark[:, steps].to(xs.device)  # (B, c, S)
        cols = torch.cat([torch.arange(3, device=xs.device).expand(B, c, S, 3),
                          landmark_columns(lm.reshape(-1)).reshape(B, c, S, 2)], -1)  # (B, c, S, 5)
        bi = torch.arange(B, device=xs.device)[:, None, None, None]
        ki = torch.arange(a, a + c, device=xs.device)[None, :, None, None]
        xv = xs[bi, ki, cols].reshape(-1, 5)
        Pv = Ps[bi[..., None], ki[..., None], cols[..., :, None], cols[..., None, :]].reshape(-1, 5, 5)
        z = bs.z[:, steps].to(xs).reshape(-1, 2)
        R = (bs.R[:, steps] if bs.stream.per_event_R else bs.R.expand(B, c, S, 2, 2)).to(xs).reshape(-1, 2, 2)
        lz = zero.expand(xv.shape[0])
        H = rb.jacobian(xv, lz)
        y = torch.nan_to_num(rb.residual(z, rb.h(xv, lz)))
        Sm = batch_first.sym(H @ Pv @ H.transpose(1, 2) + R)
        nis = (y[:, None, :] @ torch.linalg.solve(Sm, y[:, :, None]))[:, 0, 0]
        out[:, steps] = (nis <= thr).reshape(B, c, S) & bs.has[:, steps].to(xs.device)
    return out


def _batch_cost(bs: _Binned, grid: TimeGrid, motion, visited: torch.Tensor, x0: torch.Tensor,
                P0: torch.Tensor, poses: torch.Tensor, lm: torch.Tensor, use: torch.Tensor,
                chunk: int = 512) -> torch.Tensor:
    """(B,) the batch problem's negative log posterior (up to a constant) at poses (B, K, 3) and
    landmarks (B, L, 2): the prior, every window's motion factor with its noise along ``poses``, and
    the sightings ``use`` (B, T, S) (a singular ``Qc``, e.g. a window without motion, counts
    through its pseudo-inverse: the filter keeps its null space exactly)."""
    B, K, _ = poses.shape
    wrap = lambda d: torch.cat([d[..., :2], wrap_angle(d[..., 2:])], -1)  # noqa: E731
    d0 = wrap(poses[:, 0] - x0.to(poses))
    P0 = P0.to(poses).expand(B, 3, 3)
    cost = (d0[:, None, :] @ torch.linalg.solve(P0, d0[:, :, None]))[:, 0, 0]
    f_end, _, Qc = _reference_windows(motion, grid, visited, poses)
    r = wrap(poses[:, 1:] - f_end[:, 1:])
    Qinv = torch.linalg.pinv(Qc[:, 1:], hermitian=True)  # a singular Qc: its null space is a constraint
    cost = cost + (r[..., None, :] @ Qinv @ r[..., None])[..., 0, 0].sum(1)
    rb, S = RangeBearing(), bs.has.shape[2]
    flat = lm.reshape(B, -1)
    for a in range(0, K, chunk):
        steps = visited[a:a + chunk]
        c = steps.numel()
        x = torch.cat([poses[:, a:a + c, None, :].expand(B, c, S, 3),
                       flat[:, None, None, :].expand(B, c, S, flat.shape[1])], -1).reshape(B * c * S, -1)
        z = bs.z[:, steps].to(poses).reshape(-1, 2)
        R = bs.R[:, steps] if bs.stream.per_event_R else bs.R.expand(B, c, S, 2, 2)
        R = R.to(poses).reshape(-1, 2, 2)
        y = torch.nan_to_num(rb.residual(z, rb.h(x, bs.landmark[:, steps].reshape(-1))))
        e = (y[:, None, :] @ torch.linalg.solve(R, y[:, :, None]))[:, 0, 0].reshape(B, c, S)
        cost = cost + torch.where(use[:, steps], e, 0.0).sum((1, 2))
    return 0.5 * cost


def _fill_windows(motion, grid: TimeGrid, visited: torch.Tensor, poses: torch.Tensor) -> torch.Tensor:
    """(B, T, 3) poses at every grid step: ``poses`` (B, K, 3) at the visited steps, dead reckoning
    from the last visited step's pose in between (segmented cumulative sums, no loop)."""
    T = grid.num_steps
    dev, dt = poses.device, poses.dtype
    u = grid.u.to(device=dev, dtype=dt).masked_fill(~grid.valid.to(dev)[..., None], 0.0)
    last = torch.zeros(T, dtype=torch.long, device=dev)
    last[visited] = torch.arange(visited.numel(), device=dev)
    last = last.cummax(0).values  # (T,) index of the last visited step at or before each step
    d, dth = motion.chords(u)  # the dead reckoning of DiffDrive.pose_trajectory, restarted per window
    cum = torch.cumsum(dth, 1)
    start = poses[:, last]  # (B, T, 3)
    base = cum[:, visited][:, last]
    th = start[..., 2] + cum - base  # heading after each step, restarted at each visited step
    step_xy = torch.stack([d * torch.cos(th - 0.5 * dth), d * torch.sin(th - 0.5 * dth)], -1)
    fresh = torch.zeros(T, dtype=torch.bool, device=dev)
    fresh[visited] = True
    step_xy = step_xy.masked_fill(fresh[None, :, None], 0.0)  # a visited step's pose is given
    cxy = torch.cumsum(step_xy, 1)
    xy = start[..., :2] + cxy - cxy[:, visited][:, last]
    return torch.cat([xy, wrap_angle(th)[..., None]], -1)


def ieks_slam(grid: TimeGrid, motion, x0: torch.Tensor, P0: torch.Tensor, stream: Stream, num_landmarks: int,
              start: FilterResult, *, tolerance: float = 1e-3, max_iterations: int = 10,
              step: str = "gauss_newton", max_halvings: int = 8) -> IEKSResult:
    """The IEKS over an EKF-SLAM run (see the module docstring).

    Args:
        grid, motion, x0 (B, 3), P0 (3, 3) or (B, 3, 3), stream (a range-bearing stream in SLAM
            mode), num_landmarks: those of the run ``start``.
        start: iteration 0, the filter's run (:func:`~ssavlad_torch.fusion.run_filter`; e.g. the
            FEJ EKF-SLAM): its poses and final map are the first reference, its gate decisions
            those of the first pass.
        tolerance: a Gauss-Newton step (the smoother's estimate against the reference) with no
            visited pose component (m, rad) and no landmark coordinate (m) moving more than this
            is the last. ``gauss_newton``: the iterations stop when every trajectory's is;
            ``line_search``: each trajectory stops on its own (it keeps its estimate while the
            others go on), also when its cost falls at no step length.
        max_iterations: the most passes.
        step: ``gauss_newton`` (the next reference is the smoother's estimate) or ``line_search``
            (backtracking along it, :func:`~.ieks_step.line_search`, ``max_halvings`` halvings at most).

    Returns:
        :class:`IEKSResult`.
    """
    _check(stream, tolerance, max_iterations, step, max_halvings)
    t0 = time.perf_counter()
    dev, dt = start.x.device, start.x.dtype
    B, T, L = grid.batch_size, grid.num_steps, int(num_landmarks)
    bs = _bin(grid, stream, None, torch.Generator()).to(dev, dt)
    schedule = _schedule([bs.n_slots], B, T, record_cov=False)
    visited = torch.as_tensor(np.array([st.k for st in schedule]), device=dev)
    valid_vis = grid.valid.to(dev)[:, visited]
    pose_ref = start.x[:, visited].to(dt)
    lm_ok = start.landmark_initialized.to(dev)
    lm_ref = torch.nan_to_num(start.landmarks.to(dt))
    accept = start.accepted[stream.name].to(dev)
    done = torch.zeros(B, dtype=torch.bool, device=dev)  # line_search: the trajectories that stopped
    steps: list[float] = []
    costs: list[list[float]] = []
    alphas: list[list[float]] = []
    robot_steps: list[list[float]] = []
    for it in range(1, int(max_iterations) + 1):
        run = _affine_pass(schedule, bs, grid, motion, x0, P0, L, pose_ref, lm_ref, lm_ok, accept)
        xs, Ps = rts_smooth(run.x, run.P, run.x_prior, None, run.Phi, valid_vis, angle_dims=(2,), Q=run.Qc)
        pose_gn = xs[..., :POSE_DIM]
        lm_gn = xs[:, -1, POSE_DIM:].reshape(B, L, 2)
        gn_step = step_sizes(pose_ref, pose_gn, lm_ref, lm_gn, valid_vis, run.initialized)
        use = run.used | run.init
        cost_at = lambda p, m: _batch_cost(bs, grid, motion, visited, x0, P0, p, m, use)  # noqa: B023, E731
        if step == "line_search":
            pose_new, lm_new, alpha, cost = line_search(cost_at, pose_ref, lm_ref, lm_ok, pose_gn, lm_gn,
                                                         done, max_halvings)
            xs = torch.cat([pose_new, xs[..., POSE_DIM:] + (lm_new - lm_gn).reshape(B, 1, 2 * L)], -1)
            robot_steps.append(torch.where(done, 0.0, gn_step).tolist())
            steps.append(max(robot_steps[-1]))
            alphas.append(alpha.tolist())
            done = done | (gn_step <= tolerance) | (alpha == 0)
            # a stopped robot keeps its gate decisions: its later passes, about its estimate, use the same
            gate = _reference_gate(bs, visited, xs, Ps, stream.gate)  # at the accepted point
            accept = torch.where(done[:, None, None], accept, gate)
        else:
            pose_new, lm_new, cost = pose_gn, lm_gn, cost_at(pose_gn, lm_gn)
            accept = _reference_gate(bs, visited, xs, Ps, stream.gate)
            robot_steps.append(gn_step.tolist())
            steps.append(float(gn_step.max()))
            done = done | bool(steps[-1] <= tolerance)
        costs.append(cost.tolist())
        pose_ref, lm_ref, lm_ok = pose_new, lm_new, run.initialized
        logger.info("IEKS iteration %d: largest step %.3g (%.1f s)", it, steps[-1], time.perf_counter() - t0)
        if bool(done.all()):
            break
    x_end = torch.cat([run.x[:, -1, :POSE_DIM], lm_ref.reshape(B, 2 * L)], 1) if step == "line_search" \
        else run.x[:, -1]
    return IEKSResult(x=_fill_windows(motion, grid, visited, pose_ref), visited=visited, poses=pose_ref,
                      **_map_and_counts(run, x_end, bs, stream.name), iterations=it,
                      converged=bool(done.all()), steps=steps, costs=costs, alphas=alphas,
                      robot_steps=robot_steps, robot_converged=done.tolist(),
                      seconds=time.perf_counter() - t0,
                      reacquisitions=torch.zeros(B, dtype=torch.long, device=dev))


def _check(stream: Stream, tolerance: float, max_iterations: int, step: str, max_halvings: int) -> None:
    """:func:`ieks_slam`'s arguments checked (a ValueError naming the culprit)."""
    if not stream.model.in_state or not isinstance(stream.model, RangeBearing):
        raise ValueError(f"stream {stream.name!r}: expected a range-bearing stream in SLAM mode")
    if int(max_iterations) < 1 or not tolerance > 0:
        raise ValueError(f"max_iterations >= 1 and tolerance > 0 expected, got {max_iterations}, {tolerance}")
    if step not in ("gauss_newton", "line_search") or int(max_halvings) < 0:
        raise ValueError(f"step 'gauss_newton' or 'line_search' and max_halvings >= 0 expected, got "
                         f"{step!r}, {max_halvings}")


def _map_and_counts(run: _Pass, x_end: torch.Tensor, bs: _Binned, name: str) -> dict:
    """The last pass's map (the landmarks of ``x_end`` (B, n), its covariances), used sightings and
    counts, as :class:`IEKSResult` fields."""
    lms, lcov = slam.landmark_estimates(x_end, run.P[:, -1], run.initialized)
    present = bs.has & ~torch.isnan(bs.z).all(-1) & ~run.init
    counts = {name: {"accepted": run.used.sum((1, 2)), "rejected": (present & ~run.used).sum((1, 2)),
                     "initialized": run.init.sum((1, 2))}}
    return {"landmarks": lms, "landmark_cov": lcov, "landmark_initialized": run.initialized, "used": run.used,
            "counts": counts}
