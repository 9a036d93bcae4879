"""Count the work torch does: GEMM FLOPs and the bytes each operation reads and writes.

:class:`OpCounter` is a ``TorchDispatchMode``: every aten operation run inside it adds

- its FLOPs, for the operations ``torch.utils.flop_counter`` has formulas for (matmuls,
  convolutions, attention: the compute-bound work; elementwise arithmetic is not counted), and
- the bytes of its tensor inputs and outputs (views and allocations excluded): the memory traffic
  of the operations as executed, one pass each, with no credit for cache reuse or fusion.

Work outside torch (OpenCV, faiss, NumPy) is not seen.

>>> import torch
>>> a = torch.ones(64, 32)
>>> with OpCounter() as c:
...     _ = a @ a.T
>>> c.flops, c.bytes  # 2 * 64 * 32 * 64 FLOPs; two 64x32 inputs and a 64x64 output, float32
(262144, 32768)
"""

from __future__ import annotations

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten
from torch.utils.flop_counter import flop_registry

__all__ = ["OpCounter"]

_aten = torch.ops.aten
_NO_TRAFFIC = {_aten.empty, _aten.empty_strided, _aten.empty_like, _aten.new_empty, _aten.new_empty_strided,
               _aten.detach, _aten.lift_fresh, _aten.resize_, _aten._local_scalar_dense}


def _nbytes(ts: list) -> int:
    return sum(t.numel() * t.element_size() for t in ts if isinstance(t, torch.Tensor))


class OpCounter(TorchDispatchMode):
    """Running totals ``flops`` and ``bytes`` of the aten operations dispatched inside it."""

    def __init__(self) -> None:
        super().__init__()
        self.flops = 0
        self.bytes = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        packet = func.overloadpacket
        if func.is_view or packet in _NO_TRAFFIC:
            return out
        self.bytes += _nbytes(tree_flatten((args, kwargs))[0]) + _nbytes(tree_flatten(out)[0])
        if packet in flop_registry:
            self.flops += int(flop_registry[packet](*args, **kwargs, out_val=out))
        return out
