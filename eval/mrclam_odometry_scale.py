"""Is MRCLAM's odometry off by a calibratable scale or bias? A diagnostic for issue 13.

    python -m eval.mrclam_odometry_scale ../shared/data/mrclam/Dataset6 [--window 2]

Per robot and half in time, over windows of ``--window`` seconds: the commanded travel
``sum v dt`` and turn ``sum w dt`` (each ``dt`` capped at 0.1 s, as the gaps in the commands are)
against the Vicon displacement and heading change. It prints the least-squares speed scale, the
turn-rate scale and bias, and the std of the heading residual per window before and after that
fit. A large drop would mean a systematic error an odometry calibration (or calibration states in
the filter) could remove; a small one means the heading error is random, which only sightings fix.
Reads the raw files with numpy (a diagnostic, not the library's loader).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def _robot(d: Path, r: int, window: float) -> list[str]:
    od = np.loadtxt(d / f"Robot{r}_Odometry.dat", comments="#")
    gt = np.loadtxt(d / f"Robot{r}_Groundtruth.dat", comments="#")
    t, v, w = od[:, 0], od[:, 1], od[:, 2]
    edges = np.arange(max(t[0], gt[0, 0]), min(t[-1], gt[-1, 0]), window)
    gx, gy = np.interp(edges, gt[:, 0], gt[:, 1]), np.interp(edges, gt[:, 0], gt[:, 2])
    gth = np.interp(edges, gt[:, 0], np.unwrap(gt[:, 3]))
    dt = np.minimum(np.diff(np.append(t, t[-1])), 0.1)
    tt = np.append(t, t[-1] + dt[-1])
    S = np.interp(edges, tt, np.concatenate([[0], np.cumsum(v * dt)]))
    W = np.interp(edges, tt, np.concatenate([[0], np.cumsum(w * dt)]))
    dS, dW, dG, dTh = np.diff(S), np.diff(W), np.hypot(np.diff(gx), np.diff(gy)), np.diff(gth)
    out, n = [], len(dS)
    for name, sl in (("first half", slice(0, n // 2)), ("second half", slice(n // 2, None))):
        moving = dS[sl] > 0.05
        s_v = np.sum(dG[sl][moving] * dS[sl][moving]) / np.sum(dS[sl][moving] ** 2)
        A = np.stack([dW[sl], np.full(len(dW[sl]), window)], 1)
        (s_w, b_w), *_ = np.linalg.lstsq(A, dTh[sl], rcond=None)
        r0, r1 = np.std(dTh[sl] - dW[sl]), np.std(dTh[sl] - A @ np.array([s_w, b_w]))
        out.append(f"Robot{r} {name:11s} v scale {s_v:.3f}  w scale {s_w:.3f}  w bias {b_w * 1e3:+.2f} mrad/s"
                   f"  heading residual std per window {r0:.4f} -> {r1:.4f} rad")
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--window", type=float, default=2.0, help="seconds per window (default 2)")
    args = ap.parse_args(argv)
    for r in range(1, 6):
        print("\n".join(_robot(args.dataset, r, args.window)))


if __name__ == "__main__":
    main()
