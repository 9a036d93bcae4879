"""Pose-only kernels on batch-last storage: ``x`` (3, B), ``P`` (3, 3, B).

Every small product, the Cholesky factor and the triangular solves are written out entry by entry
(:mod:`._smallmat`): each operation is one vectorised pass over the B trajectories, several times
faster on CPU than batched BLAS/LAPACK on 3x3 matrices. The kernels are pure functions of tensors
with no host syncs, so that ``torch.compile`` (:func:`ssavlad_torch.compiling.compiled`, static
shapes) fuses each into one loop over the batch. Trajectories are selected entry by entry
(``torch.where``), never by indexing.

The second argument of ``model.h`` / ``model.jacobian`` is ``aux``: the landmark index of a
landmark model, or the per-event input of any other model (None if it takes none).
"""

from __future__ import annotations

import torch

from ..geometry import POSE_DIM, wrap_angle
from . import _smallmat as sm
from .motion_adapter import transition_grids

__all__ = ["to_batch_last", "predict", "update", "fused_update", "predict_fused_update"]


def to_batch_last(a: torch.Tensor) -> torch.Tensor:
    """The same (B, k) values, stored batch-last (a view of a contiguous (k, B) tensor); ``a``
    itself if it is stored so already. Built by stacking its columns: a transposing copy
    (``a.T.contiguous()``) took 4x as long on CPU (660 against 150 us at B = 1e5, k = 2)."""
    if a.T.is_contiguous():
        return a
    return torch.stack(a.unbind(1)).T


def _symmetric(up: sm.Grid, n: int, like: torch.Tensor) -> torch.Tensor:
    """(B, n, n) batch-last from the upper triangle of a grid, mirrored: exactly symmetric."""
    return sm.batch_matrix([[up[min(i, j)][max(i, j)] for j in range(n)] for i in range(n)], like)


def _grid(P: torch.Tensor | sm.Grid) -> sm.Grid:
    """The entries of a batch-last (n, n, B) covariance (a grid is passed through)."""
    return P if isinstance(P, list) else [list(r.unbind(0)) for r in P.unbind(0)]


def _predict_grids(motion, x: torch.Tensor, P: torch.Tensor, u: torch.Tensor, Q_add: torch.Tensor | None,
                   mask: torch.Tensor | None) -> tuple[list, sm.Grid]:
    """:func:`predict`'s new pose (three (B,) entries) and the upper triangle of its new covariance."""
    pose, Fe, Qe = transition_grids(motion, x.T, u)
    if Q_add is not None:
        Qa = sm.entries(Q_add)
        Qe = [[sm.add(Qe[i][j], Qa[i][j]) for j in range(POSE_DIM)] for i in range(POSE_DIM)]
    Pe = _grid(P)
    FPFt = sm.mm_sym(sm.mm(Fe, Pe), sm.transpose(Fe))
    up = [[sm.add(FPFt[i][j], Qe[i][j]) for j in range(POSE_DIM)] for i in range(POSE_DIM)]
    if mask is not None:
        pose = [torch.where(mask, p, x[j]) for j, p in enumerate(pose)]
        up = [[torch.where(mask, up[i][j], Pe[i][j]) if j >= i else 0.0 for j in range(POSE_DIM)]
              for i in range(POSE_DIM)]
    return pose, up


def predict(motion, x: torch.Tensor, P: torch.Tensor, u: torch.Tensor, Q_add: torch.Tensor | None,
            mask: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """Time update (Eq. 12): x (3, B), P (3, 3, B), u (B, k) -> new x (3, B), P (3, 3, B) with
    ``P <- F P F^T + Q (+ Q_add)``.

    Args:
        Q_add: (3, 3) or (B, 3, 3) extra process noise, or None.
        mask: (B,) bool; trajectories where it is False keep their entries.
    """
    pose, up = _predict_grids(motion, x, P, u, Q_add, mask)
    return torch.stack(pose), _symmetric(up, POSE_DIM, x[0]).permute(1, 2, 0)


def _reduce(cols, op):
    acc = cols[0]
    for c in cols[1:]:
        acc = op(acc, c)
    return acc


def _count(cols) -> torch.Tensor:
    """The number of True flags per trajectory (int64), summed column by column."""
    return _reduce([c.long() for c in cols], torch.add)


def _residual(model, aux, xv: torch.Tensor, z: torch.Tensor, present: torch.Tensor, dense: bool):
    """Innovation ``y = z - h(x)`` (B, m), zero on missing components, and the presence weights
    ``a`` (m (B,) tensors of 0/1; None when ``dense``: every component present)."""
    zhat = model.h(xv, aux)
    if dense:
        return model.residual(z, zhat), None
    act = present.to(xv.dtype)
    return model.residual(torch.where(present, z, zhat), zhat) * act, list(act.T.unbind(0))


def _masked_R(R: torch.Tensor, a: list | None, m: int) -> sm.Grid:
    """R's grid; missing components get zero rows/columns and 1 on the diagonal (decoupled)."""
    Re = sm.entries(R)
    if a is None:
        return Re
    return [[Re[i][j] * (a[i] * a[j]) + ((1.0 - a[i]) if i == j else 0.0) for j in range(m)]
            for i in range(m)]


def _project(model, aux, xv: torch.Tensor, Pe: sm.Grid, a: list | None):
    """``H P`` (m x n), ``H P H^T`` (m x m) and ``H``'s grid (None for a selection model, whose
    ``H`` picks state columns: its products are picks)."""
    m, sel = model.dim, model.selection
    if sel is not None:
        HP = [list(Pe[r]) if a is None else [p * a[k] for p in Pe[r]] for k, r in enumerate(sel)]
        HPHt = [[HP[i][c] if a is None else HP[i][c] * a[j] for j, c in enumerate(sel)] for i in range(m)]
        return HP, HPHt, None
    He = sm.entries(model.jacobian(xv, aux))
    if a is not None:
        He = [[h * a[i] for h in row] for i, row in enumerate(He)]
    HP = sm.mm(He, Pe)
    return HP, sm.mm_sym(HP, sm.transpose(He)), He


def _joseph(model, Pe: sm.Grid, HP: sm.Grid, He: sm.Grid | None, Kt: sm.Grid, Re: sm.Grid, a: list | None):
    """Upper triangle of the Joseph form ``(I - KH) P (I - KH)^T + K R K^T`` (Eq. 13), factored
    without forming ``I - KH``: with ``AP = (I - KH) P`` it equals ``AP - (AP H^T - K R) K^T``, for
    any gain K."""
    n, m, sel = len(Pe), len(Kt), model.selection
    AP = [[sm.sub_dot(Pe[i][j], [Kt[r][i] for r in range(m)], [HP[r][j] for r in range(m)]) for j in range(n)]
          for i in range(n)]
    if sel is not None:
        APHt = [[AP[i][c] if a is None else AP[i][c] * a[k] for k, c in enumerate(sel)] for i in range(n)]
    else:
        APHt = sm.mm(AP, sm.transpose(He))
    D = [[sm.sub_dot(APHt[i][c], [Kt[r][i] for r in range(m)], [Re[r][c] for r in range(m)])
          for c in range(m)] for i in range(n)]
    return [[sm.sub_dot(AP[i][j], D[i], [Kt[c][j] for c in range(m)]) if j >= i else 0.0 for j in range(n)]
            for i in range(n)]


def update(model, aux, x: torch.Tensor, P: torch.Tensor, z: torch.Tensor, R: torch.Tensor,
           present: torch.Tensor, dense: bool, thr: torch.Tensor | None, select: bool, want_factors: bool):
    """Measurement update (Eq. 13) in Joseph form on batch-last storage.

    Args:
        model, aux: the observation model and the second argument of its ``h`` / ``jacobian``.
        x, P: (n, B), (n, n, B) state (``P`` may be given as its grid of entries). z: (B, m).
        R: (m, m) or (B, m, m).
        present: (B, m) bool, the components to use; ``dense`` asserts they all are (the masking
            products are skipped).
        thr: gate thresholds indexed by the number of present components, or None.
        select: keep the old entries where the update is not accepted (entry by entry, so a
            compiled kernel stays one pass); else the caller does.

    Returns:
        new x (n, B), new P (n, n, B), innovation (B, m), nis (B,), Cholesky ok (B,), accepted
        (B,), and when ``want_factors`` the innovation covariance S and its factor L as (B, m, m)
        (else None).
    """
    n, m = x.shape[0], model.dim
    xv = x.T
    y, a = _residual(model, aux, xv, z, present, dense)
    ye = list(y.T.unbind(0))
    Re = _masked_R(R, a, m)
    Pe = _grid(P)
    HP, HPHt, He = _project(model, aux, xv, Pe, a)
    S = [[sm.add(HPHt[min(i, j)][max(i, j)], Re[min(i, j)][max(i, j)]) for j in range(m)] for i in range(m)]
    L, inv, ok = sm.cholesky(S)
    Kt = sm.solve_upper_t(L, inv, sm.solve_lower(L, inv, HP))  # m x n: S^-1 H P = K^T
    w = sm.solve_lower(L, inv, [[v] for v in ye])
    nis = w[0][0] * w[0][0]
    for r in range(1, m):
        nis = torch.addcmul(nis, w[r][0], w[r][0])
    cols = present.unbind(-1)  # per-component (B,) flags: no reduction loop in a compiled kernel
    accepted = _reduce(cols, torch.bitwise_or) & ok
    if thr is not None:
        accepted = accepted & (nis <= thr[_count(cols)])
    x_new = [sm.sub_dot(x[j], [Kt[r][j] for r in range(m)], [-v for v in ye]) for j in range(n)]
    x_new[2] = wrap_angle(x_new[2])
    up = _joseph(model, Pe, HP, He, Kt, Re, a)
    if select:
        x_new = [torch.where(accepted, v, x[j]) for j, v in enumerate(x_new)]
        up = [[torch.where(accepted, up[i][j], Pe[i][j]) if j >= i else 0.0 for j in range(n)]
              for i in range(n)]
    S_t = L_t = None
    if want_factors:
        S_t, L_t = sm.batch_matrix(S, x[0]), sm.batch_matrix(L, x[0])
    return torch.stack(x_new), _symmetric(up, n, x[0]).permute(1, 2, 0), y, nis, ok, accepted, S_t, L_t


def fused_update(model, aux, x, P, z, R, mask, thr, nan_count, want_factors: bool):
    """Presence and NaN counting plus :func:`update` in its masked, selecting form: one function
    for compiled execution, with no host syncs.

    Returns:
        new x, new P, the running NaN count; with ``want_factors`` also the innovation, nis, ok,
        presence (B, m), accepted, NaN count of this update, S and L.
    """
    finite = z == z  # not NaN; inductor's CPU code tests isnan lane by lane, a compare is one vector op
    present = finite if mask is None else finite & mask
    n_nan = _count((~finite if mask is None else ~finite & mask).unbind(-1))
    x_new, P_new, y, nis, ok, accepted, S, L = update(model, aux, x, P, z, R, present, False, thr, True,
                                                      want_factors)
    if not want_factors:  # without diagnostics only the state leaves the kernel (less memory traffic)
        return x_new, P_new, nan_count + n_nan
    return x_new, P_new, nan_count + n_nan, y, nis, ok, present, accepted, n_nan, S, L


def predict_fused_update(motion, u, Q_add, model, aux, x, P, z, R, mask, thr, nan_count, want_factors: bool):
    """:func:`predict` (no trajectory mask) then :func:`fused_update`, as one function: compiled,
    one kernel for both (inductor may still store the predicted entries it reads many times).

    Returns:
        What :func:`fused_update` returns.
    """
    pose, up = _predict_grids(motion, x, P, u, Q_add, None)
    # P's entries go to the update as they are: stacking them into a tensor first would make
    # inductor write the predicted covariance out and read it back (a concatenation of 9 inputs)
    Pe = [[up[min(i, j)][max(i, j)] for j in range(POSE_DIM)] for i in range(POSE_DIM)]
    return fused_update(model, aux, torch.stack(pose), Pe, z, R, mask, thr, nan_count,
                        want_factors)
