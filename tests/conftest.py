"""Shared fixtures: device/dtype options, the shared real data, slow-test gating."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path:
    """``../shared/data`` beside the checkout (CI has it too), or ``$SSAVLAD_SHARED_DATA``."""
    env = os.environ.get("SSAVLAD_SHARED_DATA")
    return Path(env) if env else (REPO.parent / "shared" / "data")


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--device", default="cpu", help="torch device for device-parametrised tests")
    parser.addoption("--runslow", action="store_true", help="also run tests marked slow")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "on_device: uses the --device fixture (set automatically; "
                                       "eval/gpu_check.sh runs -m on_device --device cuda)")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    skip = None if config.getoption("--runslow") else pytest.mark.skip(reason="slow: run with --runslow")
    for item in items:
        if "device" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.on_device)
        if skip is not None and "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def device(request: pytest.FixtureRequest) -> torch.device:
    d = torch.device(request.config.getoption("--device"))
    if d.type == "cuda" and not torch.cuda.is_available():
        pytest.fail("--device cuda given but CUDA is not available")
    return d


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real datasets. Missing data is a failure, not a skip: these tests must run in CI."""
    p = shared_data_dir()
    if not (p / "corridor").is_dir() or not (p / "mrclam").is_dir():
        pytest.fail(f"shared real data not found at {p} (set SSAVLAD_SHARED_DATA)")
    return p


@pytest.fixture(scope="session")
def corridor_dir(shared_data: Path) -> Path:
    return shared_data / "corridor"


@pytest.fixture(scope="session")
def mrclam_dir(shared_data: Path) -> Path:
    return shared_data / "mrclam" / "Dataset6"


@pytest.fixture
def broken_compile(monkeypatch: pytest.MonkeyPatch):
    """``ssavlad_torch.compiling`` with a ``torch.compile`` whose result raises (no C++ compiler),
    no runners yet and fresh :data:`~ssavlad_torch.compiling.FALLBACKS`: the eager fallback's case."""
    from collections import Counter

    import ssavlad_torch.compiling as compiling

    def broken(fn, **kwargs):
        def run(*args):
            raise RuntimeError("no C++ compiler")
        return run

    monkeypatch.setattr(compiling.torch, "compile", broken)
    monkeypatch.setattr(compiling, "_RUNNERS", {})
    monkeypatch.setattr(compiling, "FALLBACKS", Counter())
    return compiling
