"""Tables and figures from the sweep's tidy results: Table 1 (std of position and feature error per
method, in cm), Figs 1-4 (average / maximum feature and position error vs descriptor dimension),
sigma curves, error CDFs, the robustness table, and the Corridor and MRCLAM tables."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from .._io import atomic_open, atomic_write_text
from .results import Row, seed_stats, select

__all__ = ["write_report", "FUSED_LABEL"]

SCENARIO_LABEL = {
    "fused": "nominal (vision + WSN)",
    "vision-silent": "vision silent after half the run",
    "wsn-silent": "WSN silent after half the run",
    "outliers": "outlier fixes in both sources",
}
FUSED_LABEL = {"VLAD": "VLAD-R", "RNN-VLAD": "RNN-VLAD-R", "SSA-VLAD": "SSA-VLAD-R"}
BASELINES = ("odometry-only", "WSN-only")


def _cm(mean: float, sd: float, n: int) -> str:
    if n == 0 or math.isnan(mean):
        return "N/A"
    return f"{100 * mean:.1f} ± {100 * sd:.1f}" if n > 1 else f"{100 * mean:.1f}"


def _deg(mean: float, sd: float, n: int) -> str:
    if n == 0 or math.isnan(mean):
        return "N/A"
    d = math.degrees
    return f"{d(mean):.2f} ± {d(sd):.2f}" if n > 1 else f"{d(mean):.2f}"


def _full(rows: Sequence[Row], K: int) -> int:
    """The descriptor dimension without PCA at codebook size K (K x D, D from the codebook): the
    largest dimension among the rows of that K (PCA dimensions are smaller)."""
    return max((x.dim for x in rows if x.K == K), default=0)


def _pick(rows: Sequence[Row], method: str, scenario: str, K: int, sigma: float | None,
          metric: str) -> tuple[float, float, int]:
    if method in BASELINES or method == "dead-reckoning":
        return seed_stats(select(rows, method=method, metric=metric))
    return seed_stats(select(rows, method=method, scenario=scenario, K=K, sigma=sigma, metric=metric,
                             dim=_full(rows, K)))


def _sigma_of(method: str, table_sigma: float) -> float | None:
    return table_sigma if method == "SSA-VLAD" else None


def _table1_world(rows: Sequence[Row], dataset: str, methods: list[str], K: int, sig: float) -> list[str]:
    r = select(rows, dataset=dataset)
    seeds = sorted({x.seed for x in r if x.seed >= 0})  # -1: the pooled bootstrap interval rows
    lines = [
        f"### {dataset}: K = {K} (dimension {_full(r, K)}), "
        f"SSA-VLAD sigma = {sig:g} x median nearest-center distance",
        "",
        f"Mean ± standard deviation over {len(seeds)} seed(s) {seeds}; "
        "errors pooled over the query traversals.",
        "",
        "| Method | std of position error (cm) | std of feature error (cm) | mean position error (cm) "
        "| position RMSE (cm) | max position error (cm) | mean feature error (cm) | heading RMSE (deg) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    entries = [(b, b, "-") for b in BASELINES]
    entries += [(f"{m} (vision only)", m, "vision-only") for m in methods]
    entries += [(f"{FUSED_LABEL[m]} (vision + WSN)", m, "fused") for m in methods]
    for label, m, sc in entries:
        cells = [_cm(*_pick(r, m, sc, K, _sigma_of(m, sig), met))
                 for met in ("pos_std", "feat_std", "pos_mean", "pos_rmse", "pos_max", "feat_mean")]
        cells.append(_deg(*_pick(r, m, sc, K, _sigma_of(m, sig), "head_rmse")))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines += ["", "Std: of the error's magnitude about its own mean, as Table 1 (it does not reward "
              "accuracy by itself: a constant error has std 0); RMSE: about zero.", "",
              *_verdicts(r, methods, K, sig), "", *_intervals_world(r, entries, K, sig)]
    return lines


def _ci(r: Sequence[Row], method: str, scenario: str, K: int, sigma: float | None, metric: str) -> str:
    """``[lo, hi]`` in cm of a bootstrap interval row pair (:mod:`.kind_world_intervals`), or ''."""
    sel = select(r, method=method, scenario=scenario, seed=-1, sigma=sigma)
    if scenario != "-":
        sel = select(sel, K=K)
    lo = [x.value for x in sel if x.metric == f"{metric}_ci95_lo"]
    hi = [x.value for x in sel if x.metric == f"{metric}_ci95_hi"]
    return f"[{100 * lo[0]:.1f}, {100 * hi[0]:.1f}]" if lo and hi else ""


def _intervals_world(r: Sequence[Row], entries: list[tuple[str, str, str]], K: int, sig: float) -> list[str]:
    """95 % bootstrap intervals (seeds and blocks of time steps resampled) of Table 1's cells, and of
    the fused filter minus each single source (paired); empty without interval rows."""
    if not any(x.seed == -1 for x in r):
        return []
    lines = ["95 % bootstrap intervals (codebook seeds and 10 s blocks of time steps resampled; "
             "evaluation/bootstrap.py), cm:", "",
             "| Method | mean position error | std of position error | position RMSE | std of feature error "
             "| fused - vision only (mean) | fused - WSN only (mean) |", "|---|---|---|---|---|---|---|"]
    for label, m, sc in entries:
        s_ = _sigma_of(m, sig)
        cells = [_ci(r, m, sc, K, s_, met) for met in ("pos_mean", "pos_std", "pos_rmse", "feat_std")]
        cells += [_ci(r, m, sc, K, s_, f"pos_mean_minus_{w}") if sc == "fused" else ""
                  for w in ("vision", "wsn")]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines + [""]


FUSION_METRICS = (("pos_std", "std of position error (Table 1)"), ("pos_mean", "mean position error"),
                  ("pos_rmse", "position RMSE"), ("feat_std", "std of feature error (Table 1)"))


def _verdicts(r: Sequence[Row], methods: list[str], K: int, sig: float) -> list[str]:
    """Plain sentences: fused vs either source alone, and SSA-VLAD vs the other encoders."""
    out = []
    for metric, what in FUSION_METRICS:
        for m in methods:
            f, v, wsn = _fusion_triple(r, m, K, sig, metric)
            if not any(math.isnan(a) for a in (f, v, wsn)):
                verdict = "below both" if f < v and f < wsn else "NOT below both"
                out.append(f"- {FUSED_LABEL[m]}: {what} {100 * f:.1f} cm, {verdict} vision only "
                           f"({100 * v:.1f} cm) and WSN only ({100 * wsn:.1f} cm).")
    if "SSA-VLAD" in methods:
        for metric, what in (("pos_std", "std of position error"), ("feat_std", "std of feature error")):
            ssa_vals = _seed_values(r, "SSA-VLAD", K, sig, metric)
            for other in (m for m in methods if m != "SSA-VLAD"):
                o_vals = _seed_values(r, other, K, None, metric)
                if not len(ssa_vals) or not len(o_vals):
                    continue
                a, b = float(np.mean(ssa_vals)), float(np.mean(o_vals))
                paired = [x - y for x, y in zip(ssa_vals, o_vals)]
                wins = sum(d < 0 for d in paired)
                rel = (a - b) / b if b else math.nan
                out.append(
                    f"- {what}: SSA-VLAD-R {100 * a:.1f} cm vs {FUSED_LABEL[other]} {100 * b:.1f} cm "
                    f"({100 * rel:+.0f}%); SSA-VLAD-R lower in {wins} of {len(paired)} seeds "
                    f"(paired difference {100 * float(np.mean(paired)):+.1f} ± "
                    f"{100 * float(np.std(paired, ddof=1)) if len(paired) > 1 else 0:.1f} cm)."
                )
    return out


def _fusion_triple(r: Sequence[Row], method: str, K: int, sig: float,
                   metric: str) -> tuple[float, float, float]:
    """Seed means of ``metric`` for the fused filter, vision only, and WSN only."""
    s = _sigma_of(method, sig)
    return (_pick(r, method, "fused", K, s, metric)[0], _pick(r, method, "vision-only", K, s, metric)[0],
            _pick(r, "WSN-only", "-", K, None, metric)[0])


def _fusion_summary(rows: Sequence[Row], worlds: list[str], methods: list[str], K: int,
                    sig: float) -> list[str]:
    """Across several worlds: per world and method, is the fused error below both single-source
    errors? One table (std and mean of position error) and the count per metric."""
    lines = [f"## Fusion across {len(worlds)} worlds (K = {K}; fused / vision only / WSN only, cm; "
             "seed means)", "",
             "| World | " + " | ".join(f"{FUSED_LABEL[m]} std" for m in methods) + " | "
             + " | ".join(f"{FUSED_LABEL[m]} mean" for m in methods) + " |",
             "|---|" + "---|" * (2 * len(methods))]
    wins = {metric: 0 for metric, _ in FUSION_METRICS}
    n = 0
    for w in worlds:
        r = select(rows, dataset=w)
        cells = {}
        for metric in wins:
            for m in methods:
                f, v, wsn = _fusion_triple(r, m, K, sig, metric)
                ok = f < v and f < wsn
                wins[metric] += ok
                cells[(metric, m)] = (f"{100 * f:.1f} / {100 * v:.1f} / {100 * wsn:.1f}"
                                      f"{' (below both)' if ok else ''}")
        n += len(methods)
        lines.append(f"| {w} | " + " | ".join(cells[("pos_std", m)] for m in methods) + " | "
                     + " | ".join(cells[("pos_mean", m)] for m in methods) + " |")
    lines += ["", "The fused filter is below both single-source filters in "
              + "; ".join(f"{wins[metric]} of {n} (world, method) pairs by the {what}"
                          for metric, what in FUSION_METRICS)
              + ".", ""]
    return lines


def _seed_values(r: Sequence[Row], method: str, K: int, sigma: float | None, metric: str) -> list[float]:
    sel = select(r, method=method, scenario="fused", K=K, dim=_full(r, K), sigma=sigma, metric=metric)
    return [x.value for x in sorted(sel, key=lambda x: x.seed)]


def _robustness_world(rows: Sequence[Row], dataset: str, methods: list[str], K: int, sig: float) -> list[str]:
    r = select(rows, dataset=dataset)
    scen = [s for s in SCENARIO_LABEL if select(r, scenario=s)]
    if len(scen) <= 1:
        return []
    dr = _pick(r, "dead-reckoning", "-", K, None, "pos_mean")
    lines = [f"### {dataset}: robustness (K = {K}), mean position error (cm), mean ± sd over seeds",
             "", "| Scenario | " + " | ".join(FUSED_LABEL[m] for m in methods) + " |",
             "|---|" + "---|" * len(methods)]
    nominal = {m: _pick(r, m, "fused", K, _sigma_of(m, sig), "pos_mean")[0] for m in methods}
    for s in scen:
        cells = []
        for m in methods:
            mean, sd, n = _pick(r, m, s, K, _sigma_of(m, sig), "pos_mean")
            ratio = mean / nominal[m] if nominal[m] else math.nan
            cells.append(f"{_cm(mean, sd, n)} ({ratio:.2f}x)" if s != "fused" else _cm(mean, sd, n))
        lines.append(f"| {SCENARIO_LABEL[s]} | " + " | ".join(cells) + " |")
    lines += ["| dead reckoning (odometry alone) | " + " | ".join(_cm(*dr) for _ in methods) + " |", ""]
    worst = max((_pick(r, m, s, K, _sigma_of(m, sig), "pos_mean")[0] / nominal[m]
                 for m in methods for s in scen if s != "fused" and nominal[m]), default=math.nan)
    lines.append(f"Worst ratio to nominal: {worst:.2f}x; dead reckoning: {100 * dr[0]:.1f} cm.")
    return lines + [""]


def _plot_vs_dim(rows: Sequence[Row], dataset: str, methods: list[str], sig: float, metric: str,
                 ylabel: str, path: Path) -> None:
    r = select(rows, dataset=dataset)
    fig, ax = _figure()
    all_dims: set[int] = set()
    for m in methods:
        sel = [x for x in select(r, method=m, scenario="fused", metric=metric) if
               (math.isclose(x.sigma, sig) if m == "SSA-VLAD" else math.isnan(x.sigma))]
        dims = sorted({x.dim for x in sel})
        if not dims:
            continue
        all_dims.update(dims)
        st = [seed_stats([x for x in sel if x.dim == d]) for d in dims]
        ax.errorbar(dims, [100 * s[0] for s in st], yerr=[100 * s[1] for s in st], marker="o", capsize=3,
                    label=FUSED_LABEL[m])
    for b, style in zip(BASELINES, ("--", ":")):
        mean = seed_stats(select(r, method=b, metric=metric))[0]
        if not math.isnan(mean):
            ax.axhline(100 * mean, ls=style, color="gray", label=b)
    _log_axis(ax, all_dims or [1], base=2)
    ax.set_xlabel("descriptor dimension (K x D, or PCA)")
    ax.set_ylabel(ylabel)
    ax.set_title(dataset)
    ax.grid(alpha=0.3)
    _outside_legend(fig, ax)
    _savefig(fig, path)


def _figure():
    """A (fig, ax) pair on the Agg backend with fixed margins: ``tight_layout`` measured 0.12 s a
    figure, most of the report's time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    fig.subplots_adjust(left=0.12, right=0.97, bottom=0.13, top=0.92)
    return fig, ax


def _log_axis(ax, ticks: Sequence[float], base: float = 10) -> None:
    """Log x axis labelled with plain numbers at ``ticks`` (the default labels are mathtext, whose
    parser costs a third of a second to build)."""
    from matplotlib.ticker import FixedFormatter, FixedLocator, NullFormatter

    ax.set_xscale("log", base=base)
    ticks = sorted(set(float(t) for t in ticks))
    ax.xaxis.set_major_locator(FixedLocator(ticks))
    ax.xaxis.set_major_formatter(FixedFormatter([f"{t:g}" for t in ticks]))
    ax.xaxis.set_minor_formatter(NullFormatter())


def _outside_legend(fig, ax) -> None:
    """The legend right of the axes, never over a curve: the figure is widened by the legend's
    room, so the axes keep their size."""
    w, h = fig.get_size_inches()
    room = 2.6  # inches for labels like "SSA-VLAD vision-only, K=64"
    fig.set_size_inches(w + room, h)
    left, right = fig.subplotpars.left * w, fig.subplotpars.right * w
    fig.subplots_adjust(left=left / (w + room), right=right / (w + room))
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)


def _savefig(fig, path: Path) -> None:
    import matplotlib.pyplot as plt

    with atomic_open(path, "wb") as f:
        fig.savefig(f, format="png", dpi=110)
    plt.close(fig)


def _plot_sigma(rows: Sequence[Row], dataset: str, metric: str, ylabel: str, path: Path, *,
                scale: float = 100.0) -> bool:
    r = select(rows, dataset=dataset, metric=metric)
    ssa = [x for x in r if x.method == "SSA-VLAD" and x.scenario in ("fused", "retrieval")]
    if len({x.sigma for x in ssa}) < 1:
        return False
    fig, ax = _figure()
    for K in sorted({x.K for x in ssa}):
        full = _full(r, K)
        sel = [x for x in ssa if x.K == K and x.dim == full]
        sig = sorted({x.sigma for x in sel})
        st = [seed_stats([x for x in sel if x.sigma == s]) for s in sig]
        line = ax.errorbar(sig, [scale * s[0] for s in st], yerr=[scale * s[1] for s in st], marker="o",
                           capsize=3, label=f"SSA-VLAD K={K}")
        for m, style in (("VLAD", "--"), ("RNN-VLAD", ":")):
            ref = seed_stats([x for x in r if x.method == m and x.K == K and x.dim == full
                              and x.scenario in ("fused", "retrieval")])[0]
            if not math.isnan(ref):
                ax.axhline(scale * ref, ls=style, color=line[0].get_color(), alpha=0.6, label=f"{m} K={K}")
    _log_axis(ax, [x.sigma for x in ssa])
    ax.set_xlabel("sigma / median nearest-center distance")
    ax.set_ylabel(ylabel)
    ax.set_title(f"{dataset}: SSA-VLAD sigma")
    ax.grid(alpha=0.3)
    _outside_legend(fig, ax)
    _savefig(fig, path)
    return True


def _plot_cdf(samples: dict[str, np.ndarray], dataset: str, path: Path) -> None:
    fig, ax = _figure()
    lo = math.inf
    for label, e in samples.items():
        e = np.sort(e[np.isfinite(e) & (e > 0)])
        if e.size:
            ls = "--" if "vision-only" in label else "-" if "K=" in label else ":"  # baselines dotted
            ax.plot(100 * e, np.arange(1, e.size + 1) / e.size, ls=ls, label=label)
            lo = min(lo, 100 * float(e[0]))
    ax.set_xlabel("position error (cm)")
    ax.set_ylabel("fraction of time steps")
    decades = range(math.floor(math.log10(lo)) if math.isfinite(lo) else 0, 4)
    _log_axis(ax, [m * 10.0**d for d in decades for m in (1, 2, 5)])
    ax.set_title(f"{dataset}: error CDF (all seeds, query traversals)")
    ax.grid(alpha=0.3)
    _outside_legend(fig, ax)
    _savefig(fig, path)


def _table_corridor(rows: Sequence[Row], dataset: str, methods: list[str], sig: float) -> list[str]:
    r = select(rows, dataset=dataset, scenario="retrieval")
    lines = [f"### {dataset}: retrieval (recall@k against the frame correspondences), mean ± sd over seeds",
             "", "| Method | K | R@1 | R@5 | mean frame error |", "|---|---|---|---|---|"]
    for K in sorted({x.K for x in r}):
        at = lambda m, s, metric: seed_stats(  # noqa: E731
            select(r, method=m, K=K, dim=_full(r, K), sigma=s, metric=metric))
        for m in methods:
            show: list[float | None] = [None]
            if m == "SSA-VLAD":
                sigmas = sorted({x.sigma for x in r if x.method == m and x.K == K})
                if not sigmas:
                    continue
                best = max(sigmas, key=lambda s_: at(m, s_, "recall@1")[0])
                show = ([sig] if any(math.isclose(sig, s_) for s_ in sigmas) else []) + [best]
                show = list(dict.fromkeys(show))
            for s in show:
                name = m if s is None else (f"{m} (sigma {s:g}x"
                                            f"{', best' if s == show[-1] and len(sigmas) > 1 else ''})")
                r1, r5, fe = at(m, s, "recall@1"), at(m, s, "recall@5"), at(m, s, "frame_err_mean")
                if r1[2]:
                    lines.append(f"| {name} | {K} | {r1[0]:.3f} ± {r1[1]:.3f} | "
                                 f"{r5[0]:.3f} ± {r5[1]:.3f} | {fe[0]:.1f} |")
        lines += _corridor_sigma_rule(rows, dataset, K, "retrieval-sigma-map", "map-split",
                                      "sigma_map_split_factor", "the map split")
        lines += _corridor_sigma_rule(rows, dataset, K, "retrieval-sigma-spread", "sigma-spread",
                                      "sigma_spread_factor", "the spread rule")
    return lines + [""]


def _corridor_sigma_rule(rows: Sequence[Row], dataset: str, K: int, scenario: str, pick_scenario: str,
                         pick_metric: str, rule: str) -> list[str]:
    """The SSA-VLAD line at the sigma a rule picked per seed (``encoder.sigma_rule``): its rows are
    ``scenario``, its picks ``pick_metric`` rows of ``pick_scenario``."""
    r = select(rows, dataset=dataset, scenario=scenario, K=K)
    r = [x for x in r if x.dim == _full(r, K)]  # without PCA
    picks = [x.value for x in select(rows, dataset=dataset, scenario=pick_scenario, K=K, metric=pick_metric)]
    if not r or not picks:
        return []
    at = lambda metric: seed_stats(select(r, metric=metric))  # noqa: E731
    r1, r5, fe = at("recall@1"), at("recall@5"), at("frame_err_mean")
    return [f"| SSA-VLAD (sigma by {rule}: {', '.join(f'{p:.3g}x' for p in picks)}) | {K} | "
            f"{r1[0]:.3f} ± {r1[1]:.3f} | {r5[0]:.3f} ± {r5[1]:.3f} | {fe[0]:.1f} |"]


def _table_mrclam(rows: Sequence[Row], dataset: str) -> list[str]:
    r = select(rows, dataset=dataset)
    methods = list(dict.fromkeys(x.method for x in r))
    lines = [f"### {dataset}: real robot data (all robots pooled, Vicon ground truth)", "",
             "| Variant | position RMSE (cm) | mean (cm) | std (cm) | max (cm) | std of feature error (cm) |",
             "|---|---|---|---|---|---|"]
    for m in methods:
        cells = [_cm(*seed_stats(select(r, method=m, metric=k)))
                 for k in ("pos_rmse", "pos_mean", "pos_std", "pos_max", "feat_std")]
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    lines += ["| VLAD-R / RNN-VLAD-R / SSA-VLAD-R | N/A (no images) | N/A | N/A | N/A | N/A |", ""]
    return lines


class _Written(list):
    """The files written so far, with a progress bar that advances per file."""

    def __init__(self, progress: bool) -> None:
        super().__init__()
        from tqdm.auto import tqdm

        self.bar = tqdm(desc="report", unit="file", disable=not progress, leave=False, mininterval=0)

    def append(self, p: Path) -> None:
        super().append(p)
        self.bar.update(1)


def _intro(filtered_world: bool, mrclam: bool) -> list[str]:
    """table1.md's title and opening paragraph: the EKF's Table 1 text only where a filter ran
    (a world, or MRCLAM); a retrieval-only run (Corridor) says what it holds instead."""
    made = "Generated by `ssavlad eval`; every number is computed, none typed in."
    if filtered_world:
        return ["# Table 1: localization error per method", "",
                "Std of position error and of feature (landmark) error, in cm, as the paper's Table 1. "
                "Feature error: the EKF-SLAM estimate of each landmark (poster) at the end of the run "
                f"against its true position. {made}", ""]
    if mrclam:
        return ["# Table 1: localization error per method (real robot data)", "",
                f"Position and feature error of the EKF variants, in cm. {made}", ""]
    return ["# Retrieval results per method", "",
            "Image retrieval only (no filter ran): recall@k of each encoder's top matches against the "
            f"dataset's frame correspondences. {made}", ""]


def write_report(
    rows: Sequence[Row],
    out_dir: str | os.PathLike,
    *,
    kinds: dict[str, str],
    methods: list[str],
    table_k: int,
    table_sigma: float,
    cdf_samples: dict[str, dict[str, np.ndarray]],
    progress: bool = False,
) -> list[Path]:
    """Write table1.md, fig1-4.png, sigma curves and CDFs into ``out_dir``; returns the files written.

    ``kinds`` maps dataset name -> kind (world / format / corridor / mrclam); ``cdf_samples`` maps
    dataset -> curve label -> per-step position errors (m). ``progress``: a bar over the files.
    """
    from .report_worlds import across_worlds_section, rnn_readings_section  # it imports this module

    out = Path(out_dir)
    written = _Written(progress)
    world = [d for d, k in kinds.items() if k in ("world", "format")]
    md = _intro(bool(world), any(k == "mrclam" for k in kinds.values()))
    for i, d in enumerate(world):
        md += _table1_world(rows, d, methods, table_k, table_sigma)
        md += _robustness_world(rows, d, methods, table_k, table_sigma)
        suffix = "" if i == 0 else f"_{d}"
        for n, (metric, ylabel) in enumerate(
            [("feat_mean", "average feature error (cm)"), ("pos_mean", "average position error (cm)"),
             ("feat_max", "maximum feature error (cm)"), ("pos_max", "maximum position error (cm)")],
            start=1):
            p = out / f"fig{n}{suffix}.png"
            _plot_vs_dim(rows, d, methods, table_sigma, metric, ylabel, p)
            written.append(p)
        p = out / f"sigma_position{suffix}.png"
        if _plot_sigma(rows, d, "pos_mean", "mean position error (cm), fused", p):
            written.append(p)
        p = out / f"sigma_recall{suffix}.png"
        if _plot_sigma(rows, d, "recall@1_2m", "recall@1 within 2 m (%)", p):
            written.append(p)
        if cdf_samples.get(d):
            p = out / f"cdf_position{suffix}.png"
            _plot_cdf(cdf_samples[d], d, p)
            written.append(p)
    if len(world) > 1:
        md += _fusion_summary(rows, world, methods, table_k, table_sigma)
        md += across_worlds_section(rows, world, methods, table_k, table_sigma)
    if world:
        md += rnn_readings_section(rows, world, methods, table_k, table_sigma)
    for d, k in kinds.items():
        if k == "corridor":
            md += _table_corridor(rows, d, methods, table_sigma)
            p = out / f"sigma_recall_{d}.png"
            if _plot_sigma(rows, d, "recall@1", "recall@1 (%)", p):
                written.append(p)
            from .corridor_figures import write_corridor_figures

            written += write_corridor_figures(cdf_samples.get(d, {}), d, out, table_k)
        elif k == "mrclam":
            md += _table_mrclam(rows, d)
        elif k == "radio":
            from .radio_figures import write_radio_figures

            written += write_radio_figures(cdf_samples.get(d, {}), d, out)
    p = out / "table1.md"
    atomic_write_text(p, "\n".join(md) + "\n")
    written.append(p)
    written.bar.close()
    return list(written)
