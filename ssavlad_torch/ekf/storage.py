"""The filter state in one of two storage layouts, always read as (B, n) and (B, n, n).

Batch-first storage is ``x`` (B, n), ``P`` (B, n, n); batch-last storage is ``x`` (n, B),
``P`` (n, n, B), so that every state entry is a contiguous (B,) row for the unrolled kernels
(:mod:`.batch_last`). The ``x`` and ``P`` properties give the (B, ...) view of either; the kernels
work on the stored tensors ``_x`` and ``_P`` directly.
"""

from __future__ import annotations

import torch

from .._checks import check_shape

__all__ = ["StateStorage"]


class StateStorage:
    """State ``x`` (B, n) and covariance ``P`` (B, n, n), stored batch-last where ``_batch_last``.

    Assigning ``x`` or ``P`` checks the shape and converts to the stored dtype, device and layout.
    """

    _batch_last: bool = False
    _x: torch.Tensor
    _P: torch.Tensor

    @property
    def x(self) -> torch.Tensor:
        return self._x.T if self._batch_last else self._x

    @x.setter
    def x(self, value: torch.Tensor) -> None:
        value = torch.as_tensor(value)
        if hasattr(self, "_x"):
            check_shape(value, "x", tuple(self.x.shape))
            value = value.to(device=self._x.device, dtype=self._x.dtype)
        self._x = value.T.contiguous() if self._batch_last else value.contiguous()

    @property
    def P(self) -> torch.Tensor:
        return self._P.permute(2, 0, 1) if self._batch_last else self._P

    @P.setter
    def P(self, value: torch.Tensor) -> None:
        value = torch.as_tensor(value)
        if hasattr(self, "_P"):
            check_shape(value, "P", tuple(self.P.shape))
            value = value.to(device=self._P.device, dtype=self._P.dtype)
        self._P = value.permute(1, 2, 0).contiguous() if self._batch_last else value.contiguous()

    @property
    def batch_size(self) -> int:
        return self._x.shape[-1] if self._batch_last else self._x.shape[0]

    @property
    def state_dim(self) -> int:
        return self._x.shape[0] if self._batch_last else self._x.shape[1]

    @property
    def dtype(self) -> torch.dtype:
        return self._x.dtype

    @property
    def device(self) -> torch.device:
        return self._x.device

    def _commit(self, x_new: torch.Tensor, P_new: torch.Tensor, keep: torch.Tensor | None) -> None:
        """Store new storage-layout tensors, keeping the old values where ``keep`` (B,) is False."""
        if keep is not None and not bool(keep.all()):
            if self._batch_last:
                x_new = torch.where(keep, x_new, self._x)
                P_new = torch.where(keep, P_new, self._P)
            else:
                x_new = torch.where(keep[:, None], x_new, self._x)
                P_new = torch.where(keep[:, None, None], P_new, self._P)
        self._x, self._P = x_new, P_new
