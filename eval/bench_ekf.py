"""Benchmark: batched EKF trajectory-steps per second vs a FilterPy loop of the same filter.

One step = a differential-drive predict (Eqs. 14-19) and a position-fix update (Joseph form) for a
3-state pose. FilterPy runs the same filter one trajectory at a time (its ExtendedKalmanFilter with
the motion model written in NumPy); BatchedEKF runs B trajectories at once, eagerly and with
``compile=True`` (torch.compile of its pose-only kernels). Both in the same process; the ratio is
printed.

    python eval/bench_ekf.py                       # CPU, B = 1, 1e3, 1e5
    python eval/bench_ekf.py --device cuda
    python eval/bench_ekf.py --batch-sizes 1,1000 --no-compile --json out.json
    python eval/bench_ekf.py --validation-cost     # eager, checks on vs validate=False, side by side
"""

from __future__ import annotations

import argparse
import math
import platform
import time

import numpy as np
import torch

from ssavlad_torch._io import atomic_write_json
from ssavlad_torch.ekf import BatchedEKF
from ssavlad_torch.motion import DiffDrive
from ssavlad_torch.observation import PositionFix

WHEEL_BASE = 0.26
K = dict(k_x=1e-3, k_y=1e-3, k_s_theta=1e-3, k_theta_theta=1e-3)
R_POS = 0.04 * np.eye(2)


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


def torch_steps_per_s(B: int, steps: int, device: torch.device, compile: bool,
                      warmup: int, validate: bool = True) -> tuple[float, float]:
    """BatchedEKF: B trajectories, ``steps`` timed predict+update pairs; returns (steps/s, warm-up s)."""
    gen = torch.Generator(device="cpu").manual_seed(0)
    n_in = 8  # a few input sets, cycled (all distinct per trajectory)
    u = [torch.stack([0.01 + 0.002 * torch.randn(B, generator=gen, dtype=torch.float64),
                      0.012 + 0.002 * torch.randn(B, generator=gen, dtype=torch.float64)], 1).to(device)
         for _ in range(n_in)]
    z = [(0.2 * torch.randn(B, 2, generator=gen, dtype=torch.float64)).to(device) for _ in range(n_in)]
    R = torch.as_tensor(R_POS, device=device)
    motion, pos = DiffDrive(WHEEL_BASE, **K), PositionFix()
    ekf = BatchedEKF(torch.zeros(B, 3), 0.01 * torch.eye(3), device=device, compile=compile,
                     layout="batch_last" if compile else "auto", validate=validate)

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize()

    t0 = time.perf_counter()
    for k in range(warmup):
        ekf.predict(motion, u[k % n_in])
        ekf.update(z[k % n_in], pos, R)
    sync()
    t_warm = time.perf_counter() - t0
    t0 = time.perf_counter()
    for k in range(steps):
        ekf.predict(motion, u[k % n_in])
        ekf.update(z[k % n_in], pos, R)
    sync()
    return B * steps / (time.perf_counter() - t0), t_warm


def validation_cost(sizes: list[int], args: argparse.Namespace, device: torch.device) -> None:
    """Steps/s with ``validate=True`` and ``False``, interleaved (same process, same load); prints
    the median over rounds of each and their ratio."""
    rows = []
    for B in sizes:
        steps = min(args.max_steps, max(20, int(args.traj_steps / B)))
        rates: dict[bool, list[float]] = {True: [], False: []}
        for _ in range(args.repeats):
            for v in (True, False):
                rates[v].append(torch_steps_per_s(B, steps, device, False, warmup=3, validate=v)[0])
        on, off = (float(np.median(rates[v])) for v in (True, False))
        rows.append({"B": B, "steps": steps, "validate_on": on, "validate_off": off, "cost": off / on - 1})
    print(f"BatchedEKF eager on {device}, predict+update per step, median of {args.repeats} rounds:")
    print(f"{'B':>8} {'checks on':>14} {'checks off':>14} {'extra time':>11}")
    for r in rows:
        print(f"{r['B']:>8} {r['validate_on']:>14,.0f} {r['validate_off']:>14,.0f} {100 * r['cost']:>10.1f}%")
    if args.json:
        atomic_write_json(args.json, {"validation_cost": rows, "device": str(device)})


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--batch-sizes", default="1,1000,100000")
    p.add_argument("--filterpy-steps", type=int, default=3000)
    p.add_argument("--traj-steps", type=float, default=5e6,
                   help="timed trajectory-steps per batch size (20 to --max-steps filter steps)")
    p.add_argument("--max-steps", type=int, default=2000, help="most timed filter steps per batch size")
    p.add_argument("--no-compile", action="store_true", help="skip the torch.compile runs")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    p.add_argument("--json", help="also write the figures here")
    p.add_argument("--validation-cost", action="store_true",
                   help="instead: eager steps/s with the input checks on and off (validate=False), "
                        "interleaved over --repeats rounds")
    p.add_argument("--repeats", type=int, default=3, help="rounds of --validation-cost (default 3)")
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    sizes = [int(float(b)) for b in args.batch_sizes.split(",")]
    if args.validation_cost:
        validation_cost(sizes, args, device)
        return
    fp = filterpy_steps_per_s(args.filterpy_steps)
    rows = []
    for compile in ([False] if args.no_compile else [False, True]):
        for B in sizes:
            steps = min(args.max_steps, max(20, int(args.traj_steps / B)))
            rate, warm = torch_steps_per_s(B, steps, device, compile, warmup=3 if not compile else 5)
            rows.append({"B": B, "compile": compile, "steps": steps, "steps_per_s": rate, "ratio": rate / fp,
                         "warmup_s": warm})
    env = {"device": str(device), "torch": torch.__version__, "threads": torch.get_num_threads(),
           "cpu": platform.processor() or platform.machine(),
           "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None}
    print(f"FilterPy ExtendedKalmanFilter loop: {fp:,.0f} trajectory-steps/s")
    print(f"BatchedEKF on {device} ({env['threads']} threads{', ' + env['gpu'] if env['gpu'] else ''}):")
    print(f"{'B':>8} {'mode':>8} {'traj-steps/s':>14} {'x FilterPy':>11}")
    for r in rows:
        mode = "compile" if r["compile"] else "eager"
        print(f"{r['B']:>8} {mode:>8} {r['steps_per_s']:>14,.0f} {r['ratio']:>10.1f}x")
    if args.json:
        atomic_write_json(args.json, {"filterpy_steps_per_s": fp, "rows": rows, "env": env})


if __name__ == "__main__":
    main()
