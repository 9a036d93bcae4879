"""eval/gpu_check.sh: its argument checks, its refusal without CUDA, and (slow) its CPU dry mode."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]

SCRIPT = REPO / "eval" / "gpu_check.sh"
STEPS = ("tests", "roofline", "bench_encode", "bench_ekf", "bench_codebook")


def _run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHON": sys.executable}
    return subprocess.run(["bash", str(SCRIPT), *args], capture_output=True, text=True, env=env,
                          timeout=timeout)


def test_bad_arguments_are_one_line_errors(tmp_path: Path) -> None:
    for args, msg in ((("--device", "tpu"), "--device must be cuda or cpu, got 'tpu'"),
                      (("--fast",), "unknown argument '--fast'")):
        r = _run(*args, "--report", str(tmp_path / "r.txt"))
        assert r.returncode == 2 and msg in r.stderr and len(r.stderr.strip().splitlines()) == 1


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the behaviour without CUDA")
def test_cuda_mode_without_a_gpu_writes_why(tmp_path: Path) -> None:
    report = tmp_path / "r.txt"
    r = _run("--report", str(report))
    assert r.returncode == 2
    text = report.read_text()
    assert "CUDA is not available: nothing run" in text and "=== tests" not in text


@pytest.mark.slow
def test_cpu_dry_mode_runs_every_step(tmp_path: Path) -> None:
    report = tmp_path / "r.txt"
    r = _run("--device", "cpu", "--report", str(report), timeout=900)
    text = report.read_text()
    assert r.returncode == 0, text[-3000:]
    summary = text.split("=== summary")[1]
    for s in STEPS:
        assert f"=== {s} (limit" in text
        assert f"{s}: exit status 0" in text and s in summary
