"""The BLE radio experiment: every setting fitted on the calibration segments by the rules below,
then every method run on the evaluation segments (never the other way round).

Fitting rules (all on calibration data with ground truth; ``RadioConfig`` holds the candidate grids):

- ``centroid`` (Eq. 7): window W and connectivity threshold: the (W, threshold) pair with the
  smallest mean calibration error among those giving a fix at >= ``min_coverage`` of the fixes.
- ``weighted-centroid``: (W, k strongest, exponent p of P_mW^p): the smallest mean calibration error.
- ``multilateration``: the path loss fitted per anchor (``pathloss_fit``) on the calibration RSS at
  the weighted centroid's window against the true distances; LM from the weighted centroid.
- ``fingerprint``: the radio map is the calibration fixes (window as the weighted centroid);
  k: the map of the first half of the calibration fixes, k with the smallest mean error on the
  second half; the final map holds all calibration fixes.
- every fix's R: ``calibrate_fix_covariance`` of its calibration errors (tau x cov); for the
  fingerprint, of its errors on the second calibration half (the map's own points would be exact).
- ``EKF-<fix>``: the Kalman filter (``track_filter``) with R as above; its process noise q: the
  grid value with the smallest mean calibration error (all q at once, batched).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ..wsn.calibration import calibrate_fix_covariance
from ..wsn.fingerprint import build_radio_map, fingerprint_knn
from ..wsn.multilateration import multilaterate
from ..wsn.pathloss_fit import fit_path_loss
from ..wsn.rss_centroid import centroid, connected, weighted_centroid
from ..wsn.rss_window import window_rss
from ..wsn.track_filter import kalman_track

__all__ = ["RadioConfig", "Segment", "fit_methods", "run_methods", "FIXES"]

FIXES = ("centroid", "weighted-centroid", "multilateration", "fingerprint")


@dataclass
class RadioConfig:
    """Candidate grids and fixed settings of the radio experiment (see the module docstring)."""

    rate_hz: float = 2.0
    gap_s: float = 5.0
    windows: list[float] = field(default_factory=lambda: [0.4, 1.0, 2.0, 3.0, 5.0])
    thresholds: list[float] = field(default_factory=lambda: [-200.0, -95.0, -90.0, -85.0, -80.0, -75.0,
                                                             -70.0, -65.0, -60.0])
    min_coverage: float = 0.9
    wc_k: list[int] = field(default_factory=lambda: [1, 2, 3, 4, 5, 6, 8, 12])
    wc_power: list[float] = field(default_factory=lambda: [0.25, 0.5, 1.0, 2.0, 4.0])
    heights: list[float] = field(default_factory=lambda: [0.0, 0.5, 1.0, 1.5, 2.0, 2.5])
    fp_k: list[int] = field(default_factory=lambda: [1, 2, 5, 10, 20, 50])
    q: list[float] = field(default_factory=lambda: [1e-4, 1e-3, 3e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0])
    model: str = "cv"


@dataclass
class Segment:
    """A continuous stretch of one run: beacons (t, anchor, rssi (N,)), fix times tq (T,), true
    positions gt (T, 2) and gt_ok (T,)."""

    name: str
    t: torch.Tensor
    anchor: torch.Tensor
    rssi: torch.Tensor
    tq: torch.Tensor
    gt: torch.Tensor
    gt_ok: torch.Tensor

    def rss(self, window: float, n_anchors: int) -> torch.Tensor:
        return window_rss(self.t, self.anchor, self.rssi, self.tq, window, n_anchors)[0]


def _err(xy: torch.Tensor, seg: Segment) -> torch.Tensor:
    e = (xy - seg.gt).norm(dim=-1)
    return torch.where(seg.gt_ok, e, torch.full_like(e, float("nan")))


def _score(fixes: list[tuple[torch.Tensor, torch.Tensor]], segs: list[Segment]) -> tuple[float, float]:
    e = torch.cat([_err(xy, s)[ok] for (xy, ok), s in zip(fixes, segs)])
    n = sum(int(s.gt_ok.sum()) for s in segs)
    e = e[torch.isfinite(e)]
    return (float(e.mean()) if len(e) else float("inf")), len(e) / max(n, 1)


def _fit_centroids(segs: list[Segment], axy: torch.Tensor, cfg: RadioConfig) -> dict:
    A = len(axy)
    best_c, best_w = (float("inf"),), (float("inf"),)
    for W in cfg.windows:  # small grids of settings; each evaluates all fixes batched
        rss = [s.rss(W, A) for s in segs]
        for thr in cfg.thresholds:
            sc, cov = _score([centroid(axy, connected(r, thr)) for r in rss], segs)
            if cov >= cfg.min_coverage and sc < best_c[0]:
                best_c = (sc, W, thr)
        for k in cfg.wc_k:
            for p in cfg.wc_power:
                fx = [weighted_centroid(axy, r, connected(r, -1e9), k=k, power=p) for r in rss]
                sc, _ = _score(fx, segs)
                if sc < best_w[0]:
                    best_w = (sc, W, k, p)
    if len(best_c) == 1:
        raise ValueError("centroid: no (window, threshold) on the grid reaches min_coverage on the "
                         "calibration data")
    return {"centroid": {"window": best_c[1], "threshold": best_c[2], "cal_mean": best_c[0]},
            "weighted-centroid": {"window": best_w[1], "k": best_w[2], "power": best_w[3],
                                  "cal_mean": best_w[0]}}


def _fixes(method: str, seg: Segment, axy: torch.Tensor, fit: dict) -> tuple[torch.Tensor, torch.Tensor]:
    A = len(axy)
    if method == "centroid":
        p = fit["centroid"]
        return centroid(axy, connected(seg.rss(p["window"], A), p["threshold"]))
    w = fit["weighted-centroid"]
    rss = seg.rss(w["window"], A)
    wc = weighted_centroid(axy, rss, connected(rss, -1e9), k=w["k"], power=w["power"])
    if method == "weighted-centroid":
        return wc
    if method == "multilateration":
        rng, sd = fit["pathloss"].ranges(rss)
        xy, _, ok = multilaterate(axy, rng, sd, wc[0])
        return xy, ok
    xy, _, ok = fingerprint_knn(fit["radio_map"], rss, fit["fingerprint"]["k"])
    return xy, ok


def fit_methods(cal: list[Segment], axy: torch.Tensor, cfg: RadioConfig) -> dict:
    """Every setting from the calibration segments (the module docstring's rules)."""
    fit = _fit_centroids(cal, axy, cfg)
    A, W = len(axy), fit["weighted-centroid"]["window"]
    rss = [s.rss(W, A) for s in cal]
    d = [(s.gt[:, None] - axy[None]).norm(dim=-1) for s in cal]
    sel = [torch.isfinite(r) & s.gt_ok[:, None] for r, s in zip(rss, cal)]
    idx = [torch.nonzero(m, as_tuple=True) for m in sel]
    fit["pathloss"] = fit_path_loss(torch.cat([di[i] for di, i in zip(d, idx)]),
                                    torch.cat([r[i] for r, i in zip(rss, idx)]),
                                    torch.cat([i[1] for i in idx]), A, heights=cfg.heights)
    R_all = torch.cat(rss)
    G_all = torch.cat([s.gt for s in cal])
    ok_all = torch.cat([s.gt_ok for s in cal])
    h = len(R_all) // 2
    half = build_radio_map(R_all[:h], G_all[:h], ok_all[:h])
    errs = {}
    for k in cfg.fp_k:
        xy, _, v = fingerprint_knn(half, R_all[h:], k)
        e = (xy - G_all[h:]).norm(dim=-1)[v & ok_all[h:]]
        errs[k] = float(e.mean())
    k = min(errs, key=errs.get)
    fit["fingerprint"] = {"window": W, "k": k, "cal_mean_second_half": errs[k]}
    xy_h, _, v_h = fingerprint_knn(half, R_all[h:], k)
    fit["radio_map"] = build_radio_map(R_all, G_all, ok_all)
    fit["R"] = {}
    for m in FIXES:
        if m == "fingerprint":
            e = [(xy_h - G_all[h:])[v_h & ok_all[h:]]]
        else:
            e = [(xy - s.gt)[ok & s.gt_ok] for s in cal for xy, ok in [_fixes(m, s, axy, fit)]]
            e = [x for x in e if len(x) >= 3]
        fit["R"][m] = calibrate_fix_covariance(e)[0]
    fit["q"] = {m: _fit_q(m, cal, axy, fit, cfg) for m in FIXES}
    return fit


def _track(method: str, seg: Segment, axy: torch.Tensor, fit: dict, q: list[float], cfg: RadioConfig):
    xy, ok = _fixes(method, seg, axy, fit)
    B, T = len(q), len(seg.tq)
    z = xy.expand(B, T, 2)
    R = fit["R"][method].to(xy.dtype).expand(B, T, 2, 2)
    reset = torch.diff(seg.tq, prepend=seg.tq[:1]) > cfg.gap_s
    out, _ = kalman_track(seg.tq, z, R, ok.expand(B, T), torch.tensor(q, dtype=xy.dtype),
                          model=cfg.model, reset=reset)
    return out


def _fit_q(method: str, cal: list[Segment], axy: torch.Tensor, fit: dict, cfg: RadioConfig) -> float:
    tot = torch.zeros(len(cfg.q), dtype=torch.float64)
    n = 0
    for s in cal:
        e = _err(_track(method, s, axy, fit, cfg.q, cfg), s)
        tot += torch.nan_to_num(e).sum(-1)
        n += int(torch.isfinite(e[0]).sum())
    return float(cfg.q[int(torch.argmin(tot))])


def run_methods(segs: list[Segment], axy: torch.Tensor, fit: dict, cfg: RadioConfig) -> dict:
    """Per method: ``{"err": (sum T,) errors (NaN: no fix), "xy": [per segment (T, 2)]}`` for the
    four fixes and their ``EKF-<fix>``."""
    out: dict = {}
    for m in FIXES:
        fx = [_fixes(m, s, axy, fit) for s in segs]
        out[m] = {"xy": [xy for xy, _ in fx], "err": torch.cat([_err(xy, s) for (xy, _), s in zip(fx, segs)]),
                  "no_fix": int(sum(int((~ok).sum()) for _, ok in fx))}
        tr = [_track(m, s, axy, fit, [fit["q"][m]], cfg)[0] for s in segs]
        out[f"EKF-{m}"] = {"xy": tr, "err": torch.cat([_err(xy, s) for xy, s in zip(tr, segs)]), "no_fix": 0}
    return out
