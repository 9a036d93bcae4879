"""Is MRCLAM's odometry off by a calibratable scale or bias? A per-robot diagnostic for issue 13.

    python -m eval.mrclam_odometry_scale ../shared/data/mrclam/Dataset6 [--window 2]

Per robot and half of its windows, over windows of ``--window`` seconds: the commanded travel
``sum v dt`` and turn ``sum w dt`` (each ``dt`` capped at 0.1 s, as the gaps in the commands are)
against the Vicon displacement and heading change (the library's windows,
:func:`ssavlad_torch.evaluation.mrclam_odometry.odometry_windows`). It prints the least-squares
speed scale, the turn-rate scale and bias (regressed on the window's length, as the table in
docs/results.md was made), and the std of the heading residual per window before and after that
fit. The fleet calibration the library adopts is ``ssavlad mrclam calibrate-odometry``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ssavlad_torch.datasets.mrclam import load_mrclam
from ssavlad_torch.evaluation.mrclam_odometry import fit_windows, odometry_windows


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--window", type=float, default=2.0, help="seconds per window (default 2)")
    args = ap.parse_args(argv)
    for r in load_mrclam(args.dataset).robots:  # 5 robots
        w = odometry_windows(r.odometry, r.ground_truth, args.window)
        if w is None:
            print(f"{r.name}: no window with ground truth")
            continue
        n = len(w)
        for name, sl in (("first half", slice(0, n // 2)), ("second half", slice(n // 2, None))):
            s_v, s_w, b_w, r0, r1 = fit_windows(w.part(sl), bias_time="window")
            print(f"{r.name} {name:11s} v scale {s_v:.3f}  w scale {s_w:.3f}  w bias {b_w * 1e3:+.2f} mrad/s"
                  f"  heading residual std per window {r0:.4f} -> {r1:.4f} rad")


if __name__ == "__main__":
    main()
