"""The batched EKF split over ranks by trajectory (filters over 1e7 trajectories).

Trajectories are independent, so the split needs no communication while filtering: rank r runs
:func:`~ssavlad_torch.fusion.run_filter` over its contiguous block of trajectories
(:func:`~ssavlad_torch.distributed.comm.shard_range`) and the per-trajectory results are gathered
in rank order, i.e. in trajectory order. Random perturbations must carry a per-trajectory seed
(:class:`~ssavlad_torch.fusion.Perturbation` ``seed``) so that a trajectory's draws do not depend
on which others share its batch; then the gathered result equals one process's run.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any, Mapping, Sequence

import torch

from ..fusion.runner import FilterResult, run_filter
from ..fusion.streams import Perturbation, PerturbSpec, Stream
from .comm import LOCAL, Comm, shard_range

__all__ = ["run_filter_sharded", "gather_result"]


def _check_seeded(perturb: Mapping[str, PerturbSpec] | None) -> None:
    for name, spec in (perturb or {}).items():
        specs = [spec] if isinstance(spec, Perturbation) or spec is None else list(spec)
        for p in specs:
            if p is not None and p.seed is None and (p.drop_rate > 0 or p.outlier_rate > 0):
                raise ValueError(f"perturb[{name!r}]: a random perturbation needs a per-trajectory seed "
                                 "(Perturbation.seed) when the trajectories are split over ranks")


def _take_perturb(perturb: Mapping[str, PerturbSpec] | None, lo: int, hi: int) -> dict[str, PerturbSpec]:
    out: dict[str, PerturbSpec] = {}
    for name, spec in (perturb or {}).items():
        out[name] = spec if isinstance(spec, Perturbation) or spec is None else list(spec)[lo:hi]
    return out


def gather_result(res: FilterResult, comm: Comm) -> FilterResult:
    """Every rank's :class:`~ssavlad_torch.fusion.FilterResult` rows, concatenated in rank order
    (``filter`` stays this rank's own :class:`~ssavlad_torch.ekf.BatchedEKF`)."""
    g = comm.all_gather_rows
    opt = lambda t: None if t is None else g(t.contiguous())  # noqa: E731
    return replace(
        res, t=g(res.t), valid=g(res.valid), x=g(res.x), P=opt(res.P),
        nis={k: g(v) for k, v in res.nis.items()}, accepted={k: g(v) for k, v in res.accepted.items()},
        counts={s: {k: g(v) for k, v in c.items()} for s, c in res.counts.items()},
        reacquisitions=g(res.reacquisitions), landmarks=opt(res.landmarks),
        landmark_cov=opt(res.landmark_cov), landmark_initialized=opt(res.landmark_initialized),
    )


def run_filter_sharded(grid: Any, motion: Any, x0: torch.Tensor, P0: torch.Tensor,
                       streams: Sequence[Stream] = (), *, comm: Comm = LOCAL,
                       perturb: Mapping[str, PerturbSpec] | None = None, presharded: bool = False,
                       gather: bool = True, **kw: Any) -> FilterResult:
    """:func:`~ssavlad_torch.fusion.run_filter` with the B trajectories split over ``comm``'s ranks.

    Args:
        grid, motion, x0, P0, streams, perturb, kw: as :func:`~ssavlad_torch.fusion.run_filter`,
            for all B trajectories; with ``presharded``, for this rank's block only (each rank then
            builds just its own inputs: the way for 1e7 trajectories).
        gather: gather the results to every rank (False: this rank's block only).

    Returns:
        The :class:`~ssavlad_torch.fusion.FilterResult` of every trajectory, in order (or of this
        rank's block).
    """
    _check_seeded(perturb)
    if not presharded:
        lo, hi = shard_range(grid.batch_size, comm.rank, comm.world_size)
        idx = torch.arange(lo, hi)
        grid, streams = grid.take(idx), [s.take(idx) for s in streams]
        x0 = torch.as_tensor(x0)[lo:hi]
        P0 = torch.as_tensor(P0)
        P0 = P0[lo:hi] if P0.ndim == 3 else P0
        perturb = _take_perturb(perturb, lo, hi)
    res = run_filter(grid, motion, x0, P0, streams, perturb=perturb, **kw)
    return gather_result(res, comm) if gather else res
