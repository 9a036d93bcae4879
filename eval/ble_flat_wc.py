"""ble_flat's weighted centroid on the shared split: the blocked CV's best setting of each weight
form on the calibration half, and why no centroid meets the floor: the anchors' convex hull.

First, per weight form (``power`` / ``offset`` / ``range``, ``evaluation/radio_ble.py``), the best
window / k / exponent under the blocked CV of ``evaluation/radio_fit.py`` on the calibration head,
with its CV mean error (calibration data only). Then: a centroid (Eq. 7 or any weighted centroid,
weights >= 0) lies inside the anchors' convex hull, so its error at a fix is at least the truth's
distance to the hull: the error of the best possible centroid (the truth projected onto the
hull). This prints, for the calibration head and the evaluation tail of the config's split, the
share of fixes outside the hull, that lower bound, and the error of one weighted-centroid rule
inside and outside the hull (the rule is given on the command line, as the CV chose it on the
calibration half: nothing is chosen here)::

    python -m eval.ble_flat_wc ../shared/data/ble_flat/calibration_df.csv --form power --window 3 \\
        --k 4 --power 0.5
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from scipy.spatial import ConvexHull

from ssavlad_torch.datasets import load_ble_flat
from ssavlad_torch.evaluation.kind_radio import ble_segment
from ssavlad_torch.evaluation.radio_ble import RadioConfig, Segment, train, weighted_centroid_fix
from ssavlad_torch.evaluation.radio_fit import cv_folds, select_setting


def hull_distance(points: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """(N,) distance of each point (N, 2) to the convex hull of ``vertices`` (V, 2): 0 inside, else
    the distance to the nearest hull edge (the projection onto the hull)."""
    hv = vertices[ConvexHull(vertices).vertices]  # counter-clockwise
    a, b = hv, np.roll(hv, -1, axis=0)
    ab = b - a
    ap = points[:, None] - a[None]
    t = np.clip((ap * ab[None]).sum(-1) / (ab**2).sum(-1), 0.0, 1.0)
    d = np.linalg.norm(ap - t[..., None] * ab[None], axis=-1).min(-1)
    inside = ((ab[None, :, 0] * ap[..., 1] - ab[None, :, 1] * ap[..., 0]) >= 0).all(-1)
    return np.where(inside, 0.0, d)


def cv_by_form(head: Segment, axy: torch.Tensor, cfg: RadioConfig) -> None:
    """Print the blocked CV's best setting and CV mean error of each weight form (calibration only)."""
    folds = cv_folds([head], cfg.cv_folds)
    print("| form | window (s) | k | exponent | CV mean (m) |")
    print("|---|---|---|---|---|")
    for form in cfg.wc_forms:
        one = RadioConfig(wc_forms=[form])
        st, sc, _ = select_setting("weighted-centroid", folds, axy, None, one, None)
        print(f"| {form} | {st['window']} | {st['k']} | {st['power']} | {sc:.3f} |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("csv", help="ble_flat's calibration_df.csv")
    ap.add_argument("--split", type=float, default=0.5)
    ap.add_argument("--cv-on", choices=["head", "all"], default="head",
                    help="the CV table on the calibration head, or on the whole file (the setting of a "
                         "check on another recording: all of calibration_df.csv calibrates)")
    ap.add_argument("--cv-only", action="store_true", help="print the CV table only")
    ap.add_argument("--form", default="power", choices=["power", "offset", "range"])
    ap.add_argument("--window", type=float, default=3.0)
    ap.add_argument("--k", type=int, default=4)
    ap.add_argument("--power", type=float, default=0.5)
    args = ap.parse_args(argv)
    ds = load_ble_flat(args.csv)
    cfg = RadioConfig()
    axy = torch.as_tensor(ds.anchors.xy)
    st = {"form": args.form, "window": args.window, "k": args.k, "power": args.power}
    head = ble_segment(ds, 0, "ble_flat", "head", args.split, cfg.rate_hz)
    whole = ble_segment(ds, 0, "ble_flat", "all", args.split, cfg.rate_hz) if args.cv_on == "all" else None
    cv_by_form(head if whole is None else whole, axy, cfg)
    if args.cv_only:
        return 0
    trained = train("weighted-centroid", st, [head], axy, cfg)  # calibration half only
    print("| half | fixes | outside hull | hull lower bound (m) | rule mean (m) | inside (m) | outside (m) |")
    print("|---|---|---|---|---|---|---|")
    for part in ("head", "tail"):
        seg = head if part == "head" else ble_segment(ds, 0, "ble_flat", part, args.split, cfg.rate_hz)
        ok = seg.gt_ok.numpy()
        gt = seg.gt.numpy()[ok]
        lb = hull_distance(gt, ds.anchors.xy)
        xy, _ = weighted_centroid_fix(st, trained, seg, axy)
        e = np.linalg.norm(xy.numpy()[ok] - gt, axis=-1)
        out = lb > 0
        print(f"| {part} | {len(gt)} | {out.mean():.1%} | {lb.mean():.2f} | {e.mean():.2f} | "
              f"{e[~out].mean():.2f} | {e[out].mean():.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
