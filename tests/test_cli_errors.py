"""Errors a user can act on (issue 12, part 3): one line and exit 2, -v for the traceback, checks
before any expensive work, every --help option with text and default, quiet progress off a
terminal."""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import ssavlad_torch.cli.train_codebook as tc
from ssavlad_torch.cli import COMMANDS, main, show_progress, subcommand_parser
from ssavlad_torch.codebook import train_codebook
from ssavlad_torch.features import SIFTConfig
from ssavlad_torch.features.folder import FeatureSet

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", list(COMMANDS))
def test_every_help_option_has_text_and_its_default(name: str) -> None:
    p = subcommand_parser(name)
    for a in p._actions:
        if isinstance(a, argparse._HelpAction):
            continue
        flag = "/".join(a.option_strings) or a.dest
        assert a.help and a.help.strip(), f"{name} {flag}: no help text"
        assert "default" in a.help or "required" in a.help or (a.required and not a.option_strings), \
            f"{name} {flag}: help does not say its default: {a.help!r}"


def test_top_level_options_say_their_default() -> None:
    from ssavlad_torch.cli import build_parser

    for a in build_parser()._actions:
        if a.option_strings and not isinstance(a, (argparse._HelpAction, argparse._SubParsersAction)):
            assert a.help and "default" in a.help, a.option_strings


def test_mrclam_has_no_progress_like_the_others() -> None:
    for name in ("mrclam", "eval", "train-codebook", "fit-pca", "make-world"):
        assert subcommand_parser(name).parse_args(
            ["x"] * (name in ("train-codebook", "fit-pca")) + ["--no-progress"]
            + {"eval": ["--config", "c", "--out", "o"], "train-codebook": ["-o", "c.pt"],
               "fit-pca": ["--codebook", "c", "-o", "e"], "make-world": ["--config", "c", "--out", "o"]}
            .get(name, [])).no_progress


def test_no_progress_bars_when_stderr_is_not_a_terminal() -> None:
    # under pytest stderr is captured (not a terminal): no bars even without --no-progress
    assert show_progress(argparse.Namespace(no_progress=False)) is False


def test_verbose_shows_the_traceback_of_a_user_error(tmp_path: Path, capsys) -> None:
    args = ["eval", "--config", str(REPO / "configs" / "quick.yaml"), "--out", str(tmp_path / "r"),
            "--set", "filter.wsn.window=abc"]
    assert main(args) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert main(["-v"] + args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0].startswith("Traceback") and "filter.wsn.window: expected a number" in err[-1]


def _no_sift(*a, **k):
    raise AssertionError("SIFT ran before the arguments were checked")


def test_cuda_without_cuda_is_an_early_clear_error(tmp_path: Path, capsys, monkeypatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(tc, "extract_folder", _no_sift)
    (tmp_path / "im").mkdir()
    rc = main(["train-codebook", str(tmp_path / "im"), "-o", str(tmp_path / "c.pt"), "--device", "cuda"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--device cuda: CUDA is not available" in err[0], err


def test_k_zero_is_refused_before_sift(tmp_path: Path, capsys, monkeypatch) -> None:
    monkeypatch.setattr(tc, "extract_folder", _no_sift)
    rc = main(["train-codebook", str(tmp_path), "-o", str(tmp_path / "c.pt"), "-k", "0"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "kmeans.k (-k): expected a positive number" in err[0], err


def test_images_without_keypoints_say_so(tmp_path: Path, capsys) -> None:
    (tmp_path / "im").mkdir()
    cv2.imwrite(str(tmp_path / "im" / "tiny.png"), np.zeros((1, 1), np.uint8))  # a 1x1 image
    rc = main(["train-codebook", str(tmp_path / "im"), "-o", str(tmp_path / "c.pt"), "-k", "2",
               "--no-progress", "--workers", "1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert "no keypoints in any of the 1 images read" in err[0]  # not "need at least 8 descriptors, got 0"
    assert not (tmp_path / "c.pt").exists()


def test_degenerate_radii_warn() -> None:
    x = torch.randn(6, 8, generator=torch.Generator().manual_seed(0))
    with pytest.warns(UserWarning, match=r"codebook: 6 of 6 centers have radius 0"):
        train_codebook(x, 6)  # k == number of descriptors: every radius is 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        train_codebook(torch.randn(200, 8, generator=torch.Generator().manual_seed(0)), 4)


def test_featureset_prints_in_one_short_line() -> None:
    fs = FeatureSet([f"im{i}.png" for i in range(777)], [np.zeros((5, 128), np.float32)] * 776
                    + [np.zeros((0, 128), np.float32)], SIFTConfig())
    text = repr(fs)
    assert "\n" not in text and len(text) < 200, text
    assert "images=777, descriptors=3880, empty=1" in text
