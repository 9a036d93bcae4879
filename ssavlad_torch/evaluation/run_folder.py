"""A sweep's run folder, guarded: one writer at a time, one config per folder, no leftovers.

:func:`guarded_run_folder` wraps a sweep (``ssavlad eval``):

- **Lock.** ``.lock`` is created exclusively and holds the writer's PID and host. A second writer
  gets a :class:`RunFolderError` naming that PID. A lock whose PID is no longer running on this
  host (a killed run) is stale: it is reported and taken over.
- **Config.** ``run.json`` records the hash of the config (written when the run starts, so an
  interrupted run is covered too). A different config into the same folder is refused unless
  ``force`` (which also recomputes every unit).
- **Temporaries.** The atomic writers' temporary files (``.NAME.*.tmp``, :mod:`ssavlad_torch._io`)
  and the world generator's temporary folders (``.NAME.tmp-*``, ``.NAME.old-*``) left anywhere
  under the folder (its default ``cache/`` included) by a killed run are removed when the lock is
  taken. A ``cache_dir`` outside the folder is not touched: other runs may be using it.
- **Stale outputs.** After the run, :func:`remove_stale_outputs` deletes the outputs an earlier run
  listed in its manifest that this run did not write (e.g. figures of a dataset no longer in the
  config), and logs any other file it did not write (left alone: it may be the user's).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import socket
from pathlib import Path
from typing import Iterable, Iterator

from .._io import atomic_write_json
from ..config import ConfigError

__all__ = ["RunFolderError", "guarded_run_folder", "remove_stale_outputs", "LOCK_NAME", "RUN_INFO_NAME"]

log = logging.getLogger(__name__)

LOCK_NAME = ".lock"
RUN_INFO_NAME = "run.json"
# Files of the run folder that are its own bookkeeping, never "stale outputs".
_KEEP = {LOCK_NAME, RUN_INFO_NAME, "manifest.json"}
_KEEP_DIRS = {"parts", "cache"}


class RunFolderError(ConfigError):
    """The run folder cannot be used: another run holds it, or it holds a run of another config."""


def _pid_running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def _take_lock(out: Path) -> Path:
    """Create ``out/.lock`` exclusively (PID, host); take over a stale one."""
    lock = out / LOCK_NAME
    me = {"pid": os.getpid(), "host": socket.gethostname()}
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666)
        except FileExistsError:
            try:
                holder = json.loads(lock.read_text())
                pid, host = int(holder["pid"]), str(holder["host"])
            except (OSError, ValueError, KeyError, TypeError):
                pid, host = -1, me["host"]  # unreadable: a writer killed mid-write
            if host != me["host"]:
                raise RunFolderError(f"{out}: locked by PID {pid} on host {host} ({lock}); if that run "
                                     "is gone, delete the lock file") from None
            if pid > 0 and pid != me["pid"] and _pid_running(pid):
                raise RunFolderError(f"{out}: another run (PID {pid}) is writing this folder ({lock})")
            log.warning("%s: stale lock of PID %s (not running); taking it over", out, pid)
            lock.unlink(missing_ok=True)
            continue
        with os.fdopen(fd, "w") as f:
            json.dump(me, f)
        return lock
    raise RunFolderError(f"{out}: could not take the lock {lock}")


def _clean_temporaries(out: Path) -> int:
    """Remove what a killed run left under ``out``: the atomic writers' files (``.NAME.*.tmp``)
    and the world generator's folders (``.NAME.tmp-*``, ``.NAME.old-*``, :mod:`ssavlad_torch.sim`);
    returns how many."""
    n = 0
    for p in out.rglob(".*.tmp"):
        if p.is_file():
            p.unlink(missing_ok=True)
            n += 1
    for pattern in (".*.tmp-*", ".*.old-*"):
        for p in list(out.rglob(pattern)):
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
                n += 1
    if n:
        log.warning("%s: removed %d temporary file(s) left by an interrupted run", out, n)
    return n


def _check_config(out: Path, config_hash: str, force: bool) -> None:
    """Refuse a folder that records another config's hash (unless ``force``); record ours."""
    info = out / RUN_INFO_NAME
    if info.exists() and not force:
        try:
            old = json.loads(info.read_text()).get("config_hash")
        except (OSError, ValueError, AttributeError):
            old = None
        if old is not None and old != config_hash:
            raise RunFolderError(f"{out}: holds a run of another config (hash {old}, this config "
                                 f"{config_hash}); use another --out, or --force to replace it")
    atomic_write_json(info, {"config_hash": config_hash})


@contextlib.contextmanager
def guarded_run_folder(out: str | os.PathLike, config_hash: str, *, force: bool = False) -> Iterator[Path]:
    """Hold ``out`` for one run (see the module docstring); the lock is released on exit, also on
    an exception or SIGINT (a SIGKILL leaves a stale lock, detected by the next run)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    lock = _take_lock(out)
    try:
        _clean_temporaries(out)
        _check_config(out, config_hash, force)
        yield out
    finally:
        lock.unlink(missing_ok=True)


def remove_stale_outputs(out: Path, written: Iterable[str]) -> tuple[list[str], list[str]]:
    """Delete top-level files an earlier manifest of ``out`` listed as outputs that are not in
    ``written`` (this run's outputs, relative paths); log other files this run did not write.

    Call before this run's manifest replaces the old one. Returns (removed, reported).
    """
    written = set(written)
    try:
        previous = set(json.loads((out / "manifest.json").read_text()).get("outputs", []))
    except (OSError, ValueError, AttributeError):
        previous = set()
    removed = []
    for name in sorted(previous - written):
        p = out / name
        if p.is_file() and out.resolve() in p.resolve().parents:
            p.unlink()
            removed.append(name)
    tops = {w.split("/")[0] for w in written}
    reported = [p.name for p in sorted(out.iterdir())
                if p.name not in tops | _KEEP and not (p.is_dir() and p.name in _KEEP_DIRS)]
    if removed:
        log.warning("%s: removed %d output(s) of an earlier run: %s", out, len(removed), ", ".join(removed))
    if reported:
        log.warning("%s: not written by this run (left alone): %s", out, ", ".join(reported))
    return removed, reported
