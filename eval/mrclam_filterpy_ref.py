"""A plain per-robot FilterPy EKF on MRCLAM (issue 13's reference), scored like ``ssavlad mrclam``.

    python -m eval.mrclam_filterpy_ref ../shared/data/mrclam/Dataset6

One :class:`filterpy.kalman.ExtendedKalmanFilter` per robot, a loop over events (a reference, not a
hot path). It predicts at every odometry message with that message's own ``dt`` and the command
held since the previous one (``v[i], omega[i]`` hold from ``t[i]`` to ``t[i+1]``, at most the
grid's ``max_hold``), with Thrun's *velocity motion model* (Probabilistic Robotics, Table 7.4): the
exact arc, and control-space noise ``M = diag(a1 v^2 + a2 w^2, a3 v^2 + a4 w^2)`` mapped by the
Jacobian ``V = d f / d(v, w)``, ``Q = V M V^T``. It updates at every landmark sighting, in time
order, with range-bearing noise ``R = diag(sigma_range^2, sigma_bearing^2)`` and a NIS gate
(a sighting with ``y^T S^-1 y`` above it is skipped). Each robot starts from Vicon at the library's
grid start with the library's initial covariance.

Scoring reuses the library's loader, grid, ground truth and metric
(:func:`~ssavlad_torch.evaluation.mrclam.prepare_mrclam`, ``position_errors``, ``error_stats``):
the estimate at each grid step is the filter's state after the last event at or before it,
carried forward (mean only) to the grid time with the command in force. So the RMSE is over the
same evaluation steps as ``ekf_range_bearing``.

Defaults are the issue's: alphas ``10 x (0.2, 0.005, 0.5, 0.2)``, 1.2 m / 0.01 rad, gate 13.8.
"""

from __future__ import annotations

import argparse
import math

import numpy as np
import torch
from filterpy.kalman import ExtendedKalmanFilter

from ssavlad_torch.datasets.mrclam import load_mrclam
from ssavlad_torch.evaluation.metrics import error_stats, position_errors
from ssavlad_torch.evaluation.mrclam import MrclamConfig, prepare_mrclam
from ssavlad_torch.evaluation.mrclam_tune import subset_dataset

STRAIGHT = 1e-4  # rad/s: below it the straight-line limit of the arc (the arc's 1/w^2 terms cancel)


def velocity_step(x: np.ndarray, v: float, w: float, dt: float):
    """Velocity motion model: next pose (3,), ``F = df/dx`` (3, 3) and ``V = df/d(v, w)`` (3, 2)."""
    th = x[2]
    th1 = th + w * dt
    s0, c0, s1, c1 = math.sin(th), math.cos(th), math.sin(th1), math.cos(th1)
    F = np.eye(3)
    if abs(w) > STRAIGHT:
        r = v / w
        nxt = np.array([x[0] - r * s0 + r * s1, x[1] + r * c0 - r * c1, th1])
        F[0, 2], F[1, 2] = -r * c0 + r * c1, -r * s0 + r * s1
        V = np.array([[(s1 - s0) / w, v * (s0 - s1) / w**2 + r * c1 * dt],
                      [(c0 - c1) / w, -v * (c0 - c1) / w**2 + r * s1 * dt],
                      [0.0, dt]])
    else:
        nxt = np.array([x[0] + v * dt * c0, x[1] + v * dt * s0, th1])
        F[0, 2], F[1, 2] = -v * dt * s0, v * dt * c0
        V = np.array([[dt * c0, -0.5 * v * dt * dt * s0], [dt * s0, 0.5 * v * dt * dt * c0], [0.0, dt]])
    nxt[2] = math.atan2(math.sin(nxt[2]), math.cos(nxt[2]))
    return nxt, F, V


def _hx(x: np.ndarray, lm: np.ndarray) -> np.ndarray:
    """Range and bearing of landmark ``lm`` from pose ``x`` (3, 1), as FilterPy's column (2, 1)."""
    x = x.ravel()
    dx, dy = lm[0] - x[0], lm[1] - x[1]
    return np.array([[math.hypot(dx, dy)], [math.atan2(dy, dx) - x[2]]])


def _H(x: np.ndarray, lm: np.ndarray) -> np.ndarray:
    x = x.ravel()
    dx, dy = lm[0] - x[0], lm[1] - x[1]
    q = dx * dx + dy * dy
    r = math.sqrt(q)
    return np.array([[-dx / r, -dy / r, 0.0], [dy / q, -dx / q, -1.0]])


def _residual(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    y = a - b
    y[1, 0] = math.atan2(math.sin(y[1, 0]), math.cos(y[1, 0]))
    return y


class VelocityEKF(ExtendedKalmanFilter):
    """FilterPy's EKF with the velocity model's mean as its ``predict_x``; ``F`` and ``Q`` are set
    per step before ``predict`` (which then does ``P = F P F^T + Q``)."""

    def predict_x(self, u=0):
        self.x = self._next.reshape(3, 1)


def run_robot(od, s, lm_xy: np.ndarray, x0: np.ndarray, P0: np.ndarray, t0: float, grid_t: np.ndarray,
              alpha, sigma_range: float, sigma_bearing: float, gate: float, max_hold: float,
              stamp: str = "start", substep: float | None = None):
    """One robot: the filter's positions at ``grid_t`` (K, 2) and counts (updates, gated).
    ``stamp="end"``: the command of message i drives the interval *before* it, ``(t[i-1], t[i]]``.
    ``substep``: split a predict longer than it into equal steps of at most ``substep`` s (a
    diagnosis: the velocity model's per-step noise grows with dt^2, so one long step across an
    odometry gap is far noisier than the same time in short steps)."""
    lead = 1 if stamp == "end" else 0
    a1, a2, a3, a4 = alpha
    ekf = VelocityEKF(dim_x=3, dim_z=2)
    ekf.x, ekf.P = x0.reshape(3, 1).copy(), P0.copy()
    R = np.diag([sigma_range**2, sigma_bearing**2])
    j0 = int(np.searchsorted(od.t, t0, side="right") - 1)
    knots = np.concatenate([[t0], od.t[max(j0, 0) + 1:]])  # predict at every message after the start
    cmd = np.arange(max(j0, 0), max(j0, 0) + len(knots))  # the command in force from each knot
    cmd = np.minimum(cmd, len(od.t) - 1)
    st = s.t if s is not None else np.zeros(0)
    # Events in time order; a message before a sighting at the same time.
    kind = np.concatenate([np.zeros(len(knots) - 1, int), np.ones(len(st), int)])
    et = np.concatenate([knots[1:], st])
    idx = np.concatenate([np.arange(1, len(knots)), np.arange(len(st))])
    order = np.lexsort((kind, et))
    keep = et[order] >= t0
    order = order[keep]
    snap = np.empty((len(order) + 1, 3))
    snap_knot = np.empty(len(order) + 1, int)  # index of the knot the snapshot's state is at
    snap[0], snap_knot[0] = ekf.x[:, 0], 0
    k_now, n_upd, n_gated = 0, 0, 0
    for e, o in enumerate(order):
        if kind[o] == 0:
            k = idx[o]
            dt = min(knots[k] - knots[k - 1], max_hold)
            c = min(cmd[k - 1] + lead, len(od.t) - 1)
            v, w = od.v[c], od.omega[c]
            n_sub = 1 if substep is None else max(1, math.ceil(dt / substep - 1e-9))
            for _ in range(n_sub):
                nxt, F, V = velocity_step(ekf.x[:, 0], v, w, dt / n_sub)
                ekf._next, ekf.F = nxt, F
                ekf.Q = V @ np.diag([a1 * v * v + a2 * w * w, a3 * v * v + a4 * w * w]) @ V.T
                ekf.predict()
            k_now = k
        else:
            i = idx[o]
            lm = lm_xy[s.landmark[i]]
            z = np.array([[s.range[i]], [s.bearing[i]]])
            H = _H(ekf.x, lm)
            y = _residual(z, _hx(ekf.x, lm))
            S = H @ ekf.P @ H.T + R
            if float((y.T @ np.linalg.solve(S, y))[0, 0]) > gate:
                n_gated += 1
            else:
                ekf.update(z, _H, _hx, R=R, args=(lm,), hx_args=(lm,), residual=_residual)
                ekf.x[2, 0] = math.atan2(math.sin(ekf.x[2, 0]), math.cos(ekf.x[2, 0]))
                n_upd += 1
        snap[e + 1], snap_knot[e + 1] = ekf.x[:, 0], k_now
    # The state at each grid time: the last snapshot at or before it, carried to the grid time.
    ev_t = np.concatenate([[t0], et[order]])
    last = np.searchsorted(ev_t, grid_t, side="right") - 1
    out = np.empty((len(grid_t), 2))
    for q, (g, e) in enumerate(zip(grid_t, last)):
        k = snap_knot[e]
        c = min(cmd[k] + lead, len(od.t) - 1)
        nxt, _, _ = velocity_step(snap[e], od.v[c], od.omega[c], min(g - knots[k], max_hold))
        out[q] = nxt[:2]
    return out, n_upd, n_gated


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dataset_dir")
    p.add_argument("--alpha", default="2,0.05,5,2",
                   help="a1,a2,a3,a4 of M = diag(a1 v^2 + a2 w^2, a3 v^2 + a4 w^2) (default: the issue's "
                        "10 x (0.2,0.005,0.5,0.2))")
    p.add_argument("--sigma-range", type=float, default=1.2, help="m (default 1.2)")
    p.add_argument("--sigma-bearing", type=float, default=0.01, help="rad (default 0.01)")
    p.add_argument("--gate", type=float, default=13.8, help="NIS gate (default 13.8)")
    p.add_argument("--stamp", choices=("start", "end"), default="start",
                   help="an odometry message's command drives the interval after it (start, the "
                        "library's reading) or before it (end) (default: start)")
    p.add_argument("--substep", type=float, default=None,
                   help="split predicts longer than this many seconds into equal steps (a diagnosis; "
                        "default: one predict per message)")
    p.add_argument("--odometry-shift", type=float, default=0.0,
                   help="add this many seconds to every odometry time (a diagnosis; default 0)")
    p.add_argument("--robots", default=None, help="comma-separated robot names (default: all)")
    p.add_argument("--time-fraction", default="0,1", help="A,B: the part of each run in time (default 0,1)")
    a = p.parse_args()
    alpha = tuple(float(v) for v in a.alpha.split(","))
    frac = tuple(float(v) for v in a.time_fraction.split(","))
    ds = subset_dataset(load_mrclam(a.dataset_dir), a.robots.split(",") if a.robots else None, frac)
    for r in ds.robots:
        if r.odometry is not None:
            r.odometry.t = r.odometry.t + a.odometry_shift
    cfg = MrclamConfig()
    setup = prepare_mrclam(ds, cfg)
    robots = [r for r in ds.robots if r.odometry is not None and r.ground_truth is not None]
    lm_xy = np.asarray(ds.landmarks.xy, dtype=np.float64)
    P0 = setup.P0.numpy()
    est = torch.full_like(setup.truth[..., :2], float("nan"))
    for b, r in enumerate(robots):
        n = int(setup.grid.valid[b].sum())
        g = setup.grid.t[b, :n].numpy()
        xy, n_upd, n_gated = run_robot(r.odometry, r.sightings, lm_xy, setup.x0[b].numpy(), P0,
                                       float(g[0]), g,
                                       alpha, a.sigma_range, a.sigma_bearing, a.gate, cfg.grid.max_hold,
                                       a.stamp, a.substep)
        est[b, :n] = torch.from_numpy(xy)
        err, ok = position_errors(est[b], setup.truth[b, :, :2], setup.truth_valid[b])
        print(f"{r.name}: rmse {float(error_stats(err, ok, dim=None, ddof=1)['rmse']):.4f} m  "
              f"updates {n_upd}, gated {n_gated}")
    err, ok = position_errors(est, setup.truth[..., :2], setup.truth_valid)
    st = error_stats(err, ok, dim=None, ddof=1)
    print(f"{ds.name}: FilterPy velocity-model EKF, alpha {alpha}, sigma {a.sigma_range} m / "
          f"{a.sigma_bearing} rad, gate {a.gate}: rmse {float(st['rmse']):.4f} m, "
          f"mean {float(st['mean']):.4f} m, "
          f"n {int(st['n'])}")


if __name__ == "__main__":
    main()
