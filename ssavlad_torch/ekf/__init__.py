"""Batched extended Kalman filter (Eqs. 8-13) over B trajectories, with optional EKF-SLAM and bias states.

:class:`BatchedEKF` runs B independent filters as one: state ``x`` (B, n) and covariance ``P``
(B, n, n), float64 by default, on any device. The first three state columns are the robot pose
``(x, y, theta)``; in EKF-SLAM mode landmark ``i`` then occupies columns ``3 + 2 i`` and ``4 + 2 i``;
bias states (``bias_cov``) come last.

Predict (Eq. 12), :meth:`BatchedEKF.predict`
    With a motion model ``f`` (:class:`~ssavlad_torch.motion.DiffDrive`, Eqs. 14-19), its input
    ``u`` and the Jacobians ``F = df/dx``, ``G = df/du``::

        x <- f(x, u)
        P <- F P F^T + Q,        Q = Q_19 + G Sigma_u G^T

    Only the pose moves: landmark and bias columns keep their values and covariance, and their
    cross terms with the pose become ``F P_p*``. :meth:`BatchedEKF.predict_steps` does W steps
    without measurements as one (exact); :meth:`BatchedEKF.markov_step` evolves bias states.

Update (Eq. 13), :meth:`BatchedEKF.update`
    With an observation model ``h`` (:mod:`ssavlad_torch.observation`), its Jacobian
    ``H = dh/dx`` and the measurement covariance ``R``::

        y = z - h(x)                                  (angle components wrapped)
        S = H P H^T + R
        K = P H^T S^-1                                (Cholesky solves, no inverse)
        x <- x + K y
        P <- (I - K H) P (I - K H)^T + K R K^T        (Joseph form), symmetrised

    The Joseph form keeps ``P`` symmetric positive semi-definite for any gain, also after
    rounding; the simpler ``(I - K H) P`` does not.

Missing data, masks and NaN
    A measurement component that is NaN or whose ``mask`` is False is missing: its rows of ``H``
    and ``y`` are zeroed and its block of ``R`` set to the identity, so ``S`` is block diagonal and
    its gain is zero. The update of the other components is then exactly the reduced-dimension
    update. NaN components are counted in ``nan_components``. A trajectory with nothing present
    keeps its ``x`` and ``P`` bit for bit.

Gating
    With ``gate=p``, a measurement whose normalised innovation squared ``y^T S^-1 y`` exceeds the
    chi-square ``p`` quantile for its number of present components (:func:`chi2_quantile`) is
    rejected, as is one whose ``S`` fails its Cholesky factorisation: that trajectory keeps its
    ``x`` and ``P`` bit for bit. :class:`UpdateDiagnostics` reports NIS, likelihood and acceptance.

Validation
    Every call checks its numbers first (vectorised, one host sync each): ``x0`` finite, ``P0`` and
    ``R`` symmetric positive definite, ``Q`` / ``Q_add`` positive semi-definite; an inf measurement
    or a NaN/inf odometry input of a trajectory the call uses is a ``ValueError`` naming the
    trajectory, component and step (``predict_count`` / ``update_count``). ``validate=False`` skips
    the checks in a loop whose inputs are already known good (cost: ``eval/bench_ekf.py
    --validation-cost``, docs/benchmarks.md).

Per-event model input
    ``model.h(x, aux)`` and ``model.jacobian(x, aux)`` take one per-event argument. For a landmark
    model (``model.uses_landmark``) it is the ``landmark`` index (B,) given to ``update``: checked
    against the map, and in SLAM mode a first sighting initialises the landmark instead of updating
    (:mod:`.slam`). Any other model gets ``event`` (B, ...), e.g. a body-frame offset per
    trajectory, so one model object serves a whole stream of events.

Robust and iterated updates
    ``update(..., method=UpdateMethod(kind))`` with ``kind`` ``"huber"`` (Huber M-estimation of
    the innovation by iteratively reweighted R), ``"iekf"`` (the iterated EKF, Gauss-Newton on the
    measurement) or ``"iekf-huber"``; :mod:`.robust`.

First-estimates Jacobians (EKF-SLAM)
    With ``first_estimates=True`` a SLAM sighting's ``H`` is evaluated at the step's prior pose
    and the landmark's first estimate, and the time update's ``F`` is shifted to match (FEJ-EKF,
    :mod:`.first_estimates`): the filter then gains no information about its absolute heading and
    position, which no sighting carries (docs/results.md, "Per-robot EKF-SLAM"). The robust and
    iterated updates relinearise, so they are not combined with it.

Modules: :mod:`.filter` (the class), :mod:`.batch_last` and :mod:`.batch_first` (the kernels of
the two storage layouts, :mod:`.storage`; compiled with static shapes by
:func:`ssavlad_torch.compiling.compiled`), :mod:`.gating`, :mod:`.robust`, :mod:`.slam`,
:mod:`.first_estimates`, :mod:`.state`, :mod:`.motion_adapter`, :mod:`.inputs`, :mod:`.diagnostics`.

>>> import torch
>>> from ssavlad_torch.motion import DiffDrive
>>> from ssavlad_torch.observation import PositionFix
>>> ekf = BatchedEKF(torch.zeros(2, 3), 0.1 * torch.eye(3))
>>> ekf.predict(DiffDrive(0.3, k_x=0.0), torch.full((2, 2), 0.1))  # 10 cm straight ahead
>>> z = torch.tensor([[0.2, 0.0], [float("nan"), float("nan")]])  # the second: no fix
>>> d = ekf.update(z, PositionFix(), 0.1 * torch.eye(2), gate=0.999, diagnostics=True)
>>> d.accepted.tolist(), ekf.nan_components.tolist()
([True, False], [0, 2])
>>> [round(v, 4) for v in ekf.x[:, 0].tolist()]  # P_xx = R: halfway to the fix; unchanged
[0.15, 0.1]
"""

from .diagnostics import UpdateDiagnostics
from .filter import BatchedEKF
from .gating import chi2_quantile
from .robust import UpdateMethod

__all__ = ["BatchedEKF", "UpdateDiagnostics", "UpdateMethod", "chi2_quantile"]
