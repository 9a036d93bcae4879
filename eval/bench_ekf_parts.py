"""Parts of ``eval/bench_ekf.py``: the FilterPy baseline, the inputs, the float32 accuracy run and
the kernel-variant comparison (static vs dynamic shapes vs padded buckets, fused vs separate)."""

from __future__ import annotations

import math
import os
import time

import numpy as np
import torch

from ssavlad_torch.ekf import BatchedEKF, batch_last
from ssavlad_torch.geometry import wrap_angle
from ssavlad_torch.motion import DiffDrive
from ssavlad_torch.observation import PositionFix

WHEEL_BASE = 0.26
K = dict(k_x=1e-3, k_y=1e-3, k_s_theta=1e-3, k_theta_theta=1e-3)
R_POS = 0.04 * np.eye(2)
N_INPUTS = 8  # a few input sets, cycled (all distinct per trajectory)


def filterpy_steps_per_s(steps: int, seed: int = 0) -> float:
    """The FilterPy baseline: one trajectory, ``steps`` predict+update pairs."""
    from filterpy.kalman import ExtendedKalmanFilter

    rng = np.random.default_rng(seed)
    u = np.stack([0.01 + 0.002 * rng.standard_normal(steps), 0.012 + 0.002 * rng.standard_normal(steps)], 1)
    z = 0.2 * rng.standard_normal((steps, 2, 1))
    H = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])

    class DiffDriveEKF(ExtendedKalmanFilter):
        def predict_x(self, u=0):
            self.x = self._next

    ekf = DiffDriveEKF(dim_x=3, dim_z=2)
    ekf.x = np.zeros((3, 1))
    ekf.P = 0.01 * np.eye(3)
    hj, hx = (lambda x: H), (lambda x: x[:2])
    t0 = time.perf_counter()
    for k in range(steps):
        sl, sr = u[k]
        s, dth, th = 0.5 * (sl + sr), (sr - sl) / WHEEL_BASE, ekf.x[2, 0]
        phi = th + 0.5 * dth
        d = s * (math.sin(0.5 * dth) / (0.5 * dth) if dth != 0 else 1.0)
        ekf._next = np.array([[ekf.x[0, 0] + d * math.cos(phi)], [ekf.x[1, 0] + d * math.sin(phi)],
                              [math.atan2(math.sin(th + dth), math.cos(th + dth))]])
        ekf.F = np.array([[1.0, 0.0, -d * math.sin(phi)], [0.0, 1.0, d * math.cos(phi)], [0.0, 0.0, 1.0]])
        ekf.Q = np.diag([K["k_x"] * abs(s * math.cos(th)), K["k_y"] * abs(s * math.sin(th)),
                         K["k_s_theta"] * abs(s) + K["k_theta_theta"] * abs(dth)])
        ekf.predict()
        ekf.update(z[k], hj, hx, R=R_POS)
    return steps / (time.perf_counter() - t0)


def make_inputs(B: int, device: torch.device, dtype: torch.dtype) -> tuple[list, list]:
    """``N_INPUTS`` sets of wheel travels u (B, 2) and fixes z (B, 2), drawn in float64 (the same
    numbers for either dtype), stored in ``dtype``."""
    gen = torch.Generator(device="cpu").manual_seed(0)
    f64 = torch.float64
    u = [torch.stack([0.01 + 0.002 * torch.randn(B, generator=gen, dtype=f64),
                      0.012 + 0.002 * torch.randn(B, generator=gen, dtype=f64)], 1).to(device, dtype)
         for _ in range(N_INPUTS)]
    z = [(0.2 * torch.randn(B, 2, generator=gen, dtype=f64)).to(device, dtype) for _ in range(N_INPUTS)]
    return u, z


def float32_accuracy(B: int, steps: int, device: torch.device, compile: bool) -> dict:
    """A float32 and a float64 filter on the same simulated run: a robot driving with noisy odometry,
    a position fix (sigma 0.2 m) at every step. The float64 filter runs eagerly (the reference),
    the float32 one with ``compile``. Returns the largest float32 - float64 differences over all
    steps and trajectories, and the float64 filter's own RMS position error (for scale)."""
    gen = torch.Generator(device="cpu").manual_seed(1)
    f64 = torch.float64
    motion, pos = DiffDrive(WHEEL_BASE, **K), PositionFix()
    truth = torch.zeros(B, 3, dtype=f64)
    filters = {dt: BatchedEKF(torch.zeros(B, 3), 0.01 * torch.eye(3), device=device, dtype=dt, validate=False,
                              compile=compile and dt == torch.float32, layout="batch_last")
               for dt in (f64, torch.float32)}
    R = torch.as_tensor(R_POS, dtype=f64)
    err = {"pos": 0.0, "heading": 0.0, "P": 0.0}
    sq = 0.0
    for _ in range(steps):
        u_true = torch.stack([0.01 + 0.002 * torch.randn(B, generator=gen, dtype=f64),
                              0.012 + 0.002 * torch.randn(B, generator=gen, dtype=f64)], 1)
        truth = motion.f(truth, u_true)
        u = u_true + 1e-3 * torch.randn(B, 2, generator=gen, dtype=f64)
        z = truth[:, :2] + 0.2 * torch.randn(B, 2, generator=gen, dtype=f64)
        for dt, ekf in filters.items():
            ekf.predict_update(motion, u.to(device, dt), z.to(device, dt), pos, R.to(device, dt))
        x64, x32 = filters[f64].x.cpu(), filters[torch.float32].x.cpu().to(f64)
        P64, P32 = filters[f64].P.cpu(), filters[torch.float32].P.cpu().to(f64)
        err["pos"] = max(err["pos"], float((x32[:, :2] - x64[:, :2]).abs().max()))
        err["heading"] = max(err["heading"], float(wrap_angle(x32[:, 2] - x64[:, 2]).abs().max()))
        rel = torch.linalg.matrix_norm(P32 - P64) / torch.linalg.matrix_norm(P64)
        err["P"] = max(err["P"], float(rel.max()))
        sq += float(((x64[:, :2] - truth[:, :2]) ** 2).sum(-1).mean())
    return {"B": B, "steps": steps, "compile": compile, "max_pos_err_m": err["pos"],
            "max_heading_err_rad": err["heading"], "max_rel_P_err": err["P"],
            "float64_rms_pos_err_m": math.sqrt(sq / steps)}


# -- kernel variants: distinct top-level functions, so that each has its own torch.compile cache -----
def _pair(motion, model, x, P, u, z, R, nc):
    return batch_last.fused_update(model, None, *batch_last.predict(motion, x, P, u, None, None), z, R, None,
                                   None, nc, False)


def _fused_static(motion, model, x, P, u, z, R, nc):
    return batch_last.predict_fused_update(motion, u, None, model, None, x, P, z, R, None, None, nc, False)


def _fused_marked(motion, model, x, P, u, z, R, nc):
    return batch_last.predict_fused_update(motion, u, None, model, None, x, P, z, R, None, None, nc, False)


def _fused_bucket(motion, model, x, P, u, z, R, nc):
    return batch_last.predict_fused_update(motion, u, None, model, None, x, P, z, R, None, None, nc, False)


def _fused_auto(motion, model, x, P, u, z, R, nc):
    return batch_last.predict_fused_update(motion, u, None, model, None, x, P, z, R, None, None, nc, False)


def kernel_variants(B: int, device: torch.device, dtype: torch.dtype, repeats: int, steps: int = 20) -> dict:
    """Trajectory-steps/s of one predict + position-fix update at batch size B, per kernel variant,
    interleaved over ``repeats`` rounds (median and best):

    - ``separate, static``: two kernels (predict, update) compiled for B (``predict`` then ``update``,
      ``compile=True``);
    - ``fused, static``: one kernel for both (``predict_update``);
    - ``fused, mark_dynamic``: one kernel with the batch dimension marked dynamic;
    - ``fused, torch default after 1, 1000``: ``torch.compile``'s default shapes (``dynamic=None``:
      static first, recompiled with a symbolic size once a second size is met), called at B = 1
      and 1000 before B (the filter's kernels before they were compiled
      with static shapes);
    - ``fused, bucket``: one static kernel for B padded to the next power of two, the state kept
      padded between steps and each step's inputs copied into padded buffers (the copy the filter
      makes anyway to store them batch-last).
    """
    motion, pos = DiffDrive(WHEEL_BASE, **K), PositionFix()
    us, zs = make_inputs(B, device, dtype)
    u, z = batch_last.to_batch_last(us[0]), batch_last.to_batch_last(zs[0])
    R = torch.as_tensor(R_POS, device=device, dtype=dtype)
    Bp = 1 << (B - 1).bit_length()

    def state(n: int):
        return (torch.zeros(3, n, device=device, dtype=dtype),
                (0.01 * torch.eye(3, device=device, dtype=dtype))[:, :, None].repeat(1, 1, n),
                torch.zeros(n, dtype=torch.long, device=device))

    def loop(fn, n: int, pad: bool):
        x, P, nc = state(n)
        ub = torch.zeros(2, n, device=device, dtype=dtype)
        zb = torch.zeros(2, n, device=device, dtype=dtype)
        if not pad:
            marks = ((x, 1), (P, 2), (u, 0), (z, 0), (nc, 0)) if fn is _fused_marked else ()
            for t, d in marks:
                torch._dynamo.mark_dynamic(t, d)
        for _ in range(steps):
            if pad:  # this step's inputs into the bucket's buffers
                ub[:, :B] = us[0].T
                zb[:, :B] = zs[0].T
                x, P, nc = fn(motion, pos, x, P, ub.T, zb.T, R, nc)
            else:
                x, P, nc = fn(motion, pos, x, P, u, z, R, nc)
        if device.type == "cuda":
            torch.cuda.synchronize()

    variants = {"separate, static": (torch.compile(_pair, dynamic=False), B, False),
                "fused, static": (torch.compile(_fused_static, dynamic=False), B, False),
                "fused, mark_dynamic": (torch.compile(_fused_marked), B, False),
                "fused, torch default after 1, 1000": (torch.compile(_fused_auto), B, False),
                f"fused, bucket {Bp}": (torch.compile(_fused_bucket, dynamic=False), Bp, True)}
    compile_s, rates = {}, {k: [] for k in variants}
    for name, (fn, n, pad) in variants.items():
        t0 = time.perf_counter()
        if fn is variants["fused, torch default after 1, 1000"][0]:
            for small in (1, 1000):
                x, P, nc = state(small)
                ub, zb = batch_last.to_batch_last(us[0][:small]), batch_last.to_batch_last(zs[0][:small])
                fn(motion, pos, x, P, ub, zb, R, nc)
        loop(fn, n, pad)
        compile_s[name] = time.perf_counter() - t0
    for _ in range(repeats):
        for name, (fn, n, pad) in variants.items():
            t0 = time.perf_counter()
            loop(fn, n, pad)
            rates[name].append(B * steps / (time.perf_counter() - t0))
    print(f"Kernel variants at B = {B}, {dtype}, {device}, {repeats} interleaved rounds of {steps} steps "
          f"(load average {os.getloadavg()[0]:.1f}):")
    print(f"{'variant':>24} {'median steps/s':>15} {'best':>14} {'first call s':>13}")
    rows = []
    for name, r in rates.items():
        rows.append({"variant": name, "median": float(np.median(r)), "best": max(r),
                     "first_call_s": compile_s[name]})
        print(f"{name:>24} {np.median(r):>15,.0f} {max(r):>14,.0f} {compile_s[name]:>13.1f}")
    return {"kernel_variants": rows, "B": B, "dtype": str(dtype), "device": str(device)}
