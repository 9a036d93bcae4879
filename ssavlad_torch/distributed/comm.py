"""The collectives every distributed job uses, and one process group set up from ``torchrun``'s
environment.

A :class:`Comm` is the only thing the jobs see: :data:`LOCAL` (world size 1, every collective the
identity) or :class:`TorchComm` over ``torch.distributed`` (gloo on CPU, nccl on GPU: the same
calls). The single-process code paths (``ssavlad_torch.kmeans``) run through :data:`LOCAL`, so one
process and many run the same arithmetic.

Rows are sharded in rank order: rank r holds the global rows ``[start_r, start_r + n_r)`` with
``start_r = n_0 + ... + n_{r-1}`` (:meth:`Comm.offsets`); shards may be uneven or empty.

>>> LOCAL.offsets(5), LOCAL.all_gather_rows(torch.arange(3)).tolist()
((0, 5), [0, 1, 2])
"""

from __future__ import annotations

import datetime
import os

import torch

__all__ = ["Comm", "TorchComm", "LOCAL", "init_from_env", "shard_range"]


class Comm:
    """World size 1: every collective returns its input (the single-process path)."""

    rank = 0
    world_size = 1

    def all_reduce_sum(self, t: torch.Tensor) -> torch.Tensor:
        """The element-wise sum of ``t`` over ranks (in place, returned)."""
        return t

    def all_reduce_max(self, t: torch.Tensor) -> torch.Tensor:
        """The element-wise max of ``t`` over ranks (in place, returned)."""
        return t

    def all_gather_rows(self, t: torch.Tensor) -> torch.Tensor:
        """Every rank's (n_r, ...) rows concatenated in rank order (n_r may differ, or be 0)."""
        return t

    def offsets(self, n_local: int) -> tuple[int, int]:
        """This rank's first global row and the total number of rows, for ``n_local`` rows here."""
        return 0, int(n_local)

    def barrier(self) -> None:
        """Wait for every rank."""

    def close(self) -> None:
        """Release the process group (a no-op here)."""


class TorchComm(Comm):
    """Collectives over a ``torch.distributed`` process group (gloo or nccl): the default one, or
    ``group`` (from ``dist.new_group``; this process must belong to it).

    Tensors stay on their device; with nccl they must be on this rank's GPU.
    """

    def __init__(self, group: object | None = None) -> None:
        import torch.distributed as dist

        if not dist.is_initialized():
            raise RuntimeError("TorchComm: torch.distributed is not initialised (use init_from_env)")
        self._dist, self._group = dist, group
        self.rank, self.world_size = dist.get_rank(group), dist.get_world_size(group)
        nccl = dist.get_backend() == "nccl"  # nccl moves only GPU tensors
        self._dev = torch.device("cuda", torch.cuda.current_device()) if nccl else torch.device("cpu")

    def all_reduce_sum(self, t: torch.Tensor) -> torch.Tensor:
        self._dist.all_reduce(t, op=self._dist.ReduceOp.SUM, group=self._group)
        return t

    def all_reduce_max(self, t: torch.Tensor) -> torch.Tensor:
        self._dist.all_reduce(t, op=self._dist.ReduceOp.MAX, group=self._group)
        return t

    def _counts(self, n: int, device: torch.device) -> list[int]:
        c = torch.zeros(self.world_size, dtype=torch.long, device=device)
        c[self.rank] = n
        return [int(v) for v in self.all_reduce_sum(c).tolist()]

    def all_gather_rows(self, t: torch.Tensor) -> torch.Tensor:
        if t.dtype == torch.bool:  # not every backend moves bool
            return self.all_gather_rows(t.to(torch.uint8)).bool()
        counts = self._counts(t.shape[0], t.device)
        most = max(counts)
        if most == 0:
            return t
        buf = t.new_zeros((most, *t.shape[1:]))
        buf[: t.shape[0]] = t
        parts = [torch.empty_like(buf) for _ in range(self.world_size)]
        # padded to the longest shard: one call
        self._dist.all_gather(parts, buf.contiguous(), group=self._group)
        return torch.cat([p[:c] for p, c in zip(parts, counts)])

    def offsets(self, n_local: int) -> tuple[int, int]:
        counts = self._counts(int(n_local), self._dev)
        return sum(counts[: self.rank]), sum(counts)

    def barrier(self) -> None:
        self._dist.barrier(group=self._group)

    def close(self) -> None:
        if self._group is None and self._dist.is_initialized():
            self._dist.destroy_process_group()


LOCAL = Comm()


def init_from_env(device: str | torch.device = "cpu", *, timeout_s: float = 600.0) -> Comm:
    """The :class:`Comm` of this process: :data:`LOCAL` unless ``torchrun`` set ``WORLD_SIZE > 1``.

    Under ``torchrun`` it initialises the default process group (once) from ``MASTER_ADDR``,
    ``MASTER_PORT``, ``RANK``, ``WORLD_SIZE``: nccl for a CUDA ``device`` (and selects the GPU
    ``LOCAL_RANK``), gloo otherwise.
    """
    import torch.distributed as dist

    if int(os.environ.get("WORLD_SIZE", "1")) <= 1 and not dist.is_initialized():
        return LOCAL
    cuda = torch.device(device).type == "cuda"
    if cuda:
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    if not dist.is_initialized():
        dist.init_process_group("nccl" if cuda else "gloo", timeout=datetime.timedelta(seconds=timeout_s))
    return TorchComm()


def shard_range(n: int, rank: int, world_size: int) -> tuple[int, int]:
    """The contiguous rows ``[lo, hi)`` of ``n`` that rank ``rank`` of ``world_size`` holds: the
    first ``n % world_size`` ranks get one more (the same split as ``torch.tensor_split``).

    >>> [shard_range(10, r, 3) for r in range(3)]
    [(0, 4), (4, 7), (7, 10)]
    """
    base, extra = divmod(int(n), int(world_size))
    lo = rank * base + min(rank, extra)
    return lo, lo + base + (rank < extra)
