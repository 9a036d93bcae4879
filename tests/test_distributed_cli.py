"""``ssavlad train-codebook`` under ``torchrun`` (2 gloo ranks on one machine) writes the codebook one
process writes with ``--init k-means||``; without it, a user error says what to pass."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cv2
import pytest
import torch
from distributed_jobs import free_port

from ssavlad_torch import threads
from ssavlad_torch.cli import flag_overrides, main
from ssavlad_torch.cli.train_codebook import FLAGS, TrainCodebookConfig, _run_sharded
from ssavlad_torch.codebook import Codebook
from ssavlad_torch.config import ConfigError, load_config
from ssavlad_torch.features import list_images

REPO = Path(__file__).resolve().parents[1]


def _torchrun(args: list[str]) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2",
           "--master-addr", "127.0.0.1", "--master-port", str(free_port()), "-m", "ssavlad_torch.cli", *args]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)


def test_distributed_train_codebook_cli_under_torchrun(corridor_dir, tmp_path) -> None:
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    for p in list_images(corridor_dir / "ref")[:5]:  # links, not copies of the data
        (imgs / p.name).symlink_to(p)
    common = [str(imgs), "-k", "8", "--init", "k-means||", "--workers", "0", "--no-progress"]
    r = _torchrun(["train-codebook", *common, "-o", str(tmp_path / "two.pt")])
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.count("wrote") == 1 and "ranks        2" in r.stdout  # rank 0 reports
    before = torch.get_num_threads(), cv2.getNumThreads(), threads._budget
    try:
        assert main(["--threads", "1", "train-codebook", *common, "-o", str(tmp_path / "one.pt")]) == 0
    finally:  # the thread policy as it was
        torch.set_num_threads(before[0])
        cv2.setNumThreads(before[1])
        threads._budget = before[2]
    two, one = Codebook.load(tmp_path / "two.pt"), Codebook.load(tmp_path / "one.pt")
    torch.testing.assert_close(two.centers, one.centers, rtol=1e-6, atol=1e-5)
    torch.testing.assert_close(two.radii, one.radii, rtol=1e-6, atol=1e-5)
    assert two.counts.tolist() == one.counts.tolist() and two.meta["world_size"] == 2


def test_distributed_train_codebook_cli_names_the_seeding_it_needs(tmp_path) -> None:
    class Two:  # two ranks: the check comes before any collective
        rank, world_size = 0, 2

    args = build_parser_args(["train-codebook", str(tmp_path), "-k", "8", "-o", str(tmp_path / "x.pt")])
    cfg = load_config(TrainCodebookConfig, None, overrides=flag_overrides(args, FLAGS))
    with pytest.raises(ConfigError, match=r"pass --init 'k-means\|\|' \(got init=k-means\+\+"):
        _run_sharded(args, cfg, Two())


def build_parser_args(argv: list[str]):
    from ssavlad_torch.cli import subcommand_parser

    return subcommand_parser(argv[0]).parse_args(argv[1:])
