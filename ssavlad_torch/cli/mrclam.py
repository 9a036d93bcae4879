"""CLI subcommand ``ssavlad mrclam DATASET_DIR --out OUT.json``: the five localization variants (plus
range-gated connectivity) on one MRCLAM dataset folder, all robots batched; per-robot and overall errors.

``ssavlad mrclam tune DATASET_DIR --out tuned.yaml`` fits the motion and range-bearing noise on the
dataset (:mod:`ssavlad_torch.evaluation.mrclam_tune`) and writes the config with the fitted values,
loadable with ``--config tuned.yaml``. ``ssavlad mrclam calibrate-odometry DATASET_DIR --out
odometry.yaml`` fits the fleet calibration of the commanded odometry against the ground truth
(:mod:`ssavlad_torch.evaluation.mrclam_odometry`) and writes the config with it. ``ssavlad mrclam
calibrate-sightings DATASET_DIR --out sightings.yaml`` fits the sensor's sighting noise for the per-robot
EKF-SLAM (:mod:`ssavlad_torch.evaluation.mrclam_sightings`) likewise. ``--robots`` and
``--time-fraction`` restrict every mode to part of the dataset (fit on one part, evaluate on another)."""

from __future__ import annotations

import argparse
import dataclasses
import subprocess
import sys
import time
from pathlib import Path

import yaml

from .. import __version__
from .._io import atomic_write_json, atomic_write_text
from ..config import ConfigError, load_config, to_plain
from ..datasets.mrclam import load_mrclam
from ..evaluation.mrclam import OPT_IN_VARIANTS, VARIANTS, MrclamConfig, evaluate_mrclam
from ..evaluation.mrclam_odometry import fit_odometry_calibration
from ..evaluation.mrclam_sightings import fit_sighting_noise
from ..evaluation.mrclam_tune import PARAMETERS, default_params, subset_dataset, tune_mrclam
from . import add_config_arguments, show_progress


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dataset_dir", nargs="?",
                   help="an MRCLAM dataset folder (Barcodes.dat, RobotN_*.dat, ...; "
                        "required unless --print-config); or 'tune', 'calibrate-odometry' or "
                        "'calibrate-sightings' followed by the folder")
    p.add_argument("tune_dir", nargs="?",
                   help="after 'tune' / 'calibrate-odometry' / 'calibrate-sightings': the dataset "
                        "folder to fit on (required there)")
    p.add_argument("--out", help="output JSON file (tune: the YAML config to write, required; "
                                 "calibrate-odometry / -sightings: the YAML config to write, optional)")
    p.add_argument("--robots", default=None,
                   help="comma-separated robot names to use, e.g. Robot1,Robot2 (default: all)")
    p.add_argument("--time-fraction", default="0,1", metavar="A,B",
                   help="use only the fraction A..B of each robot's run in time, e.g. 0,0.5 "
                        "(default: 0,1, all)")
    t = p.add_argument_group("tune (ssavlad mrclam tune DATASET_DIR --out tuned.yaml)")
    t.add_argument("--params", default=None,
                   help=f"parameters to fit, comma-separated from {','.join(PARAMETERS)} "
                        "(default: those > 0 in the config)")
    t.add_argument("--objective", choices=("nll", "rmse"), default="nll",
                   help="innovation negative log-likelihood (no ground truth used) or position RMSE "
                        "against ground truth (default: nll)")
    t.add_argument("--rounds", type=int, default=4,
                   help="search rounds, one batched filter run each (default: 4)")
    t.add_argument("--candidates", type=int, default=64, help="settings scored per round (default: 64)")
    t.add_argument("--factor", type=float, default=3.0,
                   help="first round's search box half-width as a factor (default: 3)")
    add_config_arguments(p, what="MRCLAM experiment (sections as --print-config writes; every key optional)")
    p.add_argument("--print-config", action="store_true",
                   help="print the config in effect (the Dataset6-tuned defaults with --config/--set "
                        "applied) and exit (default: off)")
    p.add_argument("--variants", default=",".join(VARIANTS),
                   help=f"comma-separated subset of {','.join(VARIANTS)}, and the opt-in "
                        f"{','.join(OPT_IN_VARIANTS)} (default: all but the opt-in ones)")
    p.add_argument("--compile", action="store_true",
                   help="torch.compile the filter kernels (faster runs after a one-off compile; "
                        "default: off)")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar per filter run (default: shown when stderr is a terminal)")
    p.add_argument("--progress", action="store_true",
                   help="kept for old scripts: progress is now the default on a terminal (default: off)")


def _git_revision() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).resolve().parent)
    except (OSError, subprocess.SubprocessError):
        return None
    if out.returncode != 0:
        return None
    return out.stdout.strip() or None


def run(args: argparse.Namespace) -> int:
    cfg = load_config(MrclamConfig, args.config, overrides=args.overrides)
    if args.print_config:
        yaml.safe_dump(to_plain(cfg), sys.stdout, sort_keys=False)
        return 0
    modes = {"tune": _run_tune, "calibrate-odometry": _run_calibrate, "calibrate-sightings": _run_sightings}
    if args.dataset_dir in modes and args.tune_dir:
        return modes[args.dataset_dir](args, cfg)
    if args.tune_dir:
        raise ConfigError(f"unexpected argument {args.tune_dir!r} (tuning is 'ssavlad mrclam tune "
                          "DATASET_DIR', the calibrations 'ssavlad mrclam calibrate-odometry DATASET_DIR' "
                          "and 'calibrate-sightings DATASET_DIR')")
    if not args.dataset_dir or not args.out:
        raise ConfigError("give DATASET_DIR and --out (or --print-config)")
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    bad = sorted(set(variants) - set(VARIANTS + OPT_IN_VARIANTS))
    if bad:
        raise ConfigError(f"--variants: unknown {bad}; choose from {list(VARIANTS + OPT_IN_VARIANTS)}")
    t0 = time.perf_counter()
    result = evaluate_mrclam(_dataset(args, args.dataset_dir), cfg, variants=variants, compile=args.compile,
                             progress=show_progress(args))
    result["manifest"] = {"version": __version__, "git_revision": _git_revision(),
                          "seconds": round(time.perf_counter() - t0, 2), "config_file": args.config,
                          "overrides": list(args.overrides)}
    atomic_write_json(args.out, result)
    width = max(len(v) for v in variants)
    print(f"{result['dataset']}: position error (m) vs ground truth, robots {', '.join(result['robots'])}")
    print(f"{'variant':<{width}}  {'rmse':>7} {'mean':>7} {'median':>7} {'std':>7} {'max':>7} {'n':>7}")
    for v in variants:
        o = result["variants"][v]["overall"]
        print(f"{v:<{width}}  {o['rmse']:7.3f} {o['mean']:7.3f} {o['median']:7.3f} {o['std']:7.3f} "
              f"{o['max']:7.3f} {o['n']:7d}")
    print(f"wrote {args.out}")
    return 0


def _dataset(args: argparse.Namespace, folder: str):
    """The dataset folder, restricted to ``--robots`` and ``--time-fraction``."""
    try:
        a, b = (float(v) for v in args.time_fraction.split(","))
    except ValueError:
        raise ConfigError(f"--time-fraction: expected A,B (two numbers), "
                          f"got {args.time_fraction!r}") from None
    robots = [r.strip() for r in args.robots.split(",") if r.strip()] if args.robots else None
    ds = load_mrclam(folder)
    try:
        return subset_dataset(ds, robots, (a, b))
    except (KeyError, ValueError) as e:
        raise ConfigError(f"--robots / --time-fraction: {e.args[0]}") from None


def _run_tune(args: argparse.Namespace, cfg: MrclamConfig) -> int:
    """``ssavlad mrclam tune DATASET_DIR --out tuned.yaml``: fit, then write the config as YAML."""
    if not args.out:
        raise ConfigError("tune: give --out tuned.yaml")
    params = ([p.strip() for p in args.params.split(",") if p.strip()] if args.params is not None
              else default_params(cfg))
    bad = sorted(set(params) - set(PARAMETERS))
    if bad or not params:
        raise ConfigError(f"--params: unknown {bad}; choose from {list(PARAMETERS)}")
    ds = _dataset(args, args.tune_dir)
    command = (f"ssavlad mrclam tune {args.tune_dir}" + (f" --robots {args.robots}" if args.robots else "")
               + (f" --time-fraction {args.time_fraction}" if args.time_fraction != "0,1" else "")
               + f" --objective {args.objective} --rounds {args.rounds} --candidates {args.candidates}"
               + "".join(f" --set {o}" for o in args.overrides))

    def write(res) -> list[str]:  # after every round: an interrupted run leaves its best so far
        done = len(res.history)
        head = [f"MRCLAM filter config fitted by: {command}",
                f"ssavlad_torch {__version__}, git {_git_revision()}; dataset {ds.name}, robots "
                + ", ".join(r.name for r in ds.robots),
                f"fitted: {', '.join(f'{k}={v:.4g}' for k, v in res.values.items())}",
                f"{args.objective}: {res.start_score:.5f} at the start -> {res.score:.5f} "
                f"({res.evaluations} settings, round {done} of {args.rounds}, {res.seconds:.0f} s)",
                f"position RMSE vs ground truth (reported, in-sample): {res.start_rmse:.4f} m at the start "
                f"-> {res.rmse:.4f} m",
                "Load with: ssavlad mrclam DATASET_DIR --config THIS_FILE --out OUT.json"]
        text = "".join(f"# {h}\n" for h in head) + yaml.safe_dump(to_plain(res.config), sort_keys=False)
        atomic_write_text(args.out, text)
        return head

    try:
        res = tune_mrclam(ds, cfg, params=params, objective=args.objective, rounds=args.rounds,
                          factor=args.factor, candidates=args.candidates, on_round=write)
    except ValueError as e:
        raise ConfigError(f"tune: {e}") from None
    print("\n".join(write(res)[2:5]))
    print(f"wrote {args.out}")
    return 0


def _run_calibrate(args: argparse.Namespace, cfg: MrclamConfig) -> int:
    """``ssavlad mrclam calibrate-odometry DATASET_DIR [--out odometry.yaml]``: fit the fleet
    calibration of the commanded odometry; print it; write the config with it (4 significant
    digits, the numbers printed) if ``--out``."""
    ds = _dataset(args, args.tune_dir)
    try:
        cal = fit_odometry_calibration(ds)
    except ValueError as e:
        raise ConfigError(f"calibrate-odometry: {e}") from None
    odo = cal.config(digits=4)
    command = _fit_command(args)
    lines = [f"MRCLAM odometry calibration fitted by: {command}",
             f"ssavlad_torch {__version__}, git {_git_revision()}; dataset {ds.name}, robots "
             + ", ".join(cal.robots)
             + (f"; skipped (no ground truth window): {', '.join(cal.skipped)}" if cal.skipped else ""),
             f"v_scale {odo.v_scale:.4g}  omega_scale {odo.omega_scale:.4g}  omega_bias "
             f"{odo.omega_bias:.4g} rad/s ({cal.windows} windows of 2 s, {cal.moving_windows} moving)",
             f"heading residual std per window: {cal.residual_std_before:.5f} rad before -> "
             f"{cal.residual_std_after:.5f} rad after",
             "Load with: ssavlad mrclam DATASET_DIR --config THIS_FILE --out OUT.json"]
    print("\n".join(lines[2:4]))
    if args.out:
        out = dataclasses.replace(cfg, odometry=odo)
        text = "".join(f"# {h}\n" for h in lines) + yaml.safe_dump(to_plain(out), sort_keys=False)
        atomic_write_text(args.out, text)
        print(f"wrote {args.out}")
    return 0


def _fit_command(args: argparse.Namespace) -> str:
    """The command line of a fit (written into the config it writes)."""
    return (f"ssavlad mrclam {args.dataset_dir} {args.tune_dir}"
            + (f" --robots {args.robots}" if args.robots else "")
            + (f" --time-fraction {args.time_fraction}" if args.time_fraction != "0,1" else ""))


def _run_sightings(args: argparse.Namespace, cfg: MrclamConfig) -> int:
    """``ssavlad mrclam calibrate-sightings DATASET_DIR [--out sightings.yaml]``: fit the sensor's
    sighting noise (range residuals' robust std as a line in the range, the bearing's pooled) for
    the per-robot EKF-SLAM; print it; write the config with it in ``slam`` (4 significant digits, the
    numbers printed) if ``--out``."""
    ds = _dataset(args, args.tune_dir)
    try:
        fit = fit_sighting_noise(ds)
    except ValueError as e:
        raise ConfigError(f"calibrate-sightings: {e}") from None
    sr, srm, sb = fit.rounded(4)
    dropped = sum(fit.without_truth.values())
    bins = ", ".join(f"{r:.2f} m: {s:.3f}" for r, s in zip(fit.bin_range, fit.bin_std))
    lines = [f"MRCLAM sighting noise fitted by: {_fit_command(args)}",
             f"ssavlad_torch {__version__}, git {_git_revision()}; dataset {ds.name}, robots "
             + ", ".join(r.name for r in ds.robots),
             f"slam.sigma_range {sr:.4g} m + slam.sigma_range_per_m {srm:.4g} x range, slam.sigma_bearing "
             f"{sb:.4g} rad ({fit.sightings} sightings; {dropped} without ground truth, not used)",
             f"range residual robust std by bin (median true range: std, m): {bins}",
             "Load with: ssavlad mrclam DATASET_DIR --config THIS_FILE --out OUT.json"]
    print("\n".join(lines[2:4]))
    if args.out:
        try:  # a degenerate fit (e.g. every bearing residual equal: sigma_bearing 0) fails the checks
            slam = dataclasses.replace(cfg.slam, sigma_range=sr, sigma_range_per_m=srm, sigma_bearing=sb)
            dataclasses.replace(cfg, slam=slam)
        except ValueError as e:
            raise ConfigError(f"calibrate-sightings: the fitted noise is unusable: {e}") from None
        out = to_plain(dataclasses.replace(cfg, slam=slam))
        text = "".join(f"# {h}\n" for h in lines) + yaml.safe_dump(out, sort_keys=False)
        atomic_write_text(args.out, text)
        print(f"wrote {args.out}")
    return 0
