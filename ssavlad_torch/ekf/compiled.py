"""``torch.compile`` of the batch-last kernels, with an eager fallback.

Each kernel is compiled with static shapes (``dynamic=False``): one generated loop per batch size,
compiled on the first call with that size and reused afterwards. torch's default (``dynamic=None``)
recompiles a kernel with a symbolic batch size once a second size is met, and that kernel ran
2.5x slower at B = 1e5 than the static one (and every later size got it); padding B up to a
bucket so that few static kernels serve every size cost more than it saved (the copies into the
padded buffers). Measured with ``eval/bench_ekf.py --orders``, docs/benchmarks.md. torch caches
at most ``torch._dynamo.config.recompile_limit`` sizes per kernel; beyond that torch runs the kernel
eagerly (same results) and warns.

Where compiling fails (no C++ compiler, no Triton, an unsupported backend) the failure is logged once
per kernel and the kernel runs eagerly from then on, with the same results up to rounding.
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
    """``fn`` under ``torch.compile`` with static shapes, built once per process. If compiling fails
    the failure is logged once and ``fn`` runs eagerly from then on; an error that is not about
    compiling is raised again by the eager call."""
    if fn not in _COMPILED:
        compiled_fn = torch.compile(fn, dynamic=False)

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
