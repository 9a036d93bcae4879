"""Regional ``torch.compile``: one pure function compiled once per process, with an eager fallback.

:func:`compiled` wraps a pure tensor function (no side effects, no host syncs) so that inductor emits
one fused loop for it (a C++/OpenMP loop on CPU, a Triton kernel on CUDA), while the code around it
(GEMMs, chunking, checks) stays eager. The dims listed in ``dynamic`` are marked dynamic on every
call, so a smaller last chunk reuses the kernel instead of compiling a new one per size.
``dynamic=False`` compiles with static shapes instead: one kernel per input shape, compiled on the
first call with that shape (the EKF's kernels, one per batch size: a symbolic batch size ran 2.5x
slower at B = 1e5, ``eval/bench_ekf.py --kernel-variants``, docs/benchmarks.md). torch caches at
most ``torch._dynamo.config.recompile_limit`` shapes per function; beyond that torch runs it eagerly
(same results) and warns.

Where compiling fails (no C++ compiler, no Triton, an unsupported backend) one warning is logged per
function, :data:`FALLBACKS` counts it, and the function runs eagerly from then on, with the same
results up to float rounding. An error that is not about compiling is raised again by the eager call.

>>> double = compiled(torch.square, dynamic={0: (0,)})   # compiles on its first call
>>> double is compiled(torch.square, dynamic={0: (0,)})  # one runner per function and dims
True
>>> double is compiled(torch.square, dynamic=False)      # static shapes: a runner of its own
False
"""

from __future__ import annotations

import logging
from collections import Counter
from typing import Callable, Literal, Mapping, Sequence

import torch

__all__ = ["compiled", "FALLBACKS", "recompiles"]

logger = logging.getLogger(__name__)

# (function, dynamic dims or "static", fullgraph) -> its runner;
# FALLBACKS: function name -> times compiling it failed
_RUNNERS: dict[tuple[Callable, tuple | str, bool], Callable] = {}
FALLBACKS: Counter[str] = Counter()


def recompiles() -> int:
    """Frames dynamo compiled so far in this process (``torch._dynamo`` counters): a recompile of a
    regional kernel (e.g. per chunk size) shows up as a rise by more than one per kernel."""
    from torch._dynamo.utils import counters

    return int(counters["stats"]["unique_graphs"])


def compiled(fn: Callable, *, dynamic: Mapping[int, Sequence[int]] | Literal[False] | None = None,
             fullgraph: bool = True) -> Callable:
    """``fn`` under ``torch.compile`` (inductor), built once per process, ``dynamic`` and ``fullgraph``.

    ``dynamic``: {argument position: dims}, marked dynamic before every call (one kernel for every
    chunk size; every argument sharing such a size must be listed, or dynamo specialises it);
    other sizes stay static (e.g. K). ``False``: every shape static (``torch.compile(dynamic=False)``,
    one kernel per shape); ``None``: torch's default. ``fullgraph``: a graph break is a compile
    failure (so the eager fallback) instead of a split graph; it costs about 10 us a call on CPU, so
    a function called once per short step (the EKF's kernels) is compiled with ``fullgraph=False``.
    If compiling fails the failure is logged once, counted in :data:`FALLBACKS`, and ``fn`` runs
    eagerly from then on.
    """
    if torch.compiler.is_compiling():  # called while a whole graph is traced: inline fn
        return fn
    static = dynamic is False
    dyn = () if static or dynamic is None else tuple(sorted((int(a), tuple(d)) for a, d in dynamic.items()))
    key = (fn, "static" if static else dyn, bool(fullgraph))
    if key not in _RUNNERS:
        compiled_fn = torch.compile(fn, fullgraph=bool(fullgraph), **({"dynamic": False} if static else {}))
        state = {"eager": False}

        def run(*args):
            if state["eager"]:
                return fn(*args)
            for a, dims in dyn:
                for d in dims:
                    if args[a].shape[d] > 1:  # sizes 0 and 1 are always specialised by dynamo
                        torch._dynamo.mark_dynamic(args[a], d)
            try:
                return compiled_fn(*args)
            except Exception as e:  # noqa: BLE001 - any compile-stack failure means: run eagerly
                name = getattr(fn, "__name__", repr(fn))
                logger.warning("torch.compile failed for %s (%s: %s); running eagerly", name,
                               type(e).__name__, str(e).splitlines()[0] if str(e) else "")
                FALLBACKS[name] += 1
                state["eager"] = True
                return fn(*args)

        _RUNNERS[key] = run
    return _RUNNERS[key]
