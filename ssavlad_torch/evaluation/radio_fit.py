"""The fitting rules of the BLE experiment: every setting of every method from the calibration
segments alone, by cross-validation within them (the evaluation segments are never seen here).

Folds (:func:`cv_folds`): with several calibration runs, one fold per run (leave one run out);
with one run, ``cv_folds`` contiguous blocks of its fixes in time (blocked CV: the robot is
elsewhere in another block, as in another recording). A method's CV error is the mean position
error over all calibration fixes, each fix computed by the method trained (:func:`.radio_ble.train`:
path loss, radio map) on the other folds only: out of fold.

Rules, each a grid search minimising that CV error (the grids are :class:`.radio_ble.RadioConfig`'s):

- ``centroid``: window and connectivity threshold, among the pairs that give a fix at
  >= ``min_coverage`` of the fixes (nothing is trained, so its CV error is its calibration error);
- ``weighted-centroid``: weight form (``power`` / ``offset`` / ``range``), window, k anchors and
  exponent p; ``power`` trains nothing, ``offset`` / ``range`` their path loss on the other folds;
- ``multilateration``, ``rss-posterior``: window, path loss per anchor or global, loss (least squares
  or Huber); multilateration starts at the fitted weighted centroid;
- ``fingerprint``: window and k (the map of the other folds for each fold);
- ``EKF-<fix>``: the fix's R0 = tau x cov of its out-of-fold errors on the other folds (each fold
  filtered with the R0 of the others), then motion model, process noise q, R scale and position noise
  q_pos: the combination with the smallest CV error of the filtered out-of-fold fixes (all
  combinations of one model batched in one filter run). The final R0 is that of all out-of-fold
  errors, the final path loss / radio map are trained on all calibration segments.
"""

from __future__ import annotations

import itertools

import torch

from ..datasets._csv import DatasetFormatError
from ..wsn.calibration import calibrate_fix_covariance
from .radio_ble import FIXES, RadioConfig, Segment, _err, fixes, track, train, train_key

__all__ = ["cv_folds", "fit_methods", "select_setting"]

Folds = list[tuple[list[Segment], Segment]]


def cv_folds(segs: list[Segment], n_blocks: int) -> Folds:
    """``[(train segments, held-out segment)]``: leave one run out, or ``n_blocks`` blocks in time of
    a single run."""
    if len(segs) >= 2:
        return [([s for j, s in enumerate(segs) if j != i], segs[i]) for i in range(len(segs))]
    s = segs[0]
    T = len(s.tq)
    if n_blocks < 2 or T < 2 * n_blocks:
        raise ValueError(f"{s.name}: blocked CV needs cv_folds >= 2 and >= 2 fixes per fold, "
                         f"got {n_blocks} folds of {T} fixes")
    cut = [round(T * i / n_blocks) for i in range(n_blocks + 1)]
    blocks = [s.take(slice(a, b)) for a, b in zip(cut[:-1], cut[1:])]
    return [([b for j, b in enumerate(blocks) if j != i], blocks[i]) for i in range(n_blocks)]


def _oof(method: str, st: dict, folds: Folds, axy, area, cfg,
         cache: dict | None = None) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Out-of-fold fixes, one (xy, valid) per fold; ``cache`` keeps each fold's trained part per
    :func:`.radio_ble.train_key` (settings that train nothing new reuse it)."""
    cache = {} if cache is None else cache
    out = []
    for i, (tr, te) in enumerate(folds):
        key = (i, train_key(method, st))
        if key not in cache:
            cache[key] = train(method, st, tr, axy, cfg)
        out.append(fixes(method, st, cache[key], te, axy, area))
    return out


def _score(fx: list[tuple[torch.Tensor, torch.Tensor]], folds: Folds) -> tuple[float, float]:
    """(mean error over the fixes with a fix and ground truth, coverage of those with ground truth)."""
    e = torch.cat([_err(xy, te)[ok] for (xy, ok), (_, te) in zip(fx, folds)])
    n = sum(int(te.gt_ok.sum()) for _, te in folds)
    e = e[torch.isfinite(e)]
    return (float(e.mean()) if len(e) else float("inf")), len(e) / max(n, 1)


def _grid(method: str, cfg: RadioConfig, wc: dict | None) -> list[dict]:
    W = cfg.windows
    if method == "centroid":
        return [{"window": w, "threshold": t} for w, t in itertools.product(W, cfg.thresholds)]
    if method == "weighted-centroid":
        return [{"form": f, "window": w, "k": k, "power": p}
                for f, w, k, p in itertools.product(cfg.wc_forms, W, cfg.wc_k, cfg.wc_power)]
    if method in ("multilateration", "rss-posterior"):
        g = [{"window": w, "per_anchor": pa, "robust": c}
             for w, pa, c in itertools.product(W, (True, False), cfg.robust)]
        return [{**s, "start": wc} for s in g] if method == "multilateration" else g
    return [{"window": w, "k": k} for w, k in itertools.product(W, cfg.fp_k)]


def select_setting(method: str, folds: Folds, axy, area, cfg, wc: dict | None) -> tuple[dict, float, list]:
    """The setting of ``method`` on its grid (``cfg``) with the smallest CV error over ``folds``:
    ``(setting, CV mean error (m), out-of-fold fixes per fold)``; ``wc``: multilateration's start.

    Raises:
        DatasetFormatError: no setting gives a usable fix (a recording the method cannot work on).
    """
    best: tuple = (float("inf"), None, None)
    cache: dict = {}
    for st in _grid(method, cfg, wc):  # a small grid of settings; each runs all fixes batched
        fx = _oof(method, st, folds, axy, area, cfg, cache)
        sc, cov = _score(fx, folds)
        if method == "centroid" and cov < cfg.min_coverage:
            continue
        if sc < best[0]:
            best = (sc, st, fx)
    if best[1] is None:  # the recording cannot support the method (e.g. too few anchors ever heard)
        need = (f"reaches min_coverage={cfg.min_coverage}" if method == "centroid" else
                "gives a fix (too few anchors heard in any window?)")
        raise DatasetFormatError(f"{method}: no setting on the grid {need} on the calibration data")
    return best[1], best[0], best[2]


def _errors(fx, folds: Folds) -> list[torch.Tensor]:
    """Per fold: the consecutive errors (fix - truth) of the fixes with a fix and ground truth."""
    return [(xy - te.gt)[ok & te.gt_ok] for (xy, ok), (_, te) in zip(fx, folds)]


def _fit_track(fx, folds: Folds, cfg: RadioConfig) -> dict:
    errs = _errors(fx, folds)
    use = [i for i, e in enumerate(errs) if len(e) >= 3]
    params = list(itertools.product(cfg.q, cfg.r_scale, cfg.q_pos))
    has_heading = all(te.heading is not None for _, te in folds)
    best: tuple = (float("inf"),)
    for model in cfg.models:
        if model == "heading" and not has_heading:
            continue
        tot = torch.zeros(len(params), dtype=torch.float64)
        n = 0
        for i, ((xy, ok), (_, te)) in enumerate(zip(fx, folds)):
            others = [errs[j] for j in use if j != i] or [errs[j] for j in use]
            R0, _ = calibrate_fix_covariance(others)
            e = _err(track(xy, ok, te, R0, model, params, cfg), te)  # (B, T)
            tot += torch.nan_to_num(e, nan=0.0).sum(-1)
            n += int(torch.isfinite(e[0]).sum())
        b = int(torch.argmin(tot))
        if float(tot[b]) / max(n, 1) < best[0]:
            best = (float(tot[b]) / max(n, 1), model, params[b])
    R0, info = calibrate_fix_covariance([errs[j] for j in use])
    cv, model, (q, rs, qp) = best
    return {"model": model, "q": q, "r_scale": rs, "q_pos": qp, "R0": R0, "tau": info["tau_samples"],
            "cv_mean": cv}


def fit_methods(cal: list[Segment], axy: torch.Tensor, cfg: RadioConfig, area: torch.Tensor) -> dict:
    """Every setting from the calibration segments (the module docstring's rules).

    Returns:
        ``{"settings": {method: dict}, "cv_mean": {method: m}, "trained": {method: path loss / radio
        map / None (on all calibration segments)}, "track": {method: filter settings and R0}}``.
    """
    folds = cv_folds(cal, cfg.cv_folds)
    fit: dict = {"settings": {}, "cv_mean": {}, "trained": {}, "track": {}}
    for m in FIXES:
        st, sc, fx = select_setting(m, folds, axy, area, cfg, fit["settings"].get("weighted-centroid"))
        fit["settings"][m], fit["cv_mean"][m] = st, sc
        fit["trained"][m] = train(m, st, cal, axy, cfg)
        fit["track"][m] = _fit_track(fx, folds, cfg)
    return fit
