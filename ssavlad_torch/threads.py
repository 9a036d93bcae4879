"""The one thread policy: how many cores each kind of parallelism may use, set once at the entry
point (``ssavlad`` applies it before any work; library users call :func:`apply_thread_policy`).

Every pool here would otherwise assume that every core is its own: torch's intra-op OpenMP pool,
OpenCV's pool, and the DataLoader worker processes that extract SIFT. On a shared machine such
pools collapse rather than slow down: OpenMP threads spin at each barrier waiting for the one whose
core is busy. Measured on the 2-core development machine (docs/benchmarks.md, "Threads"), the quick
sweep took 2.9x its idle time with one other busy core under the old defaults.

The policy, for a budget of N cores (``--threads N``, else ``$SSAVLAD_THREADS``, else the cores
this process may run on):

- torch intra-op threads: N - 1, at least 1 (one core is left to the rest of the machine, so a
  busy neighbour does not stall every barrier); inter-op threads: 1 (no concurrent ops are issued);
- OpenCV threads in this process: 1 (SIFT of a folder is parallel over images, not within one);
- SIFT DataLoader workers: N processes, each with one torch thread and one OpenCV thread.

>>> thread_plan(2)
{'budget': 2, 'torch_threads': 1, 'interop_threads': 1, 'opencv_threads': 1, 'workers': 2}
>>> thread_plan(16)["torch_threads"]
15
"""

from __future__ import annotations

import os

__all__ = ["apply_thread_policy", "thread_plan", "cpu_budget", "ENV"]

ENV = "SSAVLAD_THREADS"
_budget: int | None = None


def _available() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def cpu_budget() -> int:
    """The cores this process may use: the applied policy's budget, else ``$SSAVLAD_THREADS``,
    else the cores it may run on."""
    if _budget is not None:
        return _budget
    env = os.environ.get(ENV)
    if env:
        try:
            n = int(env)
        except ValueError:
            raise ValueError(f"${ENV}: expected a whole number of cores, got {env!r}") from None
        if n >= 1:
            return n
        raise ValueError(f"${ENV}: expected >= 1, got {n}")
    return _available()


def thread_plan(budget: int) -> dict[str, int]:
    """The thread counts of the policy for a budget of ``budget`` cores (see the module docstring)."""
    if budget < 1:
        raise ValueError(f"threads: expected >= 1, got {budget}")
    return {"budget": budget, "torch_threads": max(1, budget - 1), "interop_threads": 1, "opencv_threads": 1,
            "workers": budget}


def apply_thread_policy(threads: int | None = None) -> dict[str, int]:
    """Set torch's and OpenCV's thread counts for a budget of ``threads`` cores (default:
    :func:`cpu_budget`); returns what was set. SIFT extraction then uses ``budget`` workers."""
    import cv2
    import torch

    global _budget
    plan = thread_plan(threads if threads is not None else cpu_budget())
    _budget = plan["budget"]
    torch.set_num_threads(plan["torch_threads"])
    try:
        torch.set_num_interop_threads(plan["interop_threads"])
    except RuntimeError:  # already set, or inter-op work already ran: keep what is there
        pass
    cv2.setNumThreads(plan["opencv_threads"])
    return plan
