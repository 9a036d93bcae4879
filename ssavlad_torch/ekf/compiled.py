"""``torch.compile`` of the batch-last kernels, with an eager fallback.

Each kernel is compiled once per process (and recompiled by torch per new input shape). Where
compiling fails (no C++ compiler, no Triton, an unsupported backend) the failure is logged once per
kernel and the kernel runs eagerly from then on, with the same results up to rounding.
"""

from __future__ import annotations

import logging
from typing import Callable

import torch

__all__ = ["compiled"]

logger = logging.getLogger(__name__)

# kernel -> its compiled runner, or the kernel itself once compiling it has failed
_COMPILED: dict[Callable, Callable] = {}


def compiled(fn: Callable) -> Callable:
    """``fn`` under ``torch.compile``, built once per process. If compiling fails the failure is
    logged once and ``fn`` runs eagerly from then on; an error that is not about compiling is
    raised again by the eager call."""
    if fn not in _COMPILED:
        compiled_fn = torch.compile(fn, dynamic=None)

        def run(*args):
            if _COMPILED.get(fn) is fn:
                return fn(*args)
            try:
                return compiled_fn(*args)
            except Exception as e:  # noqa: BLE001 - any compile-stack failure means: run eagerly
                logger.warning("torch.compile failed for %s (%s: %s); running eagerly",
                               fn.__name__, type(e).__name__, str(e).splitlines()[0] if str(e) else "")
                _COMPILED[fn] = fn
                return fn(*args)

        _COMPILED[fn] = run
    return _COMPILED[fn]
