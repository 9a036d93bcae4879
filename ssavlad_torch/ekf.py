"""Batched extended Kalman filter (Eqs. 8-13) over B trajectories, with an optional EKF-SLAM state.

State ``x`` (B, n) and covariance ``P`` (B, n, n), float64 by default, on any device. The first three
state columns are the robot pose (x, y, theta); in EKF-SLAM mode landmark ``i`` occupies columns
``3 + 2 i`` and ``4 + 2 i`` and is initialised on its first sighting from the inverse observation.

- :meth:`BatchedEKF.predict` (Eq. 12): ``x <- f(x, u)``, ``P <- F P F^T + Q`` on the pose block and
  ``F P`` on the pose-landmark cross terms.
- :meth:`BatchedEKF.update` (Eq. 13): ``S = H P H^T + R``, ``K = P H^T S^{-1}`` by Cholesky solves,
  ``x <- x + K y``, ``P <- (I - K H) P (I - K H)^T + K R K^T`` (Joseph form), then symmetrised.

Missing measurement components (mask False or NaN) are decoupled exactly: their rows of ``H`` and the
residual are zeroed and their block of ``R`` set to the identity, so ``S`` is block diagonal and the
gain for them is zero; the update of the remaining components is the reduced-dimension update. A
trajectory with nothing to update, or whose measurement fails the chi-square gate, keeps its ``x`` and
``P`` bit for bit.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass

import torch

from . import _smallmat as sm
from ._checks import as_tensor, check_choice, check_shape
from .geometry import POSE_DIM, landmark_columns, wrap_angle
from .observation import ObservationModel

__all__ = ["BatchedEKF", "UpdateDiagnostics", "chi2_quantile"]

logger = logging.getLogger(__name__)




@functools.lru_cache(maxsize=256)
def chi2_quantile(p: float, dof: int) -> float:
    """Quantile of the chi-square distribution (the Mahalanobis gate threshold), without scipy.

    Bisection on the CDF ``P(dof/2, q/2)`` (``torch.special.gammainc``, the regularised lower
    incomplete gamma function) in float64, to a relative width of 1e-15.

    Args:
        p: probability in (0, 1), e.g. 0.999.
        dof: degrees of freedom >= 1.
    """
    if not 0.0 < p < 1.0:
        raise ValueError(f"gate: expected a probability in (0, 1), got {p}")
    if int(dof) < 1:
        raise ValueError(f"dof: expected >= 1, got {dof}")
    k = torch.tensor(0.5 * int(dof), dtype=torch.float64)

    def cdf(q: float) -> float:
        return float(torch.special.gammainc(k, torch.tensor(0.5 * q, dtype=torch.float64)))

    lo, hi = 0.0, max(1.0, 2.0 * dof)
    while cdf(hi) < p:
        lo, hi = hi, 2.0 * hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if cdf(mid) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-15 * hi:
            break
    return 0.5 * (lo + hi)


@dataclass
class UpdateDiagnostics:
    """What one :meth:`BatchedEKF.update` saw, per trajectory.

    Attributes:
        innovation: (B, m) residual ``z - h(x)`` (angles wrapped), NaN on missing components.
        S: (B, m, m) innovation covariance over the present components (identity rows elsewhere).
        nis: (B,) normalised innovation squared ``y^T S^{-1} y``; NaN where nothing was present.
        dof: (B,) number of present components.
        active: (B,) a measurement was present (and its landmark initialised, in SLAM mode).
        accepted: (B,) active and within the gate: the state was updated.
        log_likelihood: (B,) ``-0.5 (nis + log det S + dof log 2 pi)``; NaN where not active.
        n_nan: (B,) measurement components that were NaN (counted as missing).
        initialized: (B,) a landmark was initialised from this measurement (SLAM mode).
    """

    innovation: torch.Tensor
    S: torch.Tensor
    nis: torch.Tensor
    dof: torch.Tensor
    active: torch.Tensor
    accepted: torch.Tensor
    log_likelihood: torch.Tensor
    n_nan: torch.Tensor
    initialized: torch.Tensor


def _sym(P: torch.Tensor) -> torch.Tensor:
    return 0.5 * (P + P.transpose(-1, -2))


@functools.lru_cache(maxsize=64)
def _gate_table(gate: float, m: int) -> tuple[float, ...]:
    """Gate thresholds indexed by the number of present components (index 0: nothing present)."""
    return (float("inf"),) + tuple(chi2_quantile(gate, k) for k in range(1, m + 1))


# -- batch-last kernels (pose-only state): pure functions of tensors, no host syncs, so that
# torch.compile can fuse each into one loop over the batch --------------------------------------------


def _motion_terms(motion, xv: torch.Tensor, u: torch.Tensor):
    """Next pose (3 (B,) tensors), F and Q as entry grids, from a motion model."""
    if hasattr(motion, "transition_entries"):
        pose, Fe, _, Qe = motion.transition_entries(xv, u)
        return pose, Fe, Qe
    return list(motion.f(xv, u).unbind(1)), sm.entries(motion.jacobians(xv, u)[0]), sm.entries(motion.noise(xv, u))


def _predict_kernel(motion, x: torch.Tensor, P: torch.Tensor, u: torch.Tensor, Q_add: torch.Tensor | None,
                    mask: torch.Tensor | None):
    """x (3, B), P (3, 3, B), u (B, k) -> new x (3, B), P (3, 3, B): ``F P F^T + Q`` (Eq. 12);
    trajectories where ``mask`` (B,) is False keep their entries (selected entry by entry, so a
    compiled kernel stays one pass)."""
    pose, Fe, Qe = _motion_terms(motion, x.T, u)
    if Q_add is not None:
        Qa = sm.entries(Q_add)
        Qe = [[sm.add(Qe[i][j], Qa[i][j]) for j in range(POSE_DIM)] for i in range(POSE_DIM)]
    Pe = [list(r.unbind(0)) for r in P.unbind(0)]
    FPFt = sm.mm_sym(sm.mm(Fe, Pe), sm.transpose(Fe))
    # Upper triangle of F P F^T + Q, mirrored: exactly symmetric.
    up = [[sm.add(FPFt[i][j], Qe[i][j]) for j in range(POSE_DIM)] for i in range(POSE_DIM)]
    if mask is not None:
        pose = [torch.where(mask, p, x[j]) for j, p in enumerate(pose)]
        up = [[torch.where(mask, up[i][j], Pe[i][j]) if j >= i else 0.0 for j in range(POSE_DIM)]
              for i in range(POSE_DIM)]
    P_new = sm.batch_matrix([[up[min(i, j)][max(i, j)] for j in range(POSE_DIM)] for i in range(POSE_DIM)],
                            x[0]).permute(1, 2, 0)
    return torch.stack(pose), P_new


def _update_kernel(model, landmark, x: torch.Tensor, P: torch.Tensor, z: torch.Tensor, R: torch.Tensor,
                   present: torch.Tensor, dense: bool, thr: torch.Tensor | None, select: bool,
                   want_factors: bool):
    """Joseph update on batch-last storage.

    Args:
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
    zhat = model.h(xv, landmark)
    if dense:
        y = model.residual(z, zhat)
        a = None
    else:
        act = present.to(x.dtype)
        y = model.residual(torch.where(present, z, zhat), zhat) * act
        a = list(act.T.unbind(0))
    ye = list(y.T.unbind(0))
    Re = sm.entries(R)
    if a is not None:  # missing components: zero their R rows/columns and put 1 on the diagonal
        Re = [[Re[i][j] * (a[i] * a[j]) + ((1.0 - a[i]) if i == j else 0.0) for j in range(m)] for i in range(m)]
    Pe = [list(r.unbind(0)) for r in P.unbind(0)]
    sel = model.selection
    if sel is not None:
        # H selects state columns: H P and H P H^T are picks, not products.
        HP = [list(Pe[r]) if a is None else [p * a[k] for p in Pe[r]] for k, r in enumerate(sel)]
        HPHt = [[HP[i][c] if a is None else HP[i][c] * a[j] for j, c in enumerate(sel)] for i in range(m)]
    else:
        He = sm.entries(model.jacobian(xv, landmark))
        if a is not None:
            He = [[h * a[i] for h in row] for i, row in enumerate(He)]
        HP = sm.mm(He, Pe)
        HPHt = sm.mm_sym(HP, sm.transpose(He))
    S = [[sm.add(HPHt[min(i, j)][max(i, j)], Re[min(i, j)][max(i, j)]) for j in range(m)] for i in range(m)]
    L, inv, ok = sm.cholesky(S)
    Kt = sm.solve_upper_t(L, inv, sm.solve_lower(L, inv, HP))  # m x n: S^-1 H P = K^T
    w = sm.solve_lower(L, inv, [[v] for v in ye])
    nis = w[0][0] * w[0][0]
    for r in range(1, m):
        nis = torch.addcmul(nis, w[r][0], w[r][0])
    accepted = present.any(-1) & ok
    if thr is not None:
        accepted = accepted & (nis <= thr[present.sum(-1)])
    x_new = [sm.sub_dot(x[j], [Kt[r][j] for r in range(m)], [-v for v in ye]) for j in range(n)]
    x_new[2] = wrap_angle(x_new[2])
    # Joseph form (I - KH) P (I - KH)^T + K R K^T, factored without forming I - KH:
    # with AP = (I - KH) P it equals AP - (AP H^T - K R) K^T, for any gain K.
    AP = [[sm.sub_dot(Pe[i][j], [Kt[r][i] for r in range(m)], [HP[r][j] for r in range(m)]) for j in range(n)]
          for i in range(n)]
    if sel is not None:
        APHt = [[AP[i][c] if a is None else AP[i][c] * a[k] for k, c in enumerate(sel)] for i in range(n)]
    else:
        APHt = sm.mm(AP, sm.transpose(He))
    D = [[sm.sub_dot(APHt[i][c], [Kt[r][i] for r in range(m)], [Re[r][c] for r in range(m)]) for c in range(m)]
         for i in range(n)]
    up = [[sm.sub_dot(AP[i][j], D[i], [Kt[c][j] for c in range(m)]) if j >= i else 0.0 for j in range(n)]
          for i in range(n)]
    if select:
        x_new = [torch.where(accepted, v, x[j]) for j, v in enumerate(x_new)]
        up = [[torch.where(accepted, up[i][j], Pe[i][j]) if j >= i else 0.0 for j in range(n)] for i in range(n)]
    P_new = sm.batch_matrix([[up[min(i, j)][max(i, j)] for j in range(n)] for i in range(n)], x[0])
    S_t = L_t = None
    if want_factors:
        S_t, L_t = sm.batch_matrix(S, x[0]), sm.batch_matrix(L, x[0])
    return torch.stack(x_new), P_new.permute(1, 2, 0), y, nis, ok, accepted, S_t, L_t


def _batch_last(a: torch.Tensor) -> torch.Tensor:
    """The same (B, k) values, stored batch-last (a view of a contiguous (k, B) tensor)."""
    return a.T.contiguous().T


def _fused_update(model, x, P, z, R, mask, thr, nan_count, want_factors: bool):
    """Presence and NaN counting plus :func:`_update_kernel` in its masked, selecting form: one
    function for compiled execution, with no host syncs."""
    finite = ~torch.isnan(z)
    present = finite if mask is None else finite & mask
    n_nan = (~finite if mask is None else ~finite & mask).sum(-1)
    x_new, P_new, y, nis, ok, accepted, S, L = _update_kernel(model, None, x, P, z, R, present, False, thr, True,
                                                              want_factors)
    if not want_factors:  # without diagnostics only the state leaves the kernel (less memory traffic)
        return x_new, P_new, nan_count + n_nan
    return x_new, P_new, nan_count + n_nan, y, nis, ok, present, accepted, n_nan, S, L


_COMPILED: dict = {}


def _compiled(fn):
    """``fn`` under ``torch.compile``, built once per process. If compiling fails (no C++ compiler,
    no Triton, an unsupported backend) the failure is logged once and ``fn`` runs eagerly from
    then on; an error that is not about compiling is raised again by the eager call."""
    if fn not in _COMPILED:
        compiled = torch.compile(fn, dynamic=None)

        def run(*args):
            if _COMPILED.get(fn) is fn:
                return fn(*args)
            try:
                return compiled(*args)
            except Exception as e:  # noqa: BLE001 - any compile-stack failure means: run eagerly
                logger.warning("torch.compile failed for %s (%s: %s); running eagerly",
                               fn.__name__, type(e).__name__, str(e).splitlines()[0] if str(e) else "")
                _COMPILED[fn] = fn
                return fn(*args)

        _COMPILED[fn] = run
    return _COMPILED[fn]


# Below this batch size the per-operation overhead of the unrolled kernels outweighs their
# per-matrix savings, and the batched-matmul path is faster ("auto" layout).
_BATCH_LAST_MIN_B = 128


class BatchedEKF:
    """Extended Kalman filter over B trajectories at once (Eqs. 10-13).

    Two internal layouts, the same maths. A pose-only filter (n = 3) over many trajectories keeps
    its state batch-last,
    ``(n, B)`` and ``(n, n, B)``, and writes every small product, the Cholesky factor and the
    solves out entry by entry (:mod:`ssavlad_torch._smallmat`): each operation is one vectorised
    pass over the trajectories, several times faster on CPU than batched BLAS/LAPACK on 3x3
    matrices, and with ``compile=True`` each predict/update fuses into one generated loop. A larger
    state (EKF-SLAM) or a small batch is kept batch-first and uses batched matmuls and LAPACK
    Cholesky (fewer, larger operations: less per-call overhead). ``x`` and ``P`` always read as
    (B, n) and (B, n, n) (possibly non-contiguous views).

    Args:
        x0: (B, 3) or (B, n) initial state (pose first). In SLAM mode, (B, 3): the landmark columns
            are appended.
        P0: (B, n0, n0) or (n0, n0) initial covariance of ``x0``.
        num_landmarks: EKF-SLAM mode with this many landmarks (0: off).
        bias_cov: (E, E) or (B, E, E): E zero-mean bias states appended after the landmark
            columns, with this initial covariance (uncorrelated with the rest): e.g. a fix
            source's time-correlated error, evolved by :meth:`markov_step` and added to a fix by
            :class:`~ssavlad_torch.observation.Biased`. None: no bias states.
        dtype: state dtype (float64 default).
        device: state device (default: ``x0``'s).
        compile: fuse the pose-only kernels with ``torch.compile`` (needs a C++ compiler on CPU,
            Triton on CUDA; the first call per shape compiles for seconds). Falls back to eager
            execution, with a warning, where compilation fails.
        layout: ``"auto"`` (batch-last for a pose-only state with B >= 128, else batch-first),
            ``"batch_last"`` or ``"batch_first"``.

    Attributes:
        x: (B, n) state estimate; ``x[:, 2]`` is kept wrapped to (-pi, pi].
        P: (B, n, n) covariance, symmetric.
        initialized: (B, L) which landmarks each trajectory has initialised (SLAM mode; (B, 0) else).
        bias_start: the first bias column (``n - E``).
        nan_components: (B,) running count of NaN measurement components met in updates.
    """

    def __init__(
        self,
        x0: torch.Tensor,
        P0: torch.Tensor,
        *,
        num_landmarks: int = 0,
        bias_cov: torch.Tensor | None = None,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
        compile: bool = False,
        layout: str = "auto",
    ) -> None:
        check_choice(layout, "layout", ("auto", "batch_last", "batch_first"))
        x0 = as_tensor(x0, "x0")
        device = torch.device(device) if device is not None else x0.device
        x0 = x0.to(device=device, dtype=dtype)
        if x0.ndim != 2 or x0.shape[1] < POSE_DIM:
            raise ValueError(f"x0: expected shape (B, n>={POSE_DIM}), got {tuple(x0.shape)}")
        B, n0 = x0.shape
        P0 = as_tensor(P0, "P0", dtype=dtype, device=device)
        if P0.ndim == 2:
            check_shape(P0, "P0", (n0, n0))
            P0 = P0.expand(B, n0, n0)
        else:
            check_shape(P0, "P0", (B, n0, n0))
        if int(num_landmarks) < 0:
            raise ValueError(f"num_landmarks: expected >= 0, got {num_landmarks}")
        if num_landmarks and n0 != POSE_DIM:
            raise ValueError(f"x0: in SLAM mode expected shape (B, {POSE_DIM}), got {tuple(x0.shape)}")
        E = 0
        if bias_cov is not None:
            bias_cov = as_tensor(bias_cov, "bias_cov", dtype=dtype, device=device)
            E = bias_cov.shape[-1]
            if bias_cov.ndim == 2:
                check_shape(bias_cov, "bias_cov", (E, E))
                bias_cov = bias_cov.expand(B, E, E)
            else:
                check_shape(bias_cov, "bias_cov", (B, E, E))
        n = n0 + 2 * int(num_landmarks) + E
        if layout == "batch_last" and n != POSE_DIM:
            raise ValueError(f"layout: 'batch_last' needs a pose-only state (n={POSE_DIM}), got n={n}")
        self._batch_last = n == POSE_DIM and (layout == "batch_last" or (layout == "auto" and B >= _BATCH_LAST_MIN_B))
        self.compile = bool(compile)
        self.num_landmarks = int(num_landmarks)
        x = torch.zeros(B, n, dtype=dtype, device=device)
        x[:, :n0] = x0
        x[:, 2] = wrap_angle(x[:, 2])
        P = torch.zeros(B, n, n, dtype=dtype, device=device)
        P[:, :n0, :n0] = _sym(P0)
        if E:
            P[:, n - E:, n - E:] = _sym(bias_cov)
        self.bias_start = n - E
        self.x, self.P = x, P
        self.initialized = torch.zeros(B, self.num_landmarks, dtype=torch.bool, device=device)
        self.nan_components = torch.zeros(B, dtype=torch.long, device=device)

    # -- state access: always (B, n) / (B, n, n), whatever the storage --------------------------------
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

    def __repr__(self) -> str:
        return (
            f"BatchedEKF(B={self.batch_size}, n={self.state_dim}, num_landmarks={self.num_landmarks}, "
            f"bias_states={self.state_dim - self.bias_start}, "
            f"dtype={self.dtype}, device={self.device}, compile={self.compile})"
        )

    def _kernel(self, fn):
        return _compiled(fn) if self.compile else fn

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

    def add_pose_noise(self, Q: torch.Tensor, mask: torch.Tensor | None = None) -> None:
        """Inflate the pose covariance: ``P[:, :3, :3] += Q`` where ``mask`` (B,) is True.

        Used to re-acquire after a heading loss (the gate keeps rejecting true measurements).

        Args:
            Q: (3, 3) or (B, 3, 3) symmetric positive semi-definite.
            mask: (B,) bool, default all.
        """
        B = self.batch_size
        Q = as_tensor(Q, "Q", dtype=self.dtype, device=self.device)
        if Q.ndim == 2:
            check_shape(Q, "Q", (POSE_DIM, POSE_DIM))
            Q = Q.expand(B, POSE_DIM, POSE_DIM)
        else:
            check_shape(Q, "Q", ("B", POSE_DIM, POSE_DIM), B=B)
        Q = _sym(Q)
        if mask is not None:
            mask = as_tensor(mask, "mask", device=self.device)
            check_shape(mask, "mask", ("B",), B=B)
            Q = Q * mask.to(self.dtype)[:, None, None]
        if self._batch_last:
            self._P = self._P + Q.permute(1, 2, 0)
        else:
            P = self._P.clone()
            P[:, :POSE_DIM, :POSE_DIM] += Q
            self._P = P

    # -- time update ------------------------------------------------------------------------------------
    def predict(
        self, motion, u: torch.Tensor, mask: torch.Tensor | None = None, *, Q_add: torch.Tensor | None = None
    ) -> None:
        """Time update (Eq. 12) with a motion model (e.g. :class:`~ssavlad_torch.motion.DiffDrive`).

        Args:
            motion: provides ``f(x, u) -> (B, 3)``, ``jacobians(x, u) -> (F (B, 3, 3), G (B, 3, k))``
                and ``noise(x, u) -> Q (B, 3, 3)`` (optionally ``transition_entries``, see
                :meth:`~ssavlad_torch.motion.DiffDrive.transition_entries`).
            u: (B, k) inputs (wheel travels for DiffDrive).
            mask: (B,) bool; trajectories where it is False are left untouched.
            Q_add: (B, 3, 3) or (3, 3) extra process noise on the pose (e.g. inflation after a
                heading loss).
        """
        B = self.batch_size
        u = as_tensor(u, "u", dtype=self.dtype, device=self.device)
        if u.ndim != 2 or u.shape[0] != B:
            raise ValueError(f"u: expected shape (B={B}, k), got {tuple(u.shape)}")
        if mask is not None:
            mask = as_tensor(mask, "mask", device=self.device)
            check_shape(mask, "mask", ("B",), B=B)
            mask = mask.bool()
        if Q_add is not None:
            Q_add = as_tensor(Q_add, "Q_add", dtype=self.dtype, device=self.device)
            if Q_add.ndim == 2:
                check_shape(Q_add, "Q_add", (POSE_DIM, POSE_DIM))
            else:
                check_shape(Q_add, "Q_add", ("B", POSE_DIM, POSE_DIM), B=B)
        if self._batch_last:
            # Batch-last inputs keep every load of a compiled loop contiguous (and so vectorised).
            self._x, self._P = self._kernel(_predict_kernel)(
                motion, self._x, self._P, _batch_last(u) if self.compile else u, Q_add, mask)
            return
        x, P = self._x, self._P
        pose, Fe, Qe = _motion_terms(motion, x, u)
        like = x[:, 0]
        F, Q = sm.batch_matrix(Fe, like), sm.batch_matrix(Qe, like)
        if Q_add is not None:
            Q = Q + Q_add
        Ppp = _sym(F @ P[:, :POSE_DIM, :POSE_DIM] @ F.transpose(1, 2) + Q)
        xp = torch.stack(pose, 1)
        if self.state_dim == POSE_DIM:
            x_new, P_new = xp, Ppp
        else:
            cross = F @ P[:, :POSE_DIM, POSE_DIM:]
            top = torch.cat([Ppp, cross], dim=2)
            bottom = torch.cat([cross.transpose(1, 2), P[:, POSE_DIM:, POSE_DIM:]], dim=2)
            P_new = torch.cat([top, bottom], dim=1)
            x_new = torch.cat([xp, x[:, POSE_DIM:]], dim=1)
        self._commit(x_new, P_new, mask)

    def predict_steps(self, motion, u: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """W time updates at once (no measurements between them), exactly equal to W calls of
        :meth:`predict` when the motion model has ``propagate`` (see
        :meth:`~ssavlad_torch.motion.DiffDrive.propagate`), else done one by one.

        Args:
            u: (B, W, k) inputs of the W steps; mask: (B, W) bool, False steps leave a trajectory
                untouched.

        Returns:
            (B, W, 3) the predicted pose after each step (the state holds the last).
        """
        B = self.batch_size
        u = as_tensor(u, "u", dtype=self.dtype, device=self.device)
        if u.ndim != 3 or u.shape[0] != B:
            raise ValueError(f"u: expected shape (B={B}, W, k), got {tuple(u.shape)}")
        if mask is not None:
            mask = as_tensor(mask, "mask", device=self.device).bool()
            check_shape(mask, "mask", ("B", "W"), B=B, W=u.shape[1])
        if not hasattr(motion, "propagate"):
            out = []
            for k in range(u.shape[1]):
                self.predict(motion, u[:, k], None if mask is None else mask[:, k])
                out.append(self.x[:, :POSE_DIM].clone())
            return torch.stack(out, 1)
        x, P = self.x, self.P
        poses, Phi, Qc = motion.propagate(x, u, mask)
        Ppp = _sym(Phi @ P[:, :POSE_DIM, :POSE_DIM] @ Phi.transpose(1, 2) + Qc)
        x_new = x.clone()
        x_new[:, :POSE_DIM] = poses[:, -1]
        P_new = P.clone()
        P_new[:, :POSE_DIM, :POSE_DIM] = Ppp
        if self.state_dim > POSE_DIM:
            cross = Phi @ P[:, :POSE_DIM, POSE_DIM:]
            P_new[:, :POSE_DIM, POSE_DIM:] = cross
            P_new[:, POSE_DIM:, :POSE_DIM] = cross.transpose(1, 2)
        self.x, self.P = x_new, P_new
        return poses

    def markov_step(self, phi: torch.Tensor, q: torch.Tensor, columns: slice | None = None) -> None:
        """Time update of bias states as first-order Gauss-Markov processes:
        ``b <- phi b + w``, ``w ~ N(0, q I)``, i.e. the transition is ``diag(1, .., phi, .., 1)``:
        ``x_c <- phi x_c``, the rows and columns ``c`` of P scaled by ``phi``, ``P_cc += q``.

        It commutes with the motion's time update (which leaves these columns alone), so after W
        motion steps one call with ``phi = exp(-W dt / tau)``, ``q = sigma^2 (1 - phi^2)`` is exact.

        Args:
            phi: (B,) or scalar decay factor per trajectory.
            q: (B,) or scalar added variance per trajectory.
            columns: which state columns (default: every bias column, see ``bias_cov``).
        """
        n = self.state_dim
        if self.bias_start == n:
            raise ValueError("markov_step: the filter has no bias columns (give bias_cov)")
        c = slice(self.bias_start, n) if columns is None else columns
        if c.start is None or c.start < self.bias_start or (c.stop or n) > n:
            raise ValueError(f"columns: expected bias columns within [{self.bias_start}, {n}), got {c}")
        B = self.batch_size
        phi = as_tensor(phi, "phi", dtype=self.dtype, device=self.device).expand(B)
        q = as_tensor(q, "q", dtype=self.dtype, device=self.device).expand(B)
        x, P = self.x.clone(), self.P.clone()
        x[:, c] *= phi[:, None]
        P[:, c, :] *= phi[:, None, None]
        P[:, :, c] *= phi[:, None, None]
        idx = torch.arange(n, device=self.device)[c]
        P[:, idx, idx] += q[:, None]
        self.x, self.P = x, P

    # -- measurement update ---------------------------------------------------------------------------
    def update(
        self,
        z: torch.Tensor,
        model: ObservationModel,
        R: torch.Tensor,
        mask: torch.Tensor | None = None,
        *,
        gate: float | None = None,
        landmark: torch.Tensor | None = None,
        diagnostics: bool = False,
    ) -> UpdateDiagnostics | None:
        """Measurement update (Eq. 13) in Joseph form, with gating, masks and NaN handling.

        Args:
            z: (B, m) measurements; NaN components are missing (and counted in ``nan_components``).
            model: an :class:`~ssavlad_torch.observation.ObservationModel`.
            R: (m, m) or (B, m, m) measurement covariance.
            mask: (B,) or (B, m) bool: False marks a missing measurement or component.
            gate: chi-square gate probability (e.g. 0.999): a measurement whose NIS exceeds the
                quantile for its number of present components is rejected (state untouched).
            landmark: (B,) landmark index per trajectory, for landmark models. In SLAM mode a
                sighting of a landmark not yet initialised initialises it (no update from it).
            diagnostics: return an :class:`UpdateDiagnostics`.

        Returns:
            The diagnostics if asked, else None.
        """
        B, m = self.batch_size, model.dim
        dev, dt = self.device, self.dtype
        z = as_tensor(z, "z", dtype=dt, device=dev)
        check_shape(z, "z", ("B", m), B=B)
        R = as_tensor(R, "R", dtype=dt, device=dev)
        if R.ndim == 2:
            check_shape(R, "R", (m, m))
        else:
            check_shape(R, "R", ("B", m, m), B=B)
        if gate is not None and not 0.0 < float(gate) < 1.0:
            raise ValueError(f"gate: expected a probability in (0, 1), got {gate}")
        if mask is not None:
            mask = as_tensor(mask, "mask", device=dev).bool()
            if mask.shape == (B,):
                mask = mask[:, None].expand(B, m)
            elif mask.shape != (B, m):
                raise ValueError(f"mask: expected shape (B={B},) or (B={B}, m={m}), got {tuple(mask.shape)}")
        thr = None if gate is None else self._gate_thresholds(float(gate), m)
        if self._batch_last and self.compile and not model.uses_landmark:
            out = _compiled(_fused_update)(model, self._x, self._P, _batch_last(z), R,
                                           None if mask is None else _batch_last(mask), thr, self.nan_components,
                                           diagnostics)
            self._x, self._P, self.nan_components = out[:3]
            return self._diagnostics(*out[3:], None) if diagnostics else None
        finite = ~torch.isnan(z)
        act = finite
        if mask is not None:
            act = act & mask
            n_nan = (~finite & mask).sum(-1)
        else:
            n_nan = (~finite).sum(-1)
        self.nan_components = self.nan_components + n_nan

        init = None
        if model.uses_landmark:
            if landmark is None:
                raise ValueError(f"landmark: {type(model).__name__} needs a landmark index per trajectory (B,)")
            landmark = as_tensor(landmark, "landmark", device=dev)
            check_shape(landmark, "landmark", ("B",), B=B)
            if landmark.is_floating_point() or landmark.dtype == torch.bool:
                raise ValueError(f"landmark: expected an integer tensor, got {landmark.dtype}")
            landmark = landmark.long()
            if model.in_state and self.num_landmarks == 0:
                raise ValueError(f"model: {model!r} is in SLAM mode but the filter has no landmark columns")
            n_lm = self.num_landmarks if model.in_state else model.table.shape[0]
            bad = act.any(-1) & ((landmark < 0) | (landmark >= n_lm))
            if bool(bad.any()):
                raise ValueError(f"landmark: {int(bad.sum())} active measurements index outside [0, {n_lm})")
            landmark = landmark.clamp(0, max(n_lm - 1, 0))
            if model.in_state:
                known = self.initialized.gather(1, landmark[:, None])[:, 0]
                init = act.any(-1) & ~known & act[:, :2].all(-1)
                act = act & known[:, None]
        act_any = act.any(-1)
        dense = bool(act.all())  # the common case skips every masking product; one reduction
        a = None if dense else act.to(dt)
        if self._batch_last:
            x_new, P_new, y, nis, ok, accepted, S, L = self._kernel(_update_kernel)(
                model, landmark, self._x, self._P, z, R, act, dense, thr, False, diagnostics)
        else:
            x_new, P_new, y, nis, ok, S, L = self._update_batch_first(model, landmark, z, R, a)
            accepted = act_any & ok
            if thr is not None:
                accepted = accepted & (nis <= thr[act.sum(-1)])
        self._commit(x_new, P_new, accepted)
        if init is not None:
            self._initialize(model, z, R if R.ndim == 3 else R.expand(B, m, m), landmark, init)
        return self._diagnostics(y, nis, ok, act, accepted, n_nan, S, L, init) if diagnostics else None

    def _gate_thresholds(self, gate: float, m: int) -> torch.Tensor:
        """Chi-square gate thresholds (m + 1,) indexed by the number of present components, cached."""
        key = (gate, m)
        cache = self.__dict__.setdefault("_thr_cache", {})
        if key not in cache:
            cache[key] = torch.tensor(_gate_table(gate, m), dtype=self.dtype, device=self.device)
        return cache[key]

    def _diagnostics(self, y, nis, ok, act, accepted, n_nan, S, L, init) -> UpdateDiagnostics:
        dt, dev = self.dtype, self.device
        nan = torch.full((), float("nan"), dtype=dt, device=dev)
        dof = act.sum(-1)
        act_any = act.any(-1)
        logdet = 2.0 * torch.log(torch.diagonal(L, dim1=1, dim2=2)).sum(-1)
        ll = -0.5 * (nis + logdet + dof.to(dt) * math.log(2.0 * math.pi))
        good = act_any & ok
        return UpdateDiagnostics(
            innovation=torch.where(act, y, nan),
            S=S,
            nis=torch.where(good, nis, nan),
            dof=dof,
            active=act_any,
            accepted=accepted,
            log_likelihood=torch.where(good, ll, nan),
            n_nan=n_nan,
            initialized=init if init is not None else torch.zeros(self.batch_size, dtype=torch.bool, device=dev),
        )

    def _update_batch_first(self, model, landmark, z, R, a):
        """Joseph update with batched matmuls and LAPACK Cholesky (any state size)."""
        x, P = self._x, self._P
        B, n = x.shape
        m = model.dim
        dt = self.dtype
        R = R.expand(B, m, m) if R.ndim == 2 else R
        zhat = model.h(x, landmark)
        H = model.jacobian(x, landmark)
        if a is None:
            y = model.residual(z, zhat)
            Rm = R
        else:
            y = model.residual(torch.where(a > 0, z, zhat), zhat) * a
            Rm = R * (a[:, :, None] * a[:, None, :]) + torch.diag_embed(1.0 - a)
            H = H * a[:, :, None]
        PHt = P @ H.transpose(1, 2)
        S = _sym(H @ PHt + Rm)
        L, info = torch.linalg.cholesky_ex(S)
        ok = info == 0
        L = torch.where(ok[:, None, None], L, torch.eye(m, dtype=dt, device=x.device))
        HP = PHt.transpose(1, 2)
        Kt = torch.cholesky_solve(HP, L)  # (B, m, n) = S^-1 H P = K^T
        w = torch.linalg.solve_triangular(L, y[:, :, None], upper=False)[:, :, 0]
        nis = (w * w).sum(-1)
        K = Kt.transpose(1, 2)
        x_new = x + (K @ y[:, :, None])[:, :, 0]
        x_new[:, 2] = wrap_angle(x_new[:, 2])
        AP = P - K @ HP  # Joseph form, factored as in the batch-last kernel
        P_new = _sym(torch.baddbmm(AP, AP @ H.transpose(1, 2) - K @ Rm, Kt, alpha=-1.0))
        return x_new, P_new, y, nis, ok, S, L

    # -- EKF-SLAM ---------------------------------------------------------------------------------------
    def _initialize(
        self, model: ObservationModel, z: torch.Tensor, R: torch.Tensor, landmark: torch.Tensor, init: torch.Tensor
    ) -> None:
        """Append-on-first-sighting (batched): landmark ``m = g(pose, z)`` with
        ``P_mm = G_x P_pp G_x^T + G_z R G_z^T`` and cross terms ``P_m* = G_x P_p*``."""
        x, P = self._x, self._P
        B, n = x.shape
        zz = torch.where(torch.isnan(z), torch.zeros_like(z), z)
        m_xy = model.inverse(x, zz)
        Gx, Gz = model.inverse_jacobians(x, zz)
        rows = Gx @ P[:, :POSE_DIM, :]  # (B, 2, n)
        Pmm = _sym(Gx @ P[:, :POSE_DIM, :POSE_DIM] @ Gx.transpose(1, 2) + Gz @ R @ Gz.transpose(1, 2))
        cols = landmark_columns(landmark)  # (B, 2)
        rows = rows.scatter(2, cols[:, None, :].expand(B, 2, 2), Pmm)
        P_new = P.scatter(1, cols[:, :, None].expand(B, 2, n), rows)
        P_new = P_new.scatter(2, cols[:, None, :].expand(B, n, 2), rows.transpose(1, 2))
        x_new = x.scatter(1, cols, m_xy)
        self._commit(x_new, P_new, init)
        onehot = torch.nn.functional.one_hot(landmark, self.num_landmarks).bool()
        self.initialized = self.initialized | (onehot & init[:, None])

    def landmarks(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Estimated landmark positions (B, L, 2) and covariances (B, L, 2, 2), NaN where a trajectory
        has not initialised the landmark (SLAM mode)."""
        B, L = self.batch_size, self.num_landmarks
        x, P = self.x, self.P
        xy = x[:, POSE_DIM:POSE_DIM + 2 * L].reshape(B, L, 2)
        cols = landmark_columns(torch.arange(L, device=self.device))  # (L, 2)
        cov = P[:, cols[:, :, None], cols[:, None, :]]  # (B, L, 2, 2)
        nan = torch.full((), float("nan"), dtype=self.dtype, device=self.device)
        return (torch.where(self.initialized[..., None], xy, nan),
                torch.where(self.initialized[..., None, None], cov, nan))
