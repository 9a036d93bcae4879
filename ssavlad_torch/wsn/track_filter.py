"""Filtering radio fixes over time without odometry: a Kalman filter (the EKF with a linear model)
batched over B filters (e.g. candidate process noises, or runs padded to one length), with one of
three motion models:

- ``"cv"``, constant velocity, state (x, y, vx, vy): continuous white acceleration of spectral
  density ``q`` (m^2/s^3), ``Q = q [[dt^3/3 I, dt^2/2 I], [dt^2/2 I, dt I]]``;
- ``"rw"``, random walk, state (x, y): white velocity ``q`` (m^2/s), ``Q = q dt I``;
- ``"heading"``, state (x, y, s): the robot moves along its measured heading ``h_k`` (the unit
  vector ``u_k = (cos h_k, sin h_k)``) at the signed speed s (negative: backwards), ``x_{k+1} =
  x_k + dt s_k u_k``; white acceleration ``q`` along ``u``: ``Q = q [[dt^3/3 u u^T, dt^2/2 u],
  [dt^2/2 u^T, dt]]``, plus ``q_pos dt I`` on the position for motion off the heading (slip).

Every model adds ``q_pos dt I`` to the position block. A fix updates with ``H = [I 0]`` and its
``R``; the first fix (and the first after ``reset``) initialises the position with covariance ``R``
and the velocity (speed) with ``v0^2``.
"""

from __future__ import annotations

import torch

__all__ = ["kalman_track", "MODELS"]

MODELS = ("cv", "rw", "heading")


def _transition(model: str, dt: float, u: torch.Tensor | None, dtype,
                dev) -> tuple[torch.Tensor, torch.Tensor]:
    """(F (n, n), Q per unit q (n, n)) of one step."""
    I2 = torch.eye(2, dtype=dtype, device=dev)
    if model == "rw":
        return I2.clone(), dt * I2
    if model == "cv":
        F = torch.eye(4, dtype=dtype, device=dev)
        F[0, 2] = F[1, 3] = dt
        Qb = torch.zeros(4, 4, dtype=dtype, device=dev)
        Qb[:2, :2], Qb[2:, 2:] = dt**3 / 3 * I2, dt * I2
        Qb[:2, 2:] = Qb[2:, :2] = dt**2 / 2 * I2
        return F, Qb
    assert u is not None
    F = torch.eye(3, dtype=dtype, device=dev)
    F[:2, 2] = dt * u
    Qb = torch.zeros(3, 3, dtype=dtype, device=dev)
    Qb[:2, :2] = dt**3 / 3 * torch.outer(u, u)
    Qb[:2, 2] = Qb[2, :2] = dt**2 / 2 * u
    Qb[2, 2] = dt
    return F, Qb


def kalman_track(
    t: torch.Tensor, z: torch.Tensor, R: torch.Tensor, valid: torch.Tensor, q: torch.Tensor, *,
    model: str = "cv", v0: float = 0.5, reset: torch.Tensor | None = None,
    heading: torch.Tensor | None = None, q_pos: float | torch.Tensor = 0.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Filter fixes.

    Args:
        t: (T,) fix times (s), non-decreasing.
        z: (B, T, 2) fixes; R: (B, T, 2, 2) their covariances; valid: (B, T) bool.
        q: (B,) process noise density per filter.
        model: one of :data:`MODELS`. v0: initial velocity (speed) std (m/s).
        reset: (T,) bool: restart the filter at these steps (a gap in the recording).
        heading: (T,) the robot's heading (rad) at each step; required by ``model="heading"``.
        q_pos: position random-walk density (m^2/s) added to every model: a float or (B,).

    Returns:
        ``(xy (B, T, 2), started (B, T))``: the filtered position after each step's update (NaN
        before the first fix).
    """
    if model not in MODELS:
        raise ValueError(f"model: expected one of {MODELS}, got {model!r}")
    if model == "heading" and (heading is None or heading.shape != t.shape):
        raise ValueError("model='heading' needs heading (T,) at the fix times")
    B, T = z.shape[:2]
    n = {"cv": 4, "rw": 2, "heading": 3}[model]
    dt_all = torch.diff(t, prepend=t[:1])
    reset = torch.zeros(T, dtype=torch.bool, device=t.device) if reset is None else reset
    dtype, dev = z.dtype, z.device
    if heading is not None:
        hd = heading.to(dtype=dtype, device=dev)
        U = torch.stack([torch.cos(hd), torch.sin(hd)], -1)
    x = torch.zeros(B, n, dtype=dtype, device=dev)
    P = torch.eye(n, dtype=dtype, device=dev).repeat(B, 1, 1)
    started = torch.zeros(B, dtype=torch.bool, device=dev)
    H = torch.zeros(2, n, dtype=dtype, device=dev)
    H[0, 0] = H[1, 1] = 1.0
    I2 = torch.eye(2, dtype=dtype, device=dev)
    Qpos = torch.zeros(n, n, dtype=dtype, device=dev)
    Qpos[:2, :2] = I2
    Qpos = torch.as_tensor(q_pos, dtype=dtype, device=dev).reshape(-1)[:, None, None] * Qpos  # (B or 1, n, n)
    out = torch.full((B, T, 2), float("nan"), dtype=dtype, device=dev)
    on = torch.zeros(B, T, dtype=torch.bool, device=dev)
    for k in range(T):  # the filter's time recursion; all B filters at once
        dt = float(dt_all[k])
        if bool(reset[k]):
            started = torch.zeros_like(started)
        # the heading model moves along the heading held over the step (the previous one)
        F, Qb = _transition(model, dt, U[max(k - 1, 0)] if model == "heading" else None, dtype, dev)
        x = x @ F.T
        P = F @ P @ F.T + q[:, None, None] * Qb + dt * Qpos
        zk, Rk, vk = z[:, k], R[:, k], valid[:, k]
        init = vk & ~started
        upd = vk & started
        # update (Joseph form is unnecessary for a linear model with the optimal gain)
        S = H @ P @ H.T + Rk
        K = P @ H.T @ torch.linalg.inv(torch.where(upd[:, None, None], S, I2.expand_as(S)))
        y = torch.nan_to_num(zk - x[:, :2])
        x_u = x + (K @ y[..., None])[..., 0]
        P_u = P - K @ H @ P
        x = torch.where(upd[:, None], x_u, x)
        P = torch.where(upd[:, None, None], P_u, P)
        x0 = torch.zeros_like(x)
        x0[:, :2] = torch.nan_to_num(zk)
        P0 = torch.zeros_like(P)
        P0[:, :2, :2] = Rk
        if n > 2:
            P0[:, 2:, 2:] = v0**2 * torch.eye(n - 2, dtype=dtype, device=dev)
        x = torch.where(init[:, None], x0, x)
        P = torch.where(init[:, None, None], P0, P)
        started = started | vk
        out[:, k] = torch.where(started[:, None], x[:, :2], out[:, k])
        on[:, k] = started
    return out, on
