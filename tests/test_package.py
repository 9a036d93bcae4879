"""The package surface: every public name imports, every CLI subcommand answers --help."""

from __future__ import annotations

import importlib
import re
import subprocess
import sys
from pathlib import Path

import pytest

import ssavlad_torch
from ssavlad_torch.cli import COMMANDS, main

REPO = Path(__file__).resolve().parents[1]


def test_every_public_name_imports() -> None:
    for name in ssavlad_torch.__all__:
        assert getattr(ssavlad_torch, name) is not None, name
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        ssavlad_torch.nope  # noqa: B018


def _doc_table(text: str, after: str) -> dict[str, set[str]]:
    """The first ``| `module` | `name`, ... |`` table after the line starting with ``after``."""
    rows: dict[str, set[str]] = {}
    lines = text[text.index("\n" + after) + 1:].splitlines()[1:]
    for line in lines[next(i for i, s in enumerate(lines) if s.startswith("|")):]:
        if not line.startswith("|"):
            break
        cells = line.split("|")
        if cells[1].strip().startswith("`"):
            rows[cells[1].strip(" `")] = set(re.findall(r"`(\w+)`", cells[2]))
    return rows


def test_architecture_lists_the_public_names() -> None:
    """docs/architecture.md's two tables of public names are those of the code: the first is
    ``_LAZY`` by module, the second's names import from their modules and are not in ``_LAZY``."""
    text = (REPO / "docs" / "architecture.md").read_text()
    lazy: dict[str, set[str]] = {}
    for name, module in ssavlad_torch._LAZY.items():
        lazy.setdefault(module, set()).add(name)
    assert _doc_table(text, "`_LAZY` holds, by module") == lazy
    others = _doc_table(text, "Public too, imported from their modules")
    assert others
    for module, names in others.items():
        mod = importlib.import_module(f"ssavlad_torch.{module}")
        for name in names:
            assert hasattr(mod, name) and name not in ssavlad_torch._LAZY, (module, name)


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_cli_help(command: str, capsys) -> None:
    with pytest.raises(SystemExit) as e:
        main([command, "--help"])
    assert e.value.code == 0
    assert f"ssavlad {command}" in capsys.readouterr().out


def test_script_shims_run_from_the_repo_root() -> None:
    for args in (["training/train_codebook.py", "--help"], ["-m", "eval.mrclam", "--help"],
                 ["-m", "eval.sweep", "--help"]):
        out = subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True,
                             check=True).stdout
        assert "usage:" in out


_RUN_AS_SCRIPTS = """
import contextlib, io, runpy, sys
bad = []
for path in sys.argv[1:]:
    sys.path[0] = path.rsplit("/", 1)[0]  # what `python eval/x.py` puts first
    sys.argv = [path, "--help"]
    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out):
            runpy.run_path(path, run_name="__main__")
    except SystemExit as e:
        if e.code not in (0, None) or "usage:" not in out.getvalue():
            bad.append(f"{path}: exit {e.code}")
    except Exception as e:  # an import that works only with the repo on PYTHONPATH
        bad.append(f"{path}: {type(e).__name__}: {e}")
print("\\n".join(bad))
"""


def test_every_eval_script_answers_help_when_run_as_a_script() -> None:
    """``python eval/bench_x.py --help`` as docs/benchmarks.md writes it: not only ``python -m``.
    One interpreter runs them all (each alone would import torch again)."""
    scripts = sorted(str(p.relative_to(REPO)) for p in (REPO / "eval").glob("*.py")
                     if "argparse" in p.read_text())
    assert len(scripts) > 10
    env = {k: v for k, v in __import__("os").environ.items() if k != "PYTHONPATH"}
    out = subprocess.run([sys.executable, "-c", _RUN_AS_SCRIPTS, *scripts], cwd=REPO, env=env,
                         capture_output=True, text=True, check=True).stdout
    assert out.strip() == "", out


def test_fit_pca_cli_and_encoder_file(corridor_dir: Path, tmp_path: Path, capsys) -> None:
    import torch

    from ssavlad_torch.codebook import Codebook
    from ssavlad_torch.encoders import load_encoder
    from ssavlad_torch.features import extract_folder

    assert main(["train-codebook", str(corridor_dir / "ref"), "-k", "16", "-o", str(tmp_path / "cb.pt"),
                 "--no-progress"]) == 0
    assert main(["fit-pca", str(corridor_dir / "ref"), "--codebook", str(tmp_path / "cb.pt"), "--dim", "32",
                 "-o", str(tmp_path / "enc.pt"), "--no-progress"]) == 0
    assert "variance" in capsys.readouterr().out
    cb = Codebook.load(tmp_path / "cb.pt")
    enc = load_encoder(tmp_path / "enc.pt", cb)
    x, m = extract_folder(sorted((corridor_dir / "query").glob("*.jpg"))[:5], progress=False).padded()
    v = enc(x, m)
    assert v.shape == (5, 32)
    torch.testing.assert_close(v.norm(dim=1), torch.ones(5))
    with pytest.raises(ValueError, match="not this codebook"):
        load_encoder(tmp_path / "enc.pt", Codebook(torch.randn(16, 128)).fit_stats(torch.randn(500, 128)))


def test_thread_policy_sets_every_pool_once(monkeypatch) -> None:
    """One budget drives torch's intra-op pool (N - 1), OpenCV (1) and the SIFT workers (N)."""
    import cv2
    import torch

    import ssavlad_torch.threads as threads

    before = torch.get_num_threads(), cv2.getNumThreads(), threads._budget
    try:
        plan = threads.apply_thread_policy(3)
        assert plan == threads.thread_plan(3)
        assert torch.get_num_threads() == 2 and cv2.getNumThreads() == 1 and threads.cpu_budget() == 3
    finally:
        torch.set_num_threads(before[0])
        cv2.setNumThreads(before[1])
        threads._budget = before[2]  # as it was (monkeypatch would restore the value set above)
    monkeypatch.setattr(threads, "_budget", None)  # no policy applied yet: the environment decides
    monkeypatch.setenv(threads.ENV, "5")
    assert threads.cpu_budget() == 5
    monkeypatch.setenv(threads.ENV, "many")
    with pytest.raises(ValueError, match="SSAVLAD_THREADS: expected a whole number of cores, got 'many'"):
        threads.cpu_budget()
    with pytest.raises(ValueError, match="threads: expected >= 1"):
        threads.thread_plan(0)
