"""Unrolled algebra on batches of small matrices, stored batch-last.

A filter over many trajectories spends its time on tiny matrices (3x3 covariances, 2x2 innovation
covariances). Batched LAPACK/BLAS calls pay per matrix, and elementwise passes over a (B, 3, 3)
array stream the whole array each time. Here a small matrix is a nested list (a "grid") of its
entries, each a contiguous (B,) tensor, a 0-dim tensor or a Python number (a structural constant
such as the 0s and 1s of a Jacobian, skipped in products; always ``float``, never ``int``), and
products, the Cholesky factor and the triangular solves are written out entry by entry. Every
operation is one vectorised pass over B contiguous numbers; the loops run over matrix entries,
never over trajectories. Under ``torch.compile`` the whole grid computation fuses into one loop
over the batch.

(B, r, c) tensors built here are stored batch-last, ``(r, c, B)``, so their entries are contiguous.
"""

from __future__ import annotations

from typing import Sequence, Union

import torch

Entry = Union[torch.Tensor, float]
Grid = list[list[Entry]]

__all__ = [
    "Entry",
    "Grid",
    "batch_matrix",
    "entries",
    "transpose",
    "add",
    "mul",
    "sub_dot",
    "mm",
    "mm_sym",
    "cholesky",
    "solve_lower",
    "solve_upper_t",
]


def _is_const(e: Entry, value: float) -> bool:
    # Structural constants are Python floats (a type check, not an ABC isinstance: this is hot).
    return type(e) is float and e == value


def batch_matrix(rows: Sequence[Sequence[Entry]], like: torch.Tensor) -> torch.Tensor:
    """Stack an r x c grid into a (B, r, c) tensor stored batch-last; numbers and 0-dim entries are
    broadcast over the batch. ``like`` is a (B,) tensor giving batch size, dtype and device."""
    flat = []
    for r in rows:
        for e in r:
            if not isinstance(e, torch.Tensor):
                flat.append(torch.full_like(like, float(e)))
            else:
                flat.append(e.expand_as(like))
    return torch.stack(flat, 0).view(len(rows), len(rows[0]), -1).permute(2, 0, 1)


def entries(a: torch.Tensor) -> Grid:
    """The entries of a (B, r, c) tensor as (B,) views (contiguous if stored batch-last), or of an
    (r, c) tensor as 0-dim views shared by every trajectory."""
    if a.ndim == 2:
        return [list(row.unbind(0)) for row in a.unbind(0)]
    return [list(row.unbind(0)) for row in a.permute(1, 2, 0).unbind(0)]


def transpose(a: Grid) -> Grid:
    return [list(col) for col in zip(*a)]


def add(a: Entry, b: Entry) -> Entry:
    if _is_const(a, 0.0):
        return b
    if _is_const(b, 0.0):
        return a
    return a + b


def mul(a: Entry, b: Entry) -> Entry:
    if _is_const(a, 0.0) or _is_const(b, 0.0):
        return 0.0
    if _is_const(a, 1.0):
        return b
    if _is_const(b, 1.0):
        return a
    return a * b


def _dot(p: Sequence[Entry], q: Sequence[Entry]) -> Entry:
    acc: Entry = 0.0
    for a, b in zip(p, q):
        if _is_const(a, 0.0) or _is_const(b, 0.0):
            continue
        if type(acc) is not float and type(a) is not float and type(b) is not float:
            acc = torch.addcmul(acc, a, b)
        else:
            acc = add(acc, mul(a, b))
    return acc


def sub_dot(base: Entry, p: Sequence[Entry], q: Sequence[Entry]) -> Entry:
    """``base - sum_r p[r] q[r]``."""
    acc = base
    for a, b in zip(p, q):
        if _is_const(a, 0.0) or _is_const(b, 0.0):
            continue
        if type(acc) is not float and type(a) is not float and type(b) is not float:
            acc = torch.addcmul(acc, a, b, value=-1.0)
        else:
            acc = acc - mul(a, b)
    return acc


def mm(a: Grid, b: Grid) -> Grid:
    """Matrix product of grids: (r, k) @ (k, c) -> (r, c)."""
    bt = transpose(b)
    return [[_dot(row, col) for col in bt] for row in a]


def mm_sym(a: Grid, b: Grid) -> Grid:
    """``a @ b`` for a product known to be symmetric: the upper triangle is computed and mirrored,
    so the result is exactly symmetric."""
    bt = transpose(b)
    n = len(a)
    out: list[list[Entry]] = [[0.0] * n for _ in range(n)]
    for i in range(n):
        for j in range(i, n):
            out[i][j] = out[j][i] = _dot(a[i], bt[j])
    return out


def cholesky(s: Grid) -> tuple[Grid, Grid, torch.Tensor]:
    """Lower Cholesky factor of the symmetric m x m grid ``s`` (diagonal entries must be tensors).

    Returns:
        ``(L, inv_diag, ok)``: the factor, the reciprocals of its diagonal (as an m x 1 grid), and
        a (B,) success flag. Where a pivot is not positive the flag is False and the pivot is
        replaced by 1 so every entry stays finite (the caller rejects those trajectories).
    """
    m = len(s)
    ok: torch.Tensor | None = None
    L: list[list[Entry]] = [[0.0] * m for _ in range(m)]
    inv: list[list[Entry]] = []
    for j in range(m):
        d = sub_dot(s[j][j], L[j][:j], L[j][:j])
        pos = d > 0
        ok = pos if ok is None else ok & pos
        ljj = torch.sqrt(torch.where(pos, d, torch.ones_like(d)))
        L[j][j] = ljj
        ij = 1.0 / ljj
        inv.append([ij])
        for i in range(j + 1, m):
            L[i][j] = mul(sub_dot(s[i][j], L[i][:j], L[j][:j]), ij)
    return L, inv, ok  # type: ignore[return-value]


def solve_lower(L: Grid, inv: Grid, y: Grid) -> Grid:
    """``L^{-1} y`` by forward substitution; ``y`` is an m x c grid, ``inv`` from :func:`cholesky`."""
    out: list[list[Entry]] = []
    for i in range(len(L)):
        out.append([mul(sub_dot(y[i][c], L[i][:i], [out[j][c] for j in range(i)]), inv[i][0])
                    for c in range(len(y[i]))])
    return out


def solve_upper_t(L: Grid, inv: Grid, w: Grid) -> Grid:
    """``L^{-T} w`` by back substitution (``L`` lower triangular); ``w`` is an m x c grid."""
    m = len(L)
    out: list[list[Entry]] = [[] for _ in range(m)]
    for i in reversed(range(m)):
        below = range(i + 1, m)
        out[i] = [mul(sub_dot(w[i][c], [L[j][i] for j in below], [out[j][c] for j in below]), inv[i][0])
                  for c in range(len(w[i]))]
    return out
