"""Input checks shared by every public function.

Checks raise ``ValueError`` (never ``assert``, which vanishes under ``python -O``) with a message that
names the argument, the expected shape with its bound sizes, and what came::

    >>> import torch
    >>> check_shape(torch.zeros(64, 96), "centers", ("K", "D"), D=128)
    Traceback (most recent call last):
    ...
    ValueError: centers: expected shape (K, D=128), got (64, 96)
"""

from __future__ import annotations

from typing import Any, Sequence

import torch

__all__ = ["check_shape", "check_finite", "check_choice", "as_tensor"]


def check_shape(t: Any, name: str, dims: Sequence[str | int], **bound: int) -> dict[str, int]:
    """Check that ``t`` has ``len(dims)`` dimensions matching ``dims``.

    Args:
        t: a tensor or array (anything with ``.shape``).
        name: the argument's name, used in the message.
        dims: one entry per dimension: an ``int`` (that exact size) or a symbol such as ``"B"``.
            A symbol repeated in ``dims`` must have the same size each time.
        **bound: sizes some symbols must have, e.g. ``D=128``.

    Returns:
        The size of every symbol, e.g. ``{"K": 64, "D": 128}``.
    """
    shape = tuple(getattr(t, "shape", ()))
    want = ", ".join(
        f"{d}={bound[d]}" if isinstance(d, str) and d in bound else str(d) for d in dims
    )
    err = ValueError(f"{name}: expected shape ({want}), got {shape}")
    if not hasattr(t, "shape") or len(shape) != len(dims):
        raise err
    sizes: dict[str, int] = {}
    for d, s in zip(dims, shape):
        if isinstance(d, int):
            if s != d:
                raise err
            continue
        if d in bound and s != bound[d]:
            raise err
        if d in sizes and sizes[d] != s:
            raise err
        sizes[d] = int(s)
    return sizes


def check_finite(t: torch.Tensor, name: str) -> None:
    """Raise if ``t`` holds NaN or inf, saying how many."""
    bad = ~torch.isfinite(t)
    if bool(bad.any()):
        raise ValueError(f"{name}: {int(bad.sum())} of {t.numel()} values are NaN or inf")


def check_choice(value: Any, name: str, choices: Sequence[Any]) -> None:
    """Raise if ``value`` is not one of ``choices``."""
    if value not in choices:
        raise ValueError(f"{name}: expected one of {list(choices)}, got {value!r}")


def as_tensor(
    a: Any, name: str, *, dtype: torch.dtype | None = None, device: torch.device | str | None = None
) -> torch.Tensor:
    """Convert an array-like to a tensor (no copy when possible), naming ``name`` on failure."""
    try:
        t = torch.as_tensor(a)
    except (TypeError, ValueError, RuntimeError) as e:
        raise ValueError(f"{name}: cannot convert {type(a).__name__} to a tensor ({e})") from None
    if dtype is not None or device is not None:
        t = t.to(dtype=dtype or t.dtype, device=device or t.device)
    return t
