"""table1.md's sections over several worlds: methods compared across worlds (per-world differences
of seed means, with intervals over worlds: :func:`.bootstrap.across_worlds`) and SSA-VLAD's ranking
under each reading of RNN-VLAD (``encoder.rnn_readings``)."""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from .bootstrap import across_worlds
from .report import FUSED_LABEL, _pick, _sigma_of
from .results import Row, select

__all__ = ["across_worlds_section", "rnn_readings_section"]


def _world_means(rows: Sequence[Row], worlds: list[str], method: str, scenario: str, K: int,
                 sigma: float | None, metric: str) -> np.ndarray:
    """(W,) seed means of one cell per world (NaN where missing)."""
    return np.array([_pick(select(rows, dataset=w), method, scenario, K, sigma, metric)[0] for w in worlds])


def across_worlds_section(rows: Sequence[Row], worlds: list[str], methods: list[str], K: int,
                   sig: float) -> list[str]:
    """Table 1 over the worlds (each cell the mean over worlds of its seed means, with a 95 %
    interval, the worlds resampled: :func:`.bootstrap.across_worlds`); then methods compared across
    worlds: per pair, the mean over worlds of the per-world difference of seed means with its
    interval, and in how many worlds the first is lower; and fusion's margin over the better
    single source."""
    lines = [f"## Table 1 over {len(worlds)} worlds (K = {K}): mean over worlds of the seed means "
             "[95 % interval, worlds resampled], cm", "",
             "| Method | std of position error | std of feature error | mean position error "
             "| position RMSE |", "|---|---|---|---|---|"]
    entries = [(b, b, "-") for b in ("odometry-only", "WSN-only")]
    entries += [(f"{m} (vision only)", m, "vision-only") for m in methods]
    entries += [(f"{FUSED_LABEL[m]} (vision + WSN)", m, "fused") for m in methods]
    for label, m, sc in entries:
        cells = [_world_ci(_world_means(rows, worlds, m, sc, K, _sigma_of(m, sig), met), signed=False)
                 for met in ("pos_std", "feat_std", "pos_mean", "pos_rmse")]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines += ["", f"## Methods across {len(worlds)} worlds (K = {K}): per-world differences of seed means, "
             "mean over worlds [95 % interval, worlds resampled], cm", "",
             "| comparison | scenario | std of position error | mean position error | std of feature error "
             "| lower in (std / mean) |", "|---|---|---|---|---|---|"]
    mets = ("pos_std", "pos_mean", "feat_std")
    pairs = [(a, b) for i, a in enumerate(methods) for b in methods[i + 1:]]
    for a, b in pairs:
        for sc in ("fused", "vision-only"):
            d = {m: _world_means(rows, worlds, a, sc, K, _sigma_of(a, sig), m)
                 - _world_means(rows, worlds, b, sc, K, _sigma_of(b, sig), m) for m in mets}
            cells = [_world_ci(d[m]) for m in mets]
            wins = "/".join(f"{int((d[m] < 0).sum())}" for m in ("pos_std", "pos_mean"))
            lines.append(f"| {a} - {b} | {sc} | " + " | ".join(cells) + f" | {wins} of {len(worlds)} |")
    for m in methods:
        s_ = _sigma_of(m, sig)
        d = {met: _world_means(rows, worlds, m, "fused", K, s_, met)
             - np.minimum(_world_means(rows, worlds, m, "vision-only", K, s_, met),
                          _world_means(rows, worlds, "WSN-only", "-", K, None, met)) for met in mets}
        wins = "/".join(f"{int((d[met] < 0).sum())}" for met in ("pos_std", "pos_mean"))
        lines.append(f"| {FUSED_LABEL[m]} - better single source | fused | "
                     + " | ".join(_world_ci(d[met]) for met in mets) + f" | {wins} of {len(worlds)} |")
    return lines + ["", *_beyond_noise(rows, worlds, methods, K, sig), ""]


def _beyond_noise(rows: Sequence[Row], worlds: list[str], methods: list[str], K: int,
                  sig: float) -> list[str]:
    """The (world, method) pairs where the fused filter is below BOTH sources beyond the resampling
    noise: both paired 95 % intervals (fused - vision only, fused - WSN only) wholly below 0."""
    counts, n = {}, 0
    for w in worlds:
        r = select(rows, dataset=w, scenario="fused", seed=-1, K=K)
        if not r:
            continue
        for m in methods:
            rm = select(r, method=m, sigma=_sigma_of(m, sig))
            hi = {x.metric: x.value for x in rm if x.metric.endswith("_ci95_hi")}
            n += 1
            for st in ("std", "mean", "rmse"):
                below = all(hi.get(f"pos_{st}_minus_{src}_ci95_hi", math.inf) < 0
                            for src in ("vision", "wsn"))
                counts[st] = counts.get(st, 0) + below
    if not n:
        return []
    return ["By the paired 95 % bootstrap intervals, the fused filter is below both sources beyond the "
            "resampling noise in " + "; ".join(f"{counts[st]} of {n} (world, method) pairs by the {what}"
                                               for st, what in (("std", "std of position error"),
                                                                ("mean", "mean position error"),
                                                                ("rmse", "position RMSE"))) + "."]


def _world_ci(d: np.ndarray, signed: bool = True) -> str:
    mean, lo, hi = across_worlds(d)
    f = "+.2f" if signed else ".1f"
    return "N/A" if math.isnan(mean) else f"{100 * mean:{f}} [{100 * lo:{f}}, {100 * hi:{f}}]"


def _readings(rows: Sequence[Row]) -> list[str]:
    """The extra RNN-VLAD readings present (row methods ``RNN-VLAD r=.. decay=..``), by r then decay."""
    names = {x.method for x in rows if x.method.startswith("RNN-VLAD r=")}
    key = lambda n: (int(n.split("r=")[1].split()[0]), float(n.split("decay=")[1]))  # noqa: E731
    return sorted(names, key=key)


def rnn_readings_section(rows: Sequence[Row], worlds: list[str], methods: list[str], K: int,
                  sig: float) -> list[str]:
    """SSA-VLAD's ranking under each reading of RNN-VLAD: per reading, the mean over worlds of the
    fused std / mean position error and recall@1 within 2 m, SSA-VLAD's rank among VLAD, that
    reading and SSA-VLAD (1 = best), and in how many worlds SSA-VLAD beats the reading."""
    readings = _readings(rows)
    if not readings or "SSA-VLAD" not in methods:
        return []
    lines = [f"## RNN-VLAD's readings (K = {K}, {len(worlds)} world(s)): SSA-VLAD's rank among VLAD, the "
             "reading and SSA-VLAD (1 = best), means over worlds", "",
             "| RNN-VLAD reading | fused std (cm) | SSA-VLAD rank by std | fused mean (cm) "
             "| SSA-VLAD rank by mean | recall@1 2 m | SSA-VLAD rank by recall "
             "| SSA-VLAD better in (std / mean / recall) |", "|---|---|---|---|---|---|---|---|"]

    def cell(method: str, sc: str, metric: str) -> np.ndarray:
        return _world_means(rows, worlds, method, sc, K, _sigma_of(method, sig), metric)

    ssa = {m: cell("SSA-VLAD", sc, m) for m, sc in (("pos_std", "fused"), ("pos_mean", "fused"),
                                                     ("recall@1_2m", "retrieval"))}
    vl = {m: cell("VLAD", sc, m) for m, sc in (("pos_std", "fused"), ("pos_mean", "fused"),
                                                ("recall@1_2m", "retrieval"))} if "VLAD" in methods else {}
    for rd in (["RNN-VLAD"] if "RNN-VLAD" in methods else []) + readings:
        vals = {m: cell(rd, sc, m) for m, sc in (("pos_std", "fused"), ("pos_mean", "fused"),
                                                  ("recall@1_2m", "retrieval"))}
        cells = []
        wins = []
        for m in ("pos_std", "pos_mean", "recall@1_2m"):
            sign = -1.0 if m.startswith("recall") else 1.0  # lower is better, recall higher
            means = {"SSA": float(np.nanmean(ssa[m])), "R": float(np.nanmean(vals[m]))}
            if vl:
                means["V"] = float(np.nanmean(vl[m]))
            rank = 1 + sum(sign * v < sign * means["SSA"] for k, v in means.items() if k != "SSA")
            shown = f"{means['R']:.3f}" if m.startswith("recall") else f"{100 * means['R']:.1f}"
            cells += [shown, str(rank)]
            wins.append(int((sign * ssa[m] < sign * vals[m]).sum()))
        name = rd if rd != "RNN-VLAD" else "RNN-VLAD (encoder.rnn_r, rnn_decay)"
        lines.append(f"| {name} | " + " | ".join(cells) + " | " + "/".join(map(str, wins))
                     + f" of {len(worlds)} |")
    mu = lambda d, m: float(np.nanmean(d[m]))  # noqa: E731
    ref = [f"SSA-VLAD-R: fused std {100 * mu(ssa, 'pos_std'):.1f} cm, mean {100 * mu(ssa, 'pos_mean'):.1f} "
           f"cm, recall@1 2 m {mu(ssa, 'recall@1_2m'):.3f}"]
    if vl:
        ref.append(f"VLAD-R: {100 * mu(vl, 'pos_std'):.1f} cm, {100 * mu(vl, 'pos_mean'):.1f} cm, "
                   f"{mu(vl, 'recall@1_2m'):.3f}")
    return lines + ["", "; ".join(ref) + ". Decay 1 is the hard-assignment reading (the r nearest centers, "
                    "equal weights); r = 1 is VLAD.", ""]
