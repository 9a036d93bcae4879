"""The :class:`BatchedEKF` class: the state of B filters, and dispatch to the kernels of its layout."""

from __future__ import annotations

from typing import Callable

import torch

from .._checks import as_tensor, check_choice, check_shape
from ..compiling import compiled
from ..geometry import POSE_DIM
from ..observation import ObservationModel
from . import batch_first, batch_last, first_estimates, inputs, robust, slam, state
from .diagnostics import UpdateDiagnostics, diagnose
from .gating import gate_thresholds
from .storage import StateStorage

__all__ = ["BatchedEKF"]

# Below this batch size the per-operation overhead of the unrolled kernels outweighs their
# per-matrix savings, and the batched-matmul path is faster ("auto" layout).
_BATCH_LAST_MIN_B = 128


def _static(fn: Callable) -> Callable:
    """``fn`` compiled as the EKF's kernels are: static shapes (one kernel per batch size; a symbolic
    batch size ran 2.5x slower at B = 1e5) and no ``fullgraph`` check (about 10 us a call), with the
    counted eager fallback of :func:`~ssavlad_torch.compiling.compiled`."""
    return compiled(fn, dynamic=False, fullgraph=False)


class BatchedEKF(StateStorage):
    """Extended Kalman filter over B trajectories at once (Eqs. 10-13); see :mod:`ssavlad_torch.ekf`.

    Two storage layouts, the same maths. A pose-only state (n = 3) over many trajectories is kept
    batch-last, ``(n, B)`` and ``(n, n, B)``, and updated by unrolled kernels (:mod:`.batch_last`;
    with ``compile=True`` each predict/update fuses into one generated loop). A larger state
    (EKF-SLAM, bias states) or a small batch is kept batch-first and uses batched matmuls and LAPACK
    Cholesky (:mod:`.batch_first`). ``x`` and ``P`` always read as (B, n) and (B, n, n) (possibly
    non-contiguous views) and may be assigned.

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
        validate: check the numbers of every call (the default): ``x0`` finite, ``P0``, ``R``
            symmetric positive definite, ``Q`` / ``Q_add`` positive semi-definite, all finite;
            an inf measurement component, or NaN/inf odometry, of a trajectory the call uses is a
            ``ValueError`` naming the trajectory, the component and the step (NaN measurement
            components stay "missing", counted in ``nan_components``). Each check is vectorised
            with one host sync; ``validate=False`` (or setting the attribute) skips them in a tight
            loop whose inputs are known good (cost: ``eval/bench_ekf.py``).
        first_estimates: SLAM mode only: linearise at first estimates (FEJ-EKF,
            :mod:`.first_estimates`): each landmark sighting's ``H`` at the step's prior pose and
            the landmark's first estimate, the time update's Jacobian shifted to match, so the
            filter gains no information about its absolute heading and position.

    Attributes:
        x: (B, n) state estimate; ``x[:, 2]`` is kept wrapped to (-pi, pi].
        P: (B, n, n) covariance, symmetric.
        initialized: (B, L) which landmarks each trajectory has initialised (SLAM mode; (B, 0) else).
        bias_start: the first bias column (``n - E``).
        nan_components: (B,) running count of NaN measurement components met in updates.
        predict_count, update_count: time updates and measurement updates so far (the step numbers
            that errors name).
    """

    def __init__(self, x0: torch.Tensor, P0: torch.Tensor, *, num_landmarks: int = 0,
                 bias_cov: torch.Tensor | None = None, dtype: torch.dtype = torch.float64,
                 device: torch.device | str | None = None, compile: bool = False,
                 layout: str = "auto", validate: bool = True, first_estimates: bool = False) -> None:
        check_choice(layout, "layout", ("auto", "batch_last", "batch_first"))
        x, P, self.bias_start = state.initial_state(x0, P0, num_landmarks, bias_cov, dtype, device,
                                                    bool(validate))
        self.validate = bool(validate)
        self.predict_count = self.update_count = 0
        self._checked: dict = {}  # covariances already validated (inputs.check_covariance_once)
        B, n = x.shape
        if layout == "batch_last" and n != POSE_DIM:
            raise ValueError(f"layout: 'batch_last' needs a pose-only state (n={POSE_DIM}), got n={n}")
        self._batch_last = n == POSE_DIM and (
            layout == "batch_last" or (layout == "auto" and B >= _BATCH_LAST_MIN_B))
        self.compile = bool(compile)
        self.num_landmarks = int(num_landmarks)
        self.x, self.P = x, P
        self.initialized = torch.zeros(B, self.num_landmarks, dtype=torch.bool, device=x.device)
        self.nan_components = torch.zeros(B, dtype=torch.long, device=x.device)
        if first_estimates and not self.num_landmarks:
            raise ValueError("first_estimates: needs SLAM mode (num_landmarks > 0)")
        self._x_lin = x.clone() if first_estimates else None  # (B, n) the linearisation state

    def __repr__(self) -> str:
        return (f"BatchedEKF(B={self.batch_size}, n={self.state_dim}, num_landmarks={self.num_landmarks}, "
                f"bias_states={self.state_dim - self.bias_start}, "
                f"dtype={self.dtype}, device={self.device}, compile={self.compile})")

    def _kernel(self, fn):
        return _static(fn) if self.compile else fn

    # -- time update --------------------------------------------------------------------------------
    def add_pose_noise(self, Q: torch.Tensor, mask: torch.Tensor | None = None) -> None:
        """Inflate the pose covariance: ``P[:, :3, :3] += Q`` where ``mask`` (B,) is True.

        Used to re-acquire after a heading loss (the gate keeps rejecting true measurements).

        Args:
            Q: (3, 3) or (B, 3, 3) symmetric positive semi-definite.
            mask: (B,) bool, default all.
        """
        B = self.batch_size
        Q_arg, Q = Q, inputs.pose_matrix(Q, "Q", B, self.dtype, self.device)
        if self.validate:
            inputs.check_covariance_once(Q_arg, Q, "Q", self._checked, definite=False)
        Q = batch_first.sym(Q.expand(B, POSE_DIM, POSE_DIM))
        if mask is not None:
            Q = Q * inputs.batch_mask(mask, B, self.device).to(self.dtype)[:, None, None]
        self._P = self._P + Q.permute(1, 2, 0) if self._batch_last else batch_first.add_pose_noise(self._P, Q)

    def predict(self, motion, u: torch.Tensor, mask: torch.Tensor | None = None, *,
                Q_add: torch.Tensor | None = None) -> None:
        """Time update (Eq. 12) with a motion model (e.g. :class:`~ssavlad_torch.motion.DiffDrive`).

        Args:
            motion: provides ``step_terms(x, u)`` (:class:`~ssavlad_torch.motion.StepTerms`), or
                ``f(x, u) -> (B, 3)``, ``jacobians(x, u) -> (F (B, 3, 3), G)`` and
                ``noise(x, u) -> Q (B, 3, 3)``.
            u: (B, k) inputs (wheel travels for DiffDrive).
            mask: (B,) bool; trajectories where it is False are left untouched.
            Q_add: (B, 3, 3) or (3, 3) extra process noise on the pose (e.g. inflation after a
                heading loss).
        """
        u, mask, Q_add = self._predict_inputs(u, mask, Q_add)
        if self._batch_last:
            # Batch-last inputs keep every load of a compiled loop contiguous (and so vectorised).
            self._x, self._P = self._kernel(batch_last.predict)(
                motion, self._x, self._P, batch_last.to_batch_last(u) if self.compile else u, Q_add, mask)
            return
        self._commit(*batch_first.predict(motion, self._x, self._P, u, Q_add, self._fej_shift()), mask)
        if self._x_lin is not None:
            self._x_lin = first_estimates.advance_prior(self._x_lin, self._x, mask)

    def _fej_shift(self) -> torch.Tensor | None:
        """(B, 2) posterior minus prior position, for the first-estimates time update; None without."""
        return None if self._x_lin is None else self._x[:, :POSE_DIM - 1] - self._x_lin[:, :POSE_DIM - 1]

    def _predict_inputs(self, u, mask, Q_add):
        """:meth:`predict`'s inputs converted and (with ``validate``) checked; counts the step."""
        B = self.batch_size
        u = inputs.motion_input(u, B=B, steps=False, dtype=self.dtype, device=self.device)
        mask = None if mask is None else inputs.batch_mask(mask, B, self.device)
        Q_arg, Q_add = Q_add, None if Q_add is None else inputs.pose_matrix(Q_add, "Q_add", B, self.dtype,
                                                                             self.device)
        if self.validate:
            inputs.check_finite_at(u, "u", "non-finite odometry", "predict", self.predict_count,
                                   None if mask is None else mask[:, None])
            if Q_add is not None:
                inputs.check_covariance_once(Q_arg, Q_add, "Q_add", self._checked, definite=False)
        self.predict_count += 1
        return u, mask, Q_add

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
        u = inputs.motion_input(u, B=B, steps=True, dtype=self.dtype, device=self.device)
        if mask is not None:
            mask = as_tensor(mask, "mask", device=self.device).bool()
            check_shape(mask, "mask", ("B", "W"), B=B, W=u.shape[1])
        if not hasattr(motion, "propagate"):  # predict() checks and counts each step
            out = []
            for k in range(u.shape[1]):
                self.predict(motion, u[:, k], None if mask is None else mask[:, k])
                out.append(self.x[:, :POSE_DIM].clone())
            return torch.stack(out, 1)
        if self.validate:
            inputs.check_finite_at(u, "u", "non-finite odometry", "predict", self.predict_count,
                                   None if mask is None else mask[..., None], stepped=True)
        self.predict_count += u.shape[1]
        if mask is not None:  # a masked step's input is unused: keep a NaN there out of the products
            u = u.masked_fill(~mask[..., None], 0.0)
        poses, Phi, Qc = motion.propagate(self.x, u, mask)
        moved = None if mask is None else mask.any(1)  # as predict(): a still trajectory keeps its prior
        if self._x_lin is not None:  # a window's shifts add up: one shift of its composite Jacobian
            shift = self._fej_shift() if moved is None else self._fej_shift() * moved[:, None].to(self.dtype)
            Phi = first_estimates.shift_transition(Phi, shift)
        self.x, self.P = batch_first.compose(self.x, self.P, poses[:, -1], Phi, Qc)
        if self._x_lin is not None:
            self._x_lin = first_estimates.advance_prior(self._x_lin, self._x, moved)
        return poses

    def markov_step(self, phi: torch.Tensor, q: torch.Tensor, columns: slice | None = None) -> None:
        """Time update of bias states as first-order Gauss-Markov processes:
        ``b <- phi b + w``, ``w ~ N(0, q I)``, i.e. the transition is ``diag(1, .., phi, .., 1)``.

        It commutes with the motion's time update (which leaves these columns alone), so after W
        motion steps one call with ``phi = exp(-W dt / tau)``, ``q = sigma^2 (1 - phi^2)`` is exact.

        Args:
            phi: (B,) or scalar decay factor per trajectory.
            q: (B,) or scalar added variance per trajectory.
            columns: which state columns (default: every bias column, see ``bias_cov``).
        """
        c = state.bias_columns(columns, self.bias_start, self.state_dim)
        B = self.batch_size
        phi = as_tensor(phi, "phi", dtype=self.dtype, device=self.device).expand(B)
        q = as_tensor(q, "q", dtype=self.dtype, device=self.device).expand(B)
        self.x, self.P = state.markov_step(self.x, self.P, phi, q, c)

    # -- measurement update -------------------------------------------------------------------------
    def update(self, z: torch.Tensor, model: ObservationModel, R: torch.Tensor,
               mask: torch.Tensor | None = None, *, gate: float | None = None,
               landmark: torch.Tensor | None = None, event: torch.Tensor | None = None,
               diagnostics: bool = False, method: robust.UpdateMethod | None = None
               ) -> UpdateDiagnostics | None:
        """Measurement update (Eq. 13) in Joseph form, with gating, masks and NaN handling.

        Args:
            z: (B, m) measurements; NaN components are missing (and counted in ``nan_components``);
                an inf is an error (see ``validate``).
            model: an :class:`~ssavlad_torch.observation.ObservationModel`.
            R: (m, m) or (B, m, m) measurement covariance.
            mask: (B,) or (B, m) bool: False marks a missing measurement or component.
            gate: chi-square gate probability (e.g. 0.999): a measurement whose NIS exceeds the
                quantile for its number of present components is rejected (state untouched).
            landmark: (B,) integer landmark index per trajectory, for landmark models
                (``model.uses_landmark``) only. In SLAM mode a sighting of a landmark not yet
                initialised initialises it (no update from it).
            event: (B, ...) per-event input of a model that is not a landmark model (e.g. a
                body-frame offset per trajectory): the second argument of ``model.h`` and
                ``model.jacobian``, so one model object serves a whole stream. Floating-point
                values must be finite and take the filter's dtype.
            diagnostics: return an :class:`UpdateDiagnostics`.
            method: a robust or iterated update (:class:`~ssavlad_torch.ekf.robust.UpdateMethod`:
                Huber IRLS, iterated EKF, both), run on the batch-first view of either layout;
                None or ``"standard"``: Eq. 13. The gate and the diagnostics are Eq. 13's at the prior.

        Returns:
            The diagnostics if asked, else None.
        """
        B, m, dt, dev = self.batch_size, model.dim, self.dtype, self.device
        z, R, mask, thr, aux = self._update_inputs(z, model, R, mask, gate, landmark, event)
        method = None if method is None or method.standard else method
        if method is None and self._fuses(model):
            return self._fused_update(model, aux, z, R, mask, thr, diagnostics)
        finite = ~torch.isnan(z)
        act = finite if mask is None else finite & mask
        n_nan = (~finite if mask is None else ~finite & mask).sum(-1)
        self.nan_components = self.nan_components + n_nan
        init = None
        if model.uses_landmark:
            aux = inputs.landmark_index(landmark, model, act, self.num_landmarks, B=B, device=dev)
            if model.in_state:
                init, act = slam.first_sightings(self.initialized, aux, act)
        dense = bool(act.all())  # the common case skips every masking product; one reduction
        if self._batch_last and method is None:
            x_new, P_new, y, nis, ok, accepted, S, L = self._kernel(batch_last.update)(
                model, aux, self._x, self._P, z, R, act, dense, thr, False, diagnostics)
        else:
            a = None if dense else act.to(dt)
            x_lin = self._x_lin if init is not None else None  # first estimates: SLAM sightings only
            if method is None:
                x_new, P_new, y, nis, ok, S, L = batch_first.update(
                    model, aux, self._x, self._P, z, R, a, x_lin)
            else:
                if x_lin is not None:  # the robust / iterated updates relinearise at the estimate
                    raise ValueError(f"method: {method.kind!r} is not defined with first_estimates=True "
                                     "(FEJ fixes the linearisation point); use the standard update")
                x_new, P_new, y, nis, ok, S, L = robust.update(model, aux, self.x, self.P, z, R, a, method)
                if self._batch_last:  # back to the stored layout
                    x_new, P_new = x_new.T.contiguous(), P_new.permute(1, 2, 0).contiguous()
            accepted = act.any(-1) & ok
            if thr is not None:
                accepted = accepted & (nis <= thr[act.sum(-1)])
        self._commit(x_new, P_new, accepted)
        if init is not None:
            self._initialize(model, z, R if R.ndim == 3 else R.expand(B, m, m), aux, init)
        return diagnose(y, nis, ok, act, accepted, n_nan, S, L, init) if diagnostics else None

    def _fused_update(self, model, aux, z, R, mask, thr, diagnostics: bool, motion=None,
                      u: torch.Tensor | None = None) -> UpdateDiagnostics | None:
        """The compiled update: presence, NaN counting and selection inside one kernel; with
        ``motion`` and batch-last ``u``, after a time update in the same kernel."""
        to_bl = batch_last.to_batch_last
        if aux is not None and aux.ndim == 2:
            aux = to_bl(aux)  # contiguous per-component loads, as for z
        mask = None if mask is None else to_bl(mask)
        args = (model, aux, self._x, self._P, to_bl(z), R, mask, thr, self.nan_components, diagnostics)
        if motion is None:
            out = _static(batch_last.fused_update)(*args)
        else:
            out = _static(batch_last.predict_fused_update)(motion, u, None, *args)
        self._x, self._P, self.nan_components = out[:3]
        return diagnose(*out[3:], None) if diagnostics else None

    def _update_inputs(self, z, model, R, mask, gate, landmark, event):
        """:meth:`update`'s inputs converted and (with ``validate``) checked; counts the update.
        Returns ``z, R, mask, gate thresholds (or None), the model's per-event input``."""
        B, m, dt, dev = self.batch_size, model.dim, self.dtype, self.device
        R_arg = R
        z, R, mask = inputs.measurement(z, R, mask, gate, B=B, m=m, dtype=dt, device=dev)
        if self.validate:
            inputs.check_covariance_once(R_arg, R, "R", self._checked)
            inputs.check_finite_at(z, "z", "non-finite measurement", "update", self.update_count, mask,
                                   allow_nan=True)
        self.update_count += 1
        thr = None if gate is None else gate_thresholds(float(gate), m, dt, dev)
        return z, R, mask, thr, inputs.model_input(model, landmark, event, B=B, dtype=dt, device=dev)

    def _fuses(self, model: ObservationModel) -> bool:
        """Whether updates with ``model`` run as one compiled kernel (:func:`.batch_last.fused_update`)."""
        return self._batch_last and self.compile and not model.uses_landmark

    def predict_update(self, motion, u: torch.Tensor, z: torch.Tensor, model: ObservationModel,
                       R: torch.Tensor, mask: torch.Tensor | None = None, *, gate: float | None = None,
                       event: torch.Tensor | None = None, diagnostics: bool = False
                       ) -> UpdateDiagnostics | None:
        """:meth:`predict` (every trajectory) then :meth:`update`, with the same arguments and
        results. With ``compile=True`` on batch-last storage and a model that is not a landmark
        model, both run as one compiled kernel (:func:`.batch_last.predict_fused_update`) instead
        of two (speed: ``eval/bench_ekf.py``, docs/benchmarks.md)."""
        if not self._fuses(model):
            self.predict(motion, u)
            return self.update(z, model, R, mask, gate=gate, event=event, diagnostics=diagnostics)
        u = batch_last.to_batch_last(self._predict_inputs(u, None, None)[0])
        z, R, mask, thr, aux = self._update_inputs(z, model, R, mask, gate, None, event)
        return self._fused_update(model, aux, z, R, mask, thr, diagnostics, motion, u)

    # -- EKF-SLAM -----------------------------------------------------------------------------------
    def _initialize(self, model: ObservationModel, z: torch.Tensor, R: torch.Tensor, landmark: torch.Tensor,
                    init: torch.Tensor) -> None:
        """Append-on-first-sighting (:func:`.slam.initialize`) where ``init`` (B,) is True."""
        self._commit(*slam.initialize(model, self._x, self._P, z, R, landmark), init)
        if self._x_lin is not None:
            self._x_lin = first_estimates.place_landmarks(self._x_lin, self._x, landmark, init)
        onehot = torch.nn.functional.one_hot(landmark, self.num_landmarks).bool()
        self.initialized = self.initialized | (onehot & init[:, None])

    def landmarks(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Estimated landmark positions (B, L, 2) and covariances (B, L, 2, 2), NaN where a trajectory
        has not initialised the landmark (SLAM mode)."""
        return slam.landmark_estimates(self.x, self.P, self.initialized)
