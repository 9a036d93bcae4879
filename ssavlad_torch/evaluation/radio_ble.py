"""The BLE radio experiment's methods: the per-fix estimators (:data:`FIXES`) and their filtering
over time (``EKF-<fix>``), each run with the settings and trained parts fitted on the calibration
segments by :mod:`.radio_fit` (never on the evaluation segments).

- ``centroid``: Eq. 7 over the anchors connected in the window (mean RSS >= threshold);
- ``weighted-centroid``: one of three weight forms (``form``): ``power``, the ``k`` strongest anchors
  heard, weights ``P_mW^p``; ``offset``, the same on the RSS less each anchor's path-loss intercept
  (per-anchor intercepts, one common slope, fitted on calibration data: the anchors' gain
  differences removed); ``range``, the ``k`` nearest by the range of the per-anchor path loss
  fitted on calibration data, weights ``d^-p``;
- ``multilateration``: LM on the ranges from the path loss fitted on calibration data (per anchor
  or global), least squares or Huber loss, started at the fitted weighted centroid;
- ``rss-posterior`` (beyond the issue's list): the posterior mean of the position on a grid over
  the area (the floor plan where the recording has one) under the same fitted path loss
  (:mod:`~ssavlad_torch.wsn.rss_grid`): the RSS likelihood itself, without ranges or a start point;
- ``fingerprint``: kNN on the radio map of the calibration fixes;
- ``EKF-<fix>``: the Kalman filter of :mod:`~ssavlad_torch.wsn.track_filter` over the fix, with
  ``R = r_scale x tau x cov`` (the fix's calibrated covariance, :func:`calibrate_fix_covariance`
  of its out-of-fold calibration errors) and a motion model: random walk, constant velocity, or
  (ble_flat, whose recordings carry the robot's heading) motion along the measured heading.
  The filter restarts after a gap of more than ``gap_s`` in the fix times.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Literal

import torch

from ..wsn.fingerprint import RadioMap, build_radio_map, fingerprint_knn
from ..wsn.multilateration import multilaterate
from ..wsn.pathloss_fit import fit_path_loss
from ..wsn.rss_centroid import centroid, connected, range_weighted_centroid, weighted_centroid
from ..wsn.rss_grid import rss_posterior
from ..wsn.rss_window import window_rss
from ..wsn.track_filter import kalman_track

__all__ = ["RadioConfig", "Segment", "FIXES", "train", "train_key", "weighted_centroid_fix", "fixes", "track",
           "run_methods"]

FIXES = ("centroid", "weighted-centroid", "multilateration", "rss-posterior", "fingerprint")


@dataclass
class RadioConfig:
    """Candidate grids and fixed settings of the BLE experiment (rules: :mod:`.radio_fit`).

    ``wc_forms``: the weighted centroid's weight forms tried (:mod:`.radio_ble`), each with the
    exponents ``wc_power`` (``P^p`` or ``d^-p``). ``robust``: the losses tried for multilateration /
    rss-posterior, ``0`` = least squares (Gaussian), ``c > 0`` = Huber at ``c`` (1.345: the usual
    95 %-efficiency constant). ``cv_folds``: contiguous blocks in time of a single calibration run
    (several runs: one fold per run). ``grid_step``: the rss-posterior grid (m); ``grid_margin``:
    around the anchors where there is no floor plan.
    ``models``: the filter's motion models tried (``heading`` only where the recording has one).
    """

    rate_hz: float = 2.0
    gap_s: float = 5.0
    windows: list[float] = field(default_factory=lambda: [0.4, 1.0, 2.0, 3.0, 5.0])
    thresholds: list[float] = field(default_factory=lambda: [-200.0, -95.0, -90.0, -85.0, -80.0, -75.0,
                                                             -70.0, -65.0, -60.0])
    min_coverage: float = 0.9
    wc_k: list[int] = field(default_factory=lambda: [1, 2, 3, 4, 5, 6, 8, 12])
    wc_power: list[float] = field(default_factory=lambda: [0.25, 0.5, 1.0, 2.0, 4.0])
    wc_forms: list[Literal["power", "offset", "range"]] = field(
        default_factory=lambda: ["power", "offset", "range"])
    heights: list[float] = field(default_factory=lambda: [0.0, 0.5, 1.0, 1.5, 2.0, 2.5])
    robust: list[float] = field(default_factory=lambda: [0.0, 1.345])
    fp_k: list[int] = field(default_factory=lambda: [1, 2, 5, 10, 20, 50])
    cv_folds: int = 4
    grid_step: float = 0.2
    grid_margin: float = 1.0
    q: list[float] = field(default_factory=lambda: [0.0, 1e-6, 1e-5, 1e-4, 1e-3, 3e-3, 1e-2, 3e-2, 0.1, 0.3,
                                                    1.0])
    r_scale: list[float] = field(default_factory=lambda: [0.00390625, 0.015625, 0.0625, 0.25, 1.0, 4.0])
    q_pos: list[float] = field(default_factory=lambda: [0.0, 1e-3, 1e-2, 3e-2, 0.1])
    models: list[str] = field(default_factory=lambda: ["rw", "cv", "heading"])


@dataclass
class Segment:
    """A continuous stretch of one run: beacons (t, anchor, rssi (N,)), fix times tq (T,), true
    positions gt (T, 2), gt_ok (T,), and the robot's heading (T,) where the recording has one."""

    name: str
    t: torch.Tensor
    anchor: torch.Tensor
    rssi: torch.Tensor
    tq: torch.Tensor
    gt: torch.Tensor
    gt_ok: torch.Tensor
    heading: torch.Tensor | None = None
    _rss: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def rss(self, window: float, n_anchors: int) -> torch.Tensor:
        """(T, A) mean RSS per anchor in the window before each fix (cached per window)."""
        key = (window, n_anchors)
        if key not in self._rss:
            self._rss[key] = window_rss(self.t, self.anchor, self.rssi, self.tq, window, n_anchors)[0]
        return self._rss[key]

    def take(self, sel: slice) -> "Segment":
        """The fixes ``sel`` (a block in time) with all beacons (a window looks back in time only)."""
        return replace(self, name=f"{self.name}[{sel.start}:{sel.stop}]", tq=self.tq[sel], gt=self.gt[sel],
                       gt_ok=self.gt_ok[sel], heading=None if self.heading is None else self.heading[sel])


def _path_loss(segs: list[Segment], window: float, axy: torch.Tensor, cfg: RadioConfig,
               per_anchor: bool | str) -> Any:
    A = len(axy)
    d, r, a = [], [], []
    for s in segs:
        rss = s.rss(window, A)
        i = torch.nonzero(torch.isfinite(rss) & s.gt_ok[:, None], as_tuple=True)
        d.append((s.gt[:, None] - axy[None]).norm(dim=-1)[i])
        r.append(rss[i])
        a.append(i[1])
    return fit_path_loss(torch.cat(d), torch.cat(r), torch.cat(a), A, per_anchor=per_anchor,
                         heights=cfg.heights)


def train_key(method: str, st: dict) -> tuple:
    """The settings that :func:`train` depends on (the CV trains once per key and fold)."""
    if method == "weighted-centroid":
        form = st.get("form", "power")
        return (method, form, st["window"] if form != "power" else None)
    if method in ("multilateration", "rss-posterior"):
        wc = st.get("start")
        start = None if wc is None else train_key("weighted-centroid", wc)
        return (method, st["window"], st["per_anchor"], start)
    return (method, st.get("window"))


def train(method: str, st: dict, segs: list[Segment], axy: torch.Tensor, cfg: RadioConfig) -> Any:
    """The part of ``method`` learnt from data with ground truth (``segs``) at settings ``st``: the
    path loss (:func:`fit_path_loss`, anchor height by its residual rule) for multilateration
    (with its start's trained part: ``(path loss, start)``), rss-posterior and the weighted
    centroid's ``offset`` / ``range`` forms, the radio map for the fingerprint, nothing for Eq. 7
    and the ``power`` form."""
    if method == "weighted-centroid":
        form = st.get("form", "power")
        if form == "power":
            return None
        return _path_loss(segs, st["window"], axy, cfg, "offset" if form == "offset" else True)
    if method == "multilateration":
        return (_path_loss(segs, st["window"], axy, cfg, st["per_anchor"]),
                train("weighted-centroid", st["start"], segs, axy, cfg))
    if method == "rss-posterior":
        return _path_loss(segs, st["window"], axy, cfg, st["per_anchor"])
    if method == "fingerprint":
        A = len(axy)
        return build_radio_map(torch.cat([s.rss(st["window"], A) for s in segs]),
                               torch.cat([s.gt for s in segs]), torch.cat([s.gt_ok for s in segs]))
    return None


def weighted_centroid_fix(st: dict, trained: Any, seg: Segment,
                       axy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The weighted centroid of form ``st["form"]`` (the module docstring) with its trained path loss."""
    rss = seg.rss(st["window"], len(axy))
    form = st.get("form", "power")
    if form == "power":
        return weighted_centroid(axy, rss, connected(rss, -1e9), k=st["k"], power=st["power"])
    if form == "offset":
        rn = rss - trained.p0.to(rss)
        return weighted_centroid(axy, rn, connected(rn, -1e9), k=st["k"], power=st["power"])
    if form == "range":
        d = trained.distance(rss).clamp_min(0.1)  # the path loss's own near-field clamp
        return range_weighted_centroid(axy, d, k=st["k"], power=st["power"])
    raise ValueError(f"weighted-centroid form: expected power, offset or range, got {form!r}")


def fixes(method: str, st: dict, trained: Any, seg: Segment, axy: torch.Tensor,
          area: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(xy (T, 2), valid (T,))`` of ``method`` on ``seg``; invalid: no anchor heard (or fewer
    than 3 ranges for multilateration)."""
    A = len(axy)
    rss = seg.rss(st["window"], A)
    if method == "centroid":
        return centroid(axy, connected(rss, st["threshold"]))
    if method == "weighted-centroid":
        return weighted_centroid_fix(st, trained, seg, axy)
    huber = st.get("robust") or None
    if method == "multilateration":
        pl, start = trained
        x0, _ = weighted_centroid_fix(st["start"], start, seg, axy)
        rng, sd = pl.ranges(rss)
        xy, _, ok = multilaterate(axy, rng, sd, x0, huber=huber)
        return xy, ok
    if method == "rss-posterior":
        xy, _, ok = rss_posterior(area, axy, rss, trained, huber=huber)
        return xy, ok
    if method == "fingerprint":
        assert isinstance(trained, RadioMap)
        xy, _, ok = fingerprint_knn(trained, rss, st["k"])
        return xy, ok
    raise ValueError(f"method: expected one of {FIXES}, got {method!r}")


def track(xy: torch.Tensor, ok: torch.Tensor, seg: Segment, R0: torch.Tensor, model: str,
          params: list[tuple[float, float, float]], cfg: RadioConfig) -> torch.Tensor:
    """The Kalman filter over one segment's fixes for every ``(q, r_scale, q_pos)`` in ``params``
    at once (batched): (B, T, 2); R = r_scale x R0."""
    B, T = len(params), len(seg.tq)
    p = torch.tensor(params, dtype=xy.dtype)
    R = (p[:, 1, None, None] * R0.to(xy.dtype))[:, None].expand(B, T, 2, 2)
    reset = torch.diff(seg.tq, prepend=seg.tq[:1]) > cfg.gap_s
    out, _ = kalman_track(seg.tq, xy.expand(B, T, 2), R, ok.expand(B, T), p[:, 0], model=model, reset=reset,
                          heading=seg.heading if model == "heading" else None, q_pos=p[:, 2])
    return out


def _err(xy: torch.Tensor, seg: Segment) -> torch.Tensor:
    e = (xy - seg.gt).norm(dim=-1)
    return torch.where(seg.gt_ok, e, torch.full_like(e, float("nan")))


def run_methods(segs: list[Segment], axy: torch.Tensor, fit: dict, cfg: RadioConfig,
                area: torch.Tensor) -> dict:
    """Per method: ``{"err": (sum T,) errors (NaN: no fix), "xy": [per segment (T, 2)], "no_fix"}``
    for the fixes and their ``EKF-<fix>``, with the settings ``fit`` of :func:`.radio_fit.fit_methods`."""
    out: dict = {}
    for m in FIXES:
        st, tr, tk = fit["settings"][m], fit["trained"][m], fit["track"][m]
        fx = [fixes(m, st, tr, s, axy, area) for s in segs]
        out[m] = {"xy": [xy for xy, _ in fx], "err": torch.cat([_err(xy, s) for (xy, _), s in zip(fx, segs)]),
                  "no_fix": int(sum(int((~ok).sum()) for _, ok in fx))}
        prm = [(tk["q"], tk["r_scale"], tk["q_pos"])]
        tr_xy = [track(xy, ok, s, tk["R0"], tk["model"], prm, cfg)[0] for (xy, ok), s in zip(fx, segs)]
        out[f"EKF-{m}"] = {"xy": tr_xy, "err": torch.cat([_err(xy, s) for xy, s in zip(tr_xy, segs)]),
                           "no_fix": int(sum(int((~torch.isfinite(xy).all(-1)).sum()) for xy in tr_xy))}
    return out
