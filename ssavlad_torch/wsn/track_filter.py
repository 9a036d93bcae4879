"""Filtering radio fixes over time without odometry: a Kalman filter (the EKF with a linear model)
with a constant-velocity (``model="cv"``, state x, y, vx, vy) or random-walk (``"rw"``, state x, y)
motion model, batched over B filters (e.g. candidate process noises, or runs padded to one length).

Continuous white-acceleration noise of spectral density ``q`` (m^2/s^3) for ``cv``:
``Q = q [[dt^3/3 I, dt^2/2 I], [dt^2/2 I, dt I]]``; white velocity ``q`` (m^2/s) for ``rw``:
``Q = q dt I``. A fix updates with ``H = [I 0]`` and its ``R``; the first fix (and the first after
``reset``) initialises the position with covariance ``R`` and the velocity with ``v0^2 I``.
"""

from __future__ import annotations

import torch

__all__ = ["kalman_track"]


def kalman_track(
    t: torch.Tensor, z: torch.Tensor, R: torch.Tensor, valid: torch.Tensor, q: torch.Tensor, *,
    model: str = "cv", v0: float = 0.5, reset: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Filter fixes.

    Args:
        t: (T,) fix times (s), non-decreasing.
        z: (B, T, 2) fixes; R: (B, T, 2, 2) their covariances; valid: (B, T) bool.
        q: (B,) process noise density per filter.
        model: ``"cv"`` or ``"rw"``. v0: initial velocity std (m/s).
        reset: (T,) bool: restart the filter at these steps (a gap in the recording).

    Returns:
        ``(xy (B, T, 2), started (B, T))``: the filtered position after each step's update (NaN
        before the first fix).
    """
    B, T = z.shape[:2]
    n = 4 if model == "cv" else 2
    dt_all = torch.diff(t, prepend=t[:1])
    reset = torch.zeros(T, dtype=torch.bool, device=t.device) if reset is None else reset
    dtype, dev = z.dtype, z.device
    x = torch.zeros(B, n, dtype=dtype, device=dev)
    P = torch.eye(n, dtype=dtype, device=dev).repeat(B, 1, 1)
    started = torch.zeros(B, dtype=torch.bool, device=dev)
    H = torch.zeros(2, n, dtype=dtype, device=dev)
    H[0, 0] = H[1, 1] = 1.0
    I2 = torch.eye(2, dtype=dtype, device=dev)
    out = torch.full((B, T, 2), float("nan"), dtype=dtype, device=dev)
    on = torch.zeros(B, T, dtype=torch.bool, device=dev)
    for k in range(T):  # the filter's time recursion; all B filters at once
        dt = float(dt_all[k])
        if bool(reset[k]):
            started = torch.zeros_like(started)
        F = torch.eye(n, dtype=dtype, device=dev)
        if model == "cv":
            F[0, 2] = F[1, 3] = dt
            Qb = torch.zeros(n, n, dtype=dtype, device=dev)
            Qb[:2, :2], Qb[2:, 2:] = dt**3 / 3 * I2, dt * I2
            Qb[:2, 2:] = Qb[2:, :2] = dt**2 / 2 * I2
        else:
            Qb = dt * torch.eye(n, dtype=dtype, device=dev)
        x = x @ F.T
        P = F @ P @ F.T + q[:, None, None] * Qb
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
        if n == 4:
            P0[:, 2:, 2:] = v0**2 * I2
        x = torch.where(init[:, None], x0, x)
        P = torch.where(init[:, None, None], P0, P)
        started = started | vk
        out[:, k] = torch.where(started[:, None], x[:, :2], out[:, k])
        on[:, k] = started
    return out, on
