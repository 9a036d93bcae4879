"""Benchmark: batched EKF trajectory-steps per second vs a FilterPy loop of the same filter.

One step = a differential-drive predict (Eqs. 14-19) and a position-fix update (Joseph form) for a
3-state pose. FilterPy runs the same filter one trajectory at a time (its ExtendedKalmanFilter with
the motion model written in NumPy); BatchedEKF runs B trajectories at once. Modes: ``eager``;
``compile`` (``compile=True``, one fused kernel per step via ``predict_update``); ``compile-separate``
(``compile=True``, ``predict`` then ``update``: two kernels). The workload of every row and of
``--orders``: B trajectories, ``min(--max-steps, max(20, --traj-steps / B))`` timed steps with the
input checks on (the filter's default), the same 8 input sets cycled. The figures of a row
(:func:`row_figures`): ``--rounds`` rounds, each timing FilterPy then BatchedEKF, so both sides see
the same load; best rate over best rate.

    python eval/bench_ekf.py                       # CPU, B = 1, 1e3, 1e5, eager + compile, float64
    python eval/bench_ekf.py --device cuda
    python eval/bench_ekf.py --dtypes float64,float32       # + float32 rows and its accuracy cost
    python eval/bench_ekf.py --orders              # B = 1e5 alone vs after B = 1, 1e3 (two processes)
    python eval/bench_ekf.py --kernel-variants     # static / fused / dynamic-shape / padded kernels
    python eval/bench_ekf.py --validation-cost     # eager, checks on vs validate=False, side by side
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

try:  # run as a script: eval/ is the first import path
    import bench_ekf_parts as parts
except ModuleNotFoundError:  # python -m eval.bench_ekf
    from eval import bench_ekf_parts as parts

from ssavlad_torch._io import atomic_write_json
from ssavlad_torch.ekf import BatchedEKF
from ssavlad_torch.motion import DiffDrive
from ssavlad_torch.observation import PositionFix

MODES = ("eager", "compile", "compile-separate")


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def make_stepper(B: int, device: torch.device, mode: str, validate: bool = True,
                 dtype: torch.dtype = torch.float64):
    """A BatchedEKF over B trajectories and ``run(n)``: n predict+update pairs of it (the inputs
    cycle through ``parts.N_INPUTS`` sets), returning the seconds they took (device synced)."""
    u, z = parts.make_inputs(B, device, dtype)
    R = torch.as_tensor(parts.R_POS, device=device, dtype=dtype)
    motion, pos = DiffDrive(parts.WHEEL_BASE, **parts.K), PositionFix()
    compile = mode != "eager"
    ekf = BatchedEKF(torch.zeros(B, 3), 0.01 * torch.eye(3), device=device, dtype=dtype, compile=compile,
                     layout="batch_last" if compile else "auto", validate=validate)

    def one(k: int) -> None:
        if mode == "compile":
            ekf.predict_update(motion, u[k % len(u)], z[k % len(z)], pos, R)
        else:
            ekf.predict(motion, u[k % len(u)])
            ekf.update(z[k % len(z)], pos, R)

    def run(n: int) -> float:
        t0 = time.perf_counter()
        for k in range(n):
            one(k)
        sync(device)
        return time.perf_counter() - t0

    return run


def torch_steps_per_s(B: int, steps: int, device: torch.device, mode: str, warmup: int,
                      validate: bool = True, dtype: torch.dtype = torch.float64) -> tuple[float, float]:
    """BatchedEKF: B trajectories, ``steps`` timed predict+update pairs; returns (steps/s, warm-up s)."""
    run = make_stepper(B, device, mode, validate, dtype)
    t_warm = run(warmup)
    return B * steps / run(steps), t_warm


def row_figures(B: int, steps: int, device: torch.device, mode: str, dtype: torch.dtype,
                args: argparse.Namespace) -> dict:
    """One row of the sweep, the benchmark's one definition of its figures: after the warm-up
    (which compiles), ``args.rounds`` rounds, each a FilterPy run (``args.filterpy_steps`` steps)
    then ``steps`` BatchedEKF steps; the row's rates are the best of the rounds on either side and
    its ratio is best over best (the median of the per-round ratios beside it). A single short run
    on either side swings by 10-30 % on this machine even when it is quiet."""
    run = make_stepper(B, device, mode, not args.no_validate, dtype)
    warm = run(3 if mode == "eager" else 5)
    fp, rate = [], []
    for _ in range(args.rounds):
        fp.append(parts.filterpy_steps_per_s(args.filterpy_steps))
        rate.append(B * steps / run(steps))
    return {"B": B, "mode": mode, "dtype": str(dtype).removeprefix("torch."), "steps": steps,
            "rounds": args.rounds, "validate": not args.no_validate, "steps_per_s": max(rate),
            "filterpy_steps_per_s": max(fp), "ratio": max(rate) / max(fp),
            "ratio_median": float(np.median([r / f for r, f in zip(rate, fp)])), "warmup_s": warm,
            "all_steps_per_s": rate, "all_filterpy_steps_per_s": fp}


def validation_cost(sizes: list[int], args: argparse.Namespace, device: torch.device) -> None:
    """Steps/s with ``validate=True`` and ``False``, interleaved (same process, same load); prints
    the median over rounds of each and their ratio."""
    rows = []
    for B in sizes:
        steps = min(args.max_steps, max(20, int(args.traj_steps / B)))
        rates: dict[bool, list[float]] = {True: [], False: []}
        for _ in range(args.repeats):
            for v in (True, False):
                rates[v].append(torch_steps_per_s(B, steps, device, "eager", warmup=3, validate=v)[0])
        on, off = (float(np.median(rates[v])) for v in (True, False))
        rows.append({"B": B, "steps": steps, "validate_on": on, "validate_off": off, "cost": off / on - 1})
    print(f"BatchedEKF eager on {device}, predict+update per step, median of {args.repeats} rounds:")
    print(f"{'B':>8} {'checks on':>14} {'checks off':>14} {'extra time':>11}")
    for r in rows:
        print(f"{r['B']:>8} {r['validate_on']:>14,.0f} {r['validate_off']:>14,.0f} {100 * r['cost']:>10.1f}%")
    if args.json:
        atomic_write_json(args.json, {"validation_cost": rows, "device": str(device)})


def environment(device: torch.device) -> dict:
    return {"device": str(device), "torch": torch.__version__, "threads": torch.get_num_threads(),
            "cpu": platform.processor() or platform.machine(), "load_avg_1min": os.getloadavg()[0],
            "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None}


def sweep(args: argparse.Namespace, device: torch.device, sizes: list[int]) -> dict:
    """Every (dtype, mode, B) in this process, in that order (:func:`row_figures` each)."""
    rows = []
    for dt_name in args.dtypes.split(","):
        for mode in args.modes.split(","):
            for B in sizes:
                steps = min(args.max_steps, max(20, int(args.traj_steps / B)))
                rows.append(row_figures(B, steps, device, mode, getattr(torch, dt_name), args))
    env = environment(device)
    print(f"BatchedEKF on {device} ({env['threads']} threads{', ' + env['gpu'] if env['gpu'] else ''}, "
          f"load average {env['load_avg_1min']:.1f}, input checks {'off' if args.no_validate else 'on'}); "
          f"best of {args.rounds} rounds, FilterPy and BatchedEKF interleaved:")
    print(f"{'B':>8} {'dtype':>8} {'mode':>17} {'traj-steps/s':>14} {'FilterPy/s':>11} {'x FilterPy':>11}"
          f" {'median x':>9} {'warm-up s':>10}")
    for r in rows:
        print(f"{r['B']:>8} {r['dtype']:>8} {r['mode']:>17} {r['steps_per_s']:>14,.0f} "
              f"{r['filterpy_steps_per_s']:>11,.0f} {r['ratio']:>10.1f}x {r['ratio_median']:>8.1f}x "
              f"{r['warmup_s']:>10.1f}")
    out = {"rows": rows, "env": env}
    if "float32" in args.dtypes.split(","):
        acc = parts.float32_accuracy(args.accuracy_batch, args.accuracy_steps, device,
                               compile="compile" in args.modes)
        print(f"float32 vs float64, same inputs, B = {acc['B']}, {acc['steps']} steps: max |dx, dy| "
              f"{acc['max_pos_err_m']:.2e} m, max |dtheta| {acc['max_heading_err_rad']:.2e} rad, "
              f"max relative P error {acc['max_rel_P_err']:.2e}")
        out["float32_accuracy"] = acc
    return out


def orders(args: argparse.Namespace) -> None:
    """The largest batch size compiled in a fresh process alone, and in a fresh process after the
    smaller sizes: two child processes of this script, printed side by side."""
    sizes = [int(float(b)) for b in args.batch_sizes.split(",")]
    runs = {}
    for name, bs in (("alone", sizes[-1:]), ("after " + ", ".join(map(str, sizes[:-1])), sizes)):
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "o.json"
            cmd = [sys.executable, "-m", "eval.bench_ekf", "--device", args.device, "--modes", "compile",
                   "--dtypes", args.dtypes, "--batch-sizes", ",".join(map(str, bs)), "--json", str(out),
                   "--traj-steps", str(args.traj_steps), "--max-steps", str(args.max_steps),
                   "--rounds", str(args.rounds), "--filterpy-steps", str(args.filterpy_steps)]
            if args.no_validate:
                cmd.append("--no-validate")
            if args.threads:
                cmd += ["--threads", str(args.threads)]
            root = str(Path(__file__).resolve().parent.parent)
            env = {**os.environ, "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")])}
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, cwd=root, env=env)
            runs[name] = json.loads(out.read_text())
    print(f"B = {sizes[-1]}, compile=True (predict_update), each order in a fresh process "
          f"(load average {os.getloadavg()[0]:.1f}); best of {args.rounds} interleaved rounds:")
    print(f"{'order':>22} {'dtype':>8} {'traj-steps/s':>14} {'FilterPy/s':>11} {'x FilterPy':>11} "
          f"{'median x':>9} {'warm-up s':>10}")
    for name, run in runs.items():
        for r in run["rows"]:
            if r["B"] == sizes[-1]:
                print(f"{name:>22} {r['dtype']:>8} {r['steps_per_s']:>14,.0f} "
                      f"{r['filterpy_steps_per_s']:>11,.0f} {r['ratio']:>10.1f}x {r['ratio_median']:>8.1f}x "
                      f"{r['warmup_s']:>10.1f}")
    if args.json:
        atomic_write_json(args.json, {"orders": runs})


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--batch-sizes", default="1,1000,100000")
    p.add_argument("--modes", default="eager,compile", help=f"comma-separated, of {', '.join(MODES)}")
    p.add_argument("--dtypes", default="float64", help="comma-separated: float64, float32")
    p.add_argument("--filterpy-steps", type=int, default=3000)
    p.add_argument("--traj-steps", type=float, default=5e6,
                   help="timed trajectory-steps per batch size (20 to --max-steps filter steps)")
    p.add_argument("--max-steps", type=int, default=2000, help="most timed filter steps per batch size")
    p.add_argument("--accuracy-batch", type=int, default=10000, help="B of the float32 accuracy run")
    p.add_argument("--accuracy-steps", type=int, default=1000, help="steps of the float32 accuracy run")
    p.add_argument("--rounds", type=int, default=5,
                   help="interleaved FilterPy / BatchedEKF rounds per row; the figures are the best of them")
    p.add_argument("--no-validate", action="store_true",
                   help="BatchedEKF(validate=False): without the per-call input checks (default: on)")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    p.add_argument("--json", help="also write the figures here")
    p.add_argument("--orders", action="store_true",
                   help="instead: the last batch size compiled alone vs after the others (fresh processes)")
    p.add_argument("--kernel-variants", action="store_true",
                   help="instead: static, fused, dynamic-shape and padded-bucket kernels at the last batch "
                        "size, interleaved")
    p.add_argument("--validation-cost", action="store_true",
                   help="instead: eager steps/s with the input checks on and off (validate=False), "
                        "interleaved over --repeats rounds")
    p.add_argument("--repeats", type=int, default=3, help="rounds of --validation-cost / --kernel-variants")
    args = p.parse_args()
    for m in args.modes.split(","):
        if m not in MODES:
            p.error(f"--modes: unknown mode {m!r} (choose from {', '.join(MODES)})")
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    sizes = [int(float(b)) for b in args.batch_sizes.split(",")]
    if args.validation_cost:
        return validation_cost(sizes, args, device)
    if args.orders:
        return orders(args)
    if args.kernel_variants:
        dtype = getattr(torch, args.dtypes.split(",")[0])
        out = parts.kernel_variants(sizes[-1], device, dtype, args.repeats)
    else:
        out = sweep(args, device, sizes)
    if args.json:
        atomic_write_json(args.json, out)


if __name__ == "__main__":
    main()
