"""Sweep, kind ``radio``: real radio recordings (BLE flat, BLE tracks, libRSF UWB). One unit per
dataset entry: fit every setting on the ``calibrate`` files (:mod:`.radio_ble`, :mod:`.radio_uwb`),
then measure on the ``evaluate`` files. A file listed in both is split in time at the entry's
``split`` (fraction of its fixes): the head calibrates, the tail evaluates; never both.

Rows: ``pos_mean``, ``pos_rmse``, ``pos_median``, ``pos_p95`` (m), ``pos_n`` and ``no_fix`` (fixes
without any anchor heard: counted, no fix) per method; samples: per-method errors (the CDF) and the
first evaluation run's trajectories (``traj:<label>:x`` / ``:y``) for :mod:`.radio_figures`.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch

from .. import __version__
from ..config import ConfigError, load_config, to_plain
from ..datasets import Dataset, DatasetFormatError, load_ble_flat, load_ble_tracks, load_librsf
from ..wsn.rss_grid import area_grid
from .metrics import stat_values
from .parts import Part, Unit
from .radio_ble import RadioConfig, Segment, run_methods
from .radio_fit import fit_methods
from .radio_uwb import UwbConfig, UwbSegment, fit_uwb, run_uwb
from .results import Row
from .sweep_config import DatasetSpec, SweepConfig

__all__ = ["RadioRunner", "RadioSpec", "load_radio", "ble_segment", "ble_area", "uwb_segment"]

METRICS = ("mean", "rmse", "median", "p95", "n")


@dataclass
class RadioSpec:
    """The experiment's settings (a dataset entry's ``config`` YAML): ``ble`` and ``uwb``."""

    ble: RadioConfig = field(default_factory=RadioConfig)
    uwb: UwbConfig = field(default_factory=UwbConfig)


def load_radio(fmt: str, path: str | os.PathLike) -> Dataset:
    """One recording of format ``fmt``."""
    if fmt == "ble_flat":
        return load_ble_flat(path)
    if fmt == "ble_tracks":
        return load_ble_tracks([path])
    return load_librsf(path)


def _part_mask(n: int, part: str, split: float) -> np.ndarray:
    cut = int(round(n * split))
    idx = np.arange(n)
    return idx < cut if part == "head" else idx >= cut if part == "tail" else np.ones(n, bool)


def ble_segment(ds: Dataset, robot: int, fmt: str, part: str, split: float, rate_hz: float) -> Segment:
    """A BLE run (or its head / tail) as a :class:`Segment`: ble_flat's fixes are its RSS slots,
    ble_tracks' fixes are every ``1 / rate_hz`` s. ble_flat's heading column (the robot's heading from
    its own localisation) goes with the fixes, as an input of the filter's heading model."""
    r = ds.robots[robot]
    b, g = r.beacons, r.ground_truth
    tq = g.t if fmt == "ble_flat" else np.arange(b.t[0], b.t[-1], 1.0 / rate_hz)
    keep = _part_mask(len(tq), part, split)
    lo = -math.inf if part != "tail" else tq[~keep][-1]
    hi = math.inf if part != "head" else tq[keep][-1]
    tq = tq[keep]
    pose, ok = g.interp(tq, max_gap=0.5)
    mb = (b.t > lo) & (b.t <= hi)
    T = torch.as_tensor
    heading = T(np.nan_to_num(pose[:, 2])) if fmt == "ble_flat" else None
    return Segment(f"{ds.name}/{r.name}:{part}", T(b.t[mb]), T(b.anchor[mb]), T(b.rssi[mb]), T(tq),
                   T(pose[:, :2]), T(ok), heading)


def ble_area(ds: Dataset, cfg: RadioConfig) -> torch.Tensor:
    """The rss-posterior's grid: inside the recording's floor plan (``meta["layout"]``), else over
    the anchors' bounding box grown by ``grid_margin``."""
    lay = ds.meta.get("layout")
    if lay is not None:
        return area_grid(cfg.grid_step, polygon=lay)
    return area_grid(cfg.grid_step, anchor_xy=ds.anchors.xy, margin=cfg.grid_margin)


def uwb_segment(ds: Dataset, part: str, split: float) -> UwbSegment:
    """A libRSF run (or head / tail) on its odometry epochs; each range goes to the latest epoch at
    or before it (a later range in the same epoch replaces an earlier one)."""
    r = ds.robots[0]
    o, s, b = r.odometry, r.sightings, ds.meta["wheel_base"]
    for what, v in (("odometry (odom2diff lines)", o), ("ranges (range2 lines)", s),
                    ("ground truth (the _GT file's point2 lines)", r.ground_truth)):
        if v is None or len(v) == 0:
            raise DatasetFormatError(f"{ds.root}: {ds.name}: no {what}: the UWB experiment needs them")
    k = np.clip(np.searchsorted(o.t, s.t, side="right") - 1, 0, len(o.t) - 1)
    rng = np.full(len(o.t), np.nan)
    anc = np.full(len(o.t), -1, dtype=np.int64)
    rng[k], anc[k] = s.range, s.landmark
    pose, ok = r.ground_truth.interp(o.t, max_gap=0.5)
    m = _part_mask(len(o.t), part, split)
    T = lambda a: torch.as_tensor(np.ascontiguousarray(a[m]))  # noqa: E731
    var = float(ds.meta.get("wheel_velocity_var", 1e-4))
    return UwbSegment(T(o.t), T(o.v + o.omega * b / 2), T(o.v - o.omega * b / 2),
                      torch.full((int(m.sum()),), var, dtype=torch.float64), T(rng), T(anc),
                      T(pose[:, :2]), T(ok), b)


def _fingerprint(files: list[str]) -> list:
    return [(str(Path(f).resolve()), os.path.getsize(f), os.path.getmtime(f)) for f in files]


class RadioRunner:
    """The one unit of a radio dataset entry."""

    def __init__(self, spec: DatasetSpec, ds: Any, cfg: SweepConfig, cache: Any, timer: Any, progress: bool,
                 unit_config: dict) -> None:
        self.spec, self.cfg, self.timer, self.progress = spec, cfg, timer, progress
        self.calibration: dict = {}
        self.descriptor_dim = 0
        self.radio = load_config(RadioSpec, spec.config) if spec.config else RadioSpec()
        files = list(spec.calibrate) + list(spec.evaluate)
        self.unit = Unit.make(spec.name, "radio", dataclasses.asdict(spec), to_plain(self.radio),
                              _fingerprint(files), __version__)

    def units(self) -> list[Unit]:
        return [self.unit]

    def _parts(self) -> tuple[list[tuple[Dataset, str]], list[tuple[Dataset, str]]]:
        key = lambda f: str(Path(f).resolve())  # noqa: E731  (one file however it is written)
        cal_set, ev_set = {key(f) for f in self.spec.calibrate}, {key(f) for f in self.spec.evaluate}
        files = list(self.spec.calibrate) + list(self.spec.evaluate)
        load = {key(f): load_radio(self.spec.format, f) for f in files}
        cal = [(load[key(f)], "head" if key(f) in ev_set else "all") for f in self.spec.calibrate]
        ev = [(load[key(f)], "tail" if key(f) in cal_set else "all") for f in self.spec.evaluate]
        a0 = cal[0][0].anchors
        for d, _ in cal + ev:
            if len(d.anchors) != len(a0) or not np.allclose(d.anchors.xy, a0.xy):
                raise ConfigError(f"{self.spec.name}: {d.root}: its anchors differ from those of the first "
                                  "calibration file; one entry holds one anchor layout")
        return cal, ev

    def run(self, pending: list[Unit]) -> Iterator[tuple[Unit, Part]]:
        if not pending:
            return
        t0 = time.perf_counter()
        cal, ev = self._parts()
        axy = torch.as_tensor(cal[0][0].anchors.xy)
        if self.spec.format == "librsf":
            res, info = self._run_uwb(cal, ev, axy)
        else:
            res, info = self._run_ble(cal, ev, axy)
        self.calibration = info
        rows, samples = [], {}
        for method, r in res.items():
            e = r["err"].numpy()
            for k, v in stat_values(e[np.isfinite(e)], "pos").items():
                if k.removeprefix("pos_") in METRICS:
                    rows.append(Row(self.spec.name, method, "-", 0, 0, math.nan, self.cfg.seeds[0], k, v))
            rows.append(Row(self.spec.name, method, "-", 0, 0, math.nan, self.cfg.seeds[0], "no_fix",
                            float(r["no_fix"])))
            samples[method] = e[np.isfinite(e)]
            xy = r["xy"][0].numpy()
            samples[f"traj:{method}:x"], samples[f"traj:{method}:y"] = xy[:, 0], xy[:, 1]
        gt = info.pop("_gt")
        samples["traj:ground truth:x"], samples["traj:ground truth:y"] = gt[:, 0], gt[:, 1]
        self.timer.add("radio", t0)
        yield self.unit, (rows, samples)

    def _run_ble(self, cal, ev, axy):
        c = self.radio.ble
        seg = lambda d, p: [ble_segment(d, i, self.spec.format, p, self.spec.split, c.rate_hz)  # noqa: E731
                            for i in range(len(d.robots))]
        cal_s = [s for d, p in cal for s in seg(d, p)]
        ev_s = [s for d, p in ev for s in seg(d, p)]
        area = ble_area(cal[0][0], c)
        try:
            fit = fit_methods(cal_s, axy, c, area)
        except DatasetFormatError as e:  # one line naming the calibration files
            raise DatasetFormatError(f"{', '.join(map(str, self.spec.calibrate))}: {e}") from None
        res = run_methods(ev_s, axy, fit, c, area)
        info: dict = {"settings": fit["settings"], "cv_mean": fit["cv_mean"],
                      "track": {m: {k: (v.tolist() if torch.is_tensor(v) else v) for k, v in tk.items()}
                                for m, tk in fit["track"].items()}}
        for m in ("multilateration", "rss-posterior"):
            pl = fit["trained"][m]
            pl = pl[0] if isinstance(pl, tuple) else pl  # multilateration: (path loss, its start)
            info[f"pathloss:{m}"] = {"p0": pl.p0.tolist(), "n": pl.n.tolist(), "sigma": pl.sigma.tolist(),
                                     "height": pl.height}
        info["grid_points"] = len(area)
        info["calibrate"] = [s.name for s in cal_s]
        info["evaluate"] = [s.name for s in ev_s]
        info["_gt"] = ev_s[0].gt.numpy()
        return res, info

    def _run_uwb(self, cal, ev, axy):
        c = self.radio.uwb
        cal_s = [uwb_segment(d, p, self.spec.split) for d, p in cal]
        try:
            fit = fit_uwb(cal_s[0], axy, c)  # one calibration recording (the first)
        except DatasetFormatError as e:
            raise DatasetFormatError(f"{self.spec.calibrate[0]}: {e}") from None
        res: dict = {}
        gt0 = None
        for d, p in ev:
            s = uwb_segment(d, p, self.spec.split)
            gt0 = s.gt.numpy() if gt0 is None else gt0
            for m, xy in run_uwb(s, axy, fit, c).items():
                e = (xy - s.gt).norm(dim=-1)
                e = torch.where(s.gt_ok, e, torch.full_like(e, float("nan")))
                r = res.setdefault(m, {"xy": [], "err": [], "no_fix": 0})
                r["xy"].append(xy)
                r["err"].append(e)
                r["no_fix"] += int((~torch.isfinite(xy).all(-1)).sum())
        for r in res.values():
            r["err"] = torch.cat(r["err"])
        info = {"bias": fit["bias"].tolist(), "sigma": torch.as_tensor(fit["sigma"]).tolist(),
                "sigma_model": fit["sigma_model"], "noise_scale": fit["noise_scale"],
                "cal_rmse": fit["cal_rmse"], "_gt": gt0}
        return res, info

    def collect(self, parts: dict[Unit, Part]) -> tuple[list[Row], dict[str, np.ndarray]]:
        rows, samples = parts[self.unit]
        return list(rows), dict(samples)
