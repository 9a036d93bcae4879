"""The ``ssavlad`` command line: one subcommand per job, each a thin argparse layer over one package
call. Subcommands live in their own modules (``add_arguments(parser)`` + ``run(args) -> int``) and
are imported only when used, so ``ssavlad --help`` is instant.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import sys
import traceback
from typing import Sequence

from ..config import ConfigError
from ..datasets._csv import DatasetFormatError

# Errors in what the user gave (a config, a data file, a path): reported in one line.
UserError = (ConfigError, DatasetFormatError, FileNotFoundError)

# subcommand -> (module under ssavlad_torch.cli, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "train-codebook": ("train_codebook", "extract SIFT from an image folder and train a k-means codebook"),
    "fit-pca": ("fit_pca", "fit the PCA ('dimension length') of an encoder on training images"),
    "make-world": ("make_world", "generate a synthetic indoor world dataset from a YAML config"),
    "mrclam": ("mrclam", "run the EKF / WSN-centroid variants on an MRCLAM dataset folder"),
    "eval": ("eval", "run an evaluation sweep from a YAML config (Table 1, Figs 1-4)"),
    "build-map": ("build_map", "build a map file (codebook, encoder, posed keyframes) from images + poses"),
    "localize": ("localize", "localize query images against a map, with optional odometry and radio"),
}


def add_config_arguments(p: argparse.ArgumentParser, *, what: str, required: bool = False) -> None:
    """``--config FILE`` and repeatable ``--set KEY=VALUE`` (every subcommand has both)."""
    p.add_argument("--config", required=required,
                   help=f"{what} YAML; relative paths in it resolve against its folder"
                        + (" (required)" if required else " (default: none, the built-in defaults)"))
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value (repeatable; YAML values; dotted keys into sections, "
                        "list items by index, e.g. --set datasets.0.path=/data/corridor; default: none)")


def show_progress(args: argparse.Namespace) -> bool:
    """Progress bars unless ``--no-progress``, and only on a terminal: a log file or a pipe gets no
    carriage-return noise."""
    return not getattr(args, "no_progress", False) and sys.stderr.isatty()


def check_device(device: str) -> str:
    """``device`` if torch can use it, else a :class:`ConfigError` saying why (before any work: a
    missing CUDA would otherwise fail deep inside, after SIFT)."""
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise ConfigError(f"--device {device!r}: not a torch device ({e})") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        build = "a CPU-only build" if torch.version.cuda is None else f"built for CUDA {torch.version.cuda}"
        raise ConfigError(f"--device {device}: CUDA is not available (torch {torch.__version__}, {build}); "
                          "use --device cpu")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ConfigError(f"--device {device}: only {torch.cuda.device_count()} CUDA device(s)")
    return device


def flag_overrides(args: argparse.Namespace, flags: dict[str, str]) -> list[str]:
    """``--set`` strings for the command-line flags given (``flags``: attribute -> config key),
    followed by the user's own ``--set`` (which win)."""
    out = []
    for attr, key in flags.items():
        v = getattr(args, attr, None)
        if v is not None:
            out.append(f"{key}={json.dumps(v)}")
    return out + list(args.overrides)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ssavlad",
        description="Indoor robot localization: SSA-VLAD retrieval + WSN centroid + batched EKF.",
    )
    p.add_argument("-v", "--verbose", action="count", default=0,
                   help="more logging, and a traceback with an error (-vv: debug; default: off)")
    p.add_argument("--threads", type=int, default=None, metavar="N",
                   help="cores this run may use: torch N-1 threads, OpenCV 1, N SIFT workers "
                        "(docs/benchmarks.md; default: $SSAVLAD_THREADS, else all cores)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_) in COMMANDS.items():
        sub.add_parser(name, help=help_, add_help=False)
    return p


def subcommand_parser(name: str, verbose: int = 0) -> argparse.ArgumentParser:
    """The parser of subcommand ``name`` (its module imported); every option's help shows its
    default."""
    mod = importlib.import_module(f"ssavlad_torch.cli.{COMMANDS[name][0]}")
    sub = argparse.ArgumentParser(prog=f"ssavlad {name}", description=COMMANDS[name][1])
    sub.add_argument("-v", "--verbose", action="count", default=verbose,
                     help="more logging, and a traceback with an error (-vv: debug; default: off)")
    mod.add_arguments(sub)
    return sub


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    top = build_parser()
    # Parse only the global part first, so a subcommand's module is imported only when it runs.
    cmd_at = next((i for i, a in enumerate(argv) if a in COMMANDS), None)
    if cmd_at is None:
        top.parse_args(argv)  # handles --help / errors
        top.print_help()
        return 2
    glob = top.parse_args(argv[:cmd_at])
    name = argv[cmd_at]
    try:  # the one thread policy, before any work (ssavlad_torch.threads)
        from ..threads import apply_thread_policy

        apply_thread_policy(glob.threads)
    except ValueError as e:
        print(f"ssavlad: error: {e}", file=sys.stderr)
        return 2
    mod = importlib.import_module(f"ssavlad_torch.cli.{COMMANDS[name][0]}")
    sub = subcommand_parser(name, glob.verbose)
    args = sub.parse_args(argv[cmd_at + 1 :])
    # Default: this package's INFO messages, other libraries' warnings; -v: everything at INFO;
    # -vv: DEBUG.
    v = int(args.verbose)
    logging.basicConfig(level=logging.WARNING if v == 0 else logging.INFO if v == 1 else logging.DEBUG,
                        format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("ssavlad_torch").setLevel(logging.INFO if v <= 1 else logging.DEBUG)
    try:
        return int(mod.run(args) or 0)
    except UserError as e:  # a user's mistake: one line naming the culprit; -v adds the traceback
        if v:
            traceback.print_exc(file=sys.stderr)
        print(f"ssavlad {name}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
