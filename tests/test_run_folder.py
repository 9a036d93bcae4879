"""Run folders cannot be clobbered (issue 12, part 2): lock, config hash, temporaries, stale
outputs, umask."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from ssavlad_torch._io import atomic_write_text
from ssavlad_torch.cli import main as cli_main
from ssavlad_torch.evaluation.run_folder import RunFolderError, guarded_run_folder, remove_stale_outputs

REPO = Path(__file__).resolve().parents[1]


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def _lock(out: Path, pid: int) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / ".lock").write_text(json.dumps({"pid": pid, "host": os.uname().nodename}))


def test_a_second_writer_is_refused_naming_the_holder(tmp_path: Path) -> None:
    with guarded_run_folder(tmp_path / "run", "abc") as out:
        holder = json.loads((out / ".lock").read_text())
        assert holder["pid"] == os.getpid()
    assert not (tmp_path / "run" / ".lock").exists(), "released on exit"
    _lock(tmp_path / "run", os.getppid())  # a live process
    with pytest.raises(RunFolderError, match=f"another run \\(PID {os.getppid()}\\)"):
        with guarded_run_folder(tmp_path / "run", "abc"):
            pass


def test_the_cli_refuses_a_locked_folder_in_one_line_before_any_work(tmp_path: Path, capsys) -> None:
    out = tmp_path / "run"
    _lock(out, os.getppid())
    rc = cli_main(["eval", "--config", str(REPO / "configs" / "quick.yaml"), "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and f"PID {os.getppid()}" in err[0], err
    assert sorted(p.name for p in out.iterdir()) == [".lock"], "nothing computed"


def test_a_stale_lock_is_detected_and_taken_over(tmp_path: Path, caplog) -> None:
    pid = _dead_pid()
    _lock(tmp_path / "run", pid)
    with guarded_run_folder(tmp_path / "run", "abc") as out:
        assert json.loads((out / ".lock").read_text())["pid"] == os.getpid()
    assert f"stale lock of PID {pid}" in caplog.text


def test_a_different_config_is_refused_unless_forced(tmp_path: Path) -> None:
    with guarded_run_folder(tmp_path / "run", "aaa"):
        pass
    with guarded_run_folder(tmp_path / "run", "aaa"):  # the same config resumes
        pass
    with pytest.raises(RunFolderError, match=r"another config \(hash aaa, this config bbb\).*--force"):
        with guarded_run_folder(tmp_path / "run", "bbb"):
            pass
    with guarded_run_folder(tmp_path / "run", "bbb", force=True) as out:
        assert json.loads((out / "run.json").read_text()) == {"config_hash": "bbb"}


def test_temporaries_of_a_killed_run_are_cleaned(tmp_path: Path) -> None:
    out = tmp_path / "run"
    (out / "parts" / "d").mkdir(parents=True)
    left = [out / ".results.csv.abc123.tmp", out / "parts" / "d" / ".K8_seed0.csv.x.tmp"]
    for p in left:
        p.write_text("half")
    (out / "keep.tmp").write_text("not ours")  # not the atomic writers' pattern
    world_tmp = out / "cache" / "worlds" / ".world_small.tmp-ab12cd"  # a killed make-world
    world_tmp.mkdir(parents=True)
    (world_tmp / "frame.png").write_bytes(b"x")
    with guarded_run_folder(out, "abc"):
        assert not any(p.exists() for p in left) and not world_tmp.exists()
    assert (out / "keep.tmp").exists()


def test_outputs_of_an_earlier_run_are_removed_and_others_reported(tmp_path: Path, caplog) -> None:
    out = tmp_path
    for name in ("results.csv", "fig1.png", "cdf_old.png", "notes.txt"):
        (out / name).write_text("x")
    (out / "manifest.json").write_text(json.dumps({"outputs": ["results.csv", "fig1.png", "cdf_old.png"]}))
    removed, reported = remove_stale_outputs(out, ["results.csv", "fig1.png"])
    assert removed == ["cdf_old.png"] and not (out / "cdf_old.png").exists()
    assert reported == ["notes.txt"] and (out / "notes.txt").exists()
    assert "notes.txt" in caplog.text


@pytest.mark.parametrize("umask", [0o022, 0o027])
def test_outputs_respect_the_umask(tmp_path: Path, umask: int) -> None:
    old = os.umask(umask)
    try:
        atomic_write_text(tmp_path / "a.txt", "x")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "a.txt").stat().st_mode) == 0o666 & ~umask  # was 0o600
