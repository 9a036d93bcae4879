"""The filter run: a precomputed schedule of predictions and updates, executed by one batched EKF.

:func:`run_filter` bins every stream onto the grid, then builds its schedule once (:func:`_schedule`):
one :class:`_Step` per grid step that must be visited, each with the prediction that reaches it
(one step, or a composite window over steps without measurements) and the (stream, slot) updates
to apply there. The loop (:func:`_execute`) then only executes it: predict (Eq. 12), the policies'
time update, the updates through the policies' hooks (Eq. 13), record the pose; :func:`_result`
collects the :class:`FilterResult`.

Shapes: B trajectories, T grid steps, S slots per step, m measurement components, L landmarks.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
import torch
from tqdm import tqdm

from .._checks import as_tensor, check_choice
from ..ekf import BatchedEKF, UpdateDiagnostics
from ..motion import DiffDrive
from ..observation import Biased, OffsetPositionFix
from .grid import TimeGrid
from .policies import Hook, Reacquire, _ReacquireHook
from .streams import PerturbSpec, Stream, _bin, _Binned

__all__ = ["FilterResult", "run_filter"]

logger = logging.getLogger(__name__)

_COMPOSITE_ENTRIES = 1 << 20  # trajectories x steps of one composite prediction (its temporaries)


@dataclass
class FilterResult:
    """Output of :func:`run_filter`.

    Attributes:
        t: (B, T) grid times; valid (B, T) its mask.
        x: (B, T, 3) pose estimates after the updates of each step.
        P: (B, T, 3, 3) pose covariances (None unless ``record_cov``).
        nis: per stream, (B, T, S) NIS of each slot (NaN where none).
        log_likelihood: per stream, (B, T, S) the innovation log-likelihood of each slot
            (:class:`~ssavlad_torch.ekf.UpdateDiagnostics`; NaN where none), gated or not.
        accepted: per stream, (B, T, S) bool.
        counts: per stream, a dict of (B,) long tensors: ``events`` (given), ``off`` (source
            switched off), ``silenced`` (after ``silent_after``), ``dropped`` (perturbation),
            ``corrupted`` (perturbation), ``outside`` (no grid step), ``applied`` (reached the
            filter), ``accepted``, ``rejected`` (gate or a failed Cholesky), ``missing`` (nothing
            present, e.g. an uninitialised SLAM landmark's first sighting).
        reacquisitions: (B,) how often :class:`~ssavlad_torch.fusion.Reacquire` inflated each
            trajectory.
        landmarks, landmark_cov, landmark_initialized: SLAM estimates (B, L, 2), (B, L, 2, 2),
            (B, L); None without SLAM.
        filter: the final :class:`~ssavlad_torch.ekf.BatchedEKF`.
    """

    t: torch.Tensor
    valid: torch.Tensor
    x: torch.Tensor
    P: torch.Tensor | None
    nis: dict[str, torch.Tensor]
    log_likelihood: dict[str, torch.Tensor]
    accepted: dict[str, torch.Tensor]
    counts: dict[str, dict[str, torch.Tensor]]
    reacquisitions: torch.Tensor
    landmarks: torch.Tensor | None
    landmark_cov: torch.Tensor | None
    landmark_initialized: torch.Tensor | None
    filter: BatchedEKF


# -- the schedule -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Step:
    """One visited grid step: predict from step ``prev`` to ``k``, then apply ``updates``.

    ``k == prev + 1`` is one ordinary prediction; ``k > prev + 1`` is covered by the composite
    ``windows`` (consecutive slices of steps ``prev + 1 .. k``); ``k == prev == 0`` predicts nothing.
    """

    k: int
    prev: int
    windows: tuple[slice, ...]
    updates: tuple[tuple[int, int], ...]  # (stream index, slot), streams in the order given


def _schedule(n_slots: Sequence[np.ndarray], B: int, T: int, record_cov: bool) -> list[_Step]:
    """The steps to visit and what to do at each.

    Steps without a measurement in any trajectory are predicted together, in one composite step
    (exact: :meth:`~ssavlad_torch.ekf.BatchedEKF.predict_steps`) up to the next step that has one;
    with ``record_cov``, one by one. A composite window holds at most ``_COMPOSITE_ENTRIES // B``
    steps, which bounds its (B, W, 3, 3) temporaries.

    Args:
        n_slots: per stream, (T,) slots used at each step.
        B, T: trajectories and grid steps.
        record_cov: visit every step.
    """
    busy = np.zeros(T, dtype=bool)
    for n in n_slots:
        busy |= n > 0
    busy[0] = busy[-1] = True  # the initial state and the last step are always recorded
    ends = np.arange(T) if record_cov else np.flatnonzero(busy)
    max_window = max(1, _COMPOSITE_ENTRIES // max(B, 1))
    logger.debug("run_filter: %d trajectories, %d steps, %d with measurements", B, T, int(busy.sum()))
    steps, prev = [], 0
    for k in ends.tolist():
        windows: tuple[slice, ...] = ()
        if k > prev + 1:
            windows = tuple(slice(a, min(a + max_window, k + 1)) for a in range(prev + 1, k + 1, max_window))
        updates = tuple((i, s) for i, n in enumerate(n_slots) for s in range(int(n[k])))
        steps.append(_Step(k, prev, windows, updates))
        prev = k
    return steps


# -- per-run state ----------------------------------------------------------------------------------
class _StreamRun:
    """One stream during a run: its binned events (on the filter's device), its observation model
    (built once; a per-event offset goes with each update), its policies' hooks (innermost first)
    and the per-slot diagnostics (B, T, S) it records."""

    def __init__(self, binned: _Binned, bias_column: int | None, hooks: list[Hook]) -> None:
        self.binned, self.hooks = binned, hooks
        model = binned.stream.model if binned.offset is None else OffsetPositionFix()
        self.model = model if bias_column is None else Biased(model, bias_column)
        dev = binned.z.device
        self.nis = torch.full(binned.has.shape, float("nan"), dtype=binned.z.dtype, device=dev)
        self.log_likelihood = torch.full_like(self.nis, float("nan"))
        self.accepted = torch.zeros(binned.has.shape, dtype=torch.bool, device=dev)

    @property
    def name(self) -> str:
        """The stream's name, keying the diagnostics."""
        return self.binned.stream.name

    def update(self, ekf: BatchedEKF, k: int, s: int) -> None:
        """Apply slot ``s`` of step ``k`` (Eq. 13) through the hooks, and record its NIS and gate."""
        b = self.binned
        R = b.R[:, k, s] if b.stream.per_event_R else b.R
        lm = None if b.landmark is None else b.landmark[:, k, s]
        event = None if b.offset is None else b.offset[:, k, s]

        def apply(R_: torch.Tensor) -> UpdateDiagnostics:
            return ekf.update(b.z[:, k, s], self.model, R_, b.has[:, k, s], gate=b.stream.gate, landmark=lm,
                              event=event, diagnostics=True, method=b.stream.update)

        for h in self.hooks:
            apply = functools.partial(h.update, ekf, apply=apply)
        d = apply(R)
        self.nis[:, k, s] = d.nis
        self.log_likelihood[:, k, s] = d.log_likelihood
        self.accepted[:, k, s] = d.accepted

    def counts(self) -> dict[str, torch.Tensor]:
        """The binning counts plus ``accepted``, ``rejected`` and ``missing`` (B,) each."""
        b = self.binned
        c = {k: v.to(b.z.device) for k, v in b.counts.items()}
        present = b.has & ~torch.isnan(b.z).all(-1)
        c["accepted"] = self.accepted.sum((1, 2))
        c["rejected"] = (present & ~self.accepted & ~torch.isnan(self.nis)).sum((1, 2))
        c["missing"] = (b.has & torch.isnan(self.nis)).sum((1, 2))
        return c


def _stream_runs(
    binned: Sequence[_Binned], reacquire: Reacquire | None, bias_start: int, B: int, dtype: torch.dtype,
    dev: torch.device,
) -> tuple[list[_StreamRun], torch.Tensor | None, _ReacquireHook | None]:
    """Each stream's run state, with its hooks: its bias (two state columns per biased stream from
    ``bias_start``, in stream order), its adaptive noise, and the one shared :class:`Reacquire` hook
    on every gated stream.

    Returns:
        The runs, the (B, 2 G, 2 G) stationary prior of the G biased streams' columns (None without
        any) and the reacquire hook (None without ``reacquire``).
    """
    re_hook = None if reacquire is None else reacquire.start(B, dtype, dev)
    runs, variances = [], []
    for bs in binned:
        st, hooks, col = bs.stream, [], None
        if st.bias is not None:
            col = bias_start + len(variances)  # two columns per earlier biased stream
            hooks.append(st.bias.start(col, B, st.name))
            variances += [st.bias.variance(B)] * 2
        if st.adaptive is not None:
            hooks.append(st.adaptive.start(B, dtype, dev))
        if re_hook is not None and st.gate is not None:
            hooks.append(re_hook)
        runs.append(_StreamRun(bs.to(dev, dtype), col, hooks))
    return runs, torch.diag_embed(torch.stack(variances, 1)) if variances else None, re_hook


# -- the run ----------------------------------------------------------------------------------------
def _check(streams: Sequence[Stream], perturb: Mapping | None, num_landmarks: int) -> None:
    """Raise on what no stream can fix: duplicate names, perturbations of unknown streams, a SLAM
    model without landmark columns."""
    names = [s.name for s in streams]
    if len(set(names)) != len(names):
        raise ValueError(f"streams: names must be unique, got {names}")
    for k in (perturb or {}):
        check_choice(k, "perturb", names)
    if any(s.model.in_state for s in streams) and num_landmarks == 0:
        raise ValueError("num_landmarks: a stream's model is in SLAM mode; give the number of landmarks")


def _predict(ekf: BatchedEKF, motion: DiffDrive, step: _Step, u: torch.Tensor, valid: torch.Tensor,
             all_valid: np.ndarray, xs: list[torch.Tensor]) -> None:
    """The prediction (Eq. 12) from ``step.prev`` to ``step.k``; a composite one records the poses
    it passes (as predicted) in ``xs``, except step k's, which is recorded after its updates."""
    k = step.k
    if k == step.prev + 1:
        ekf.predict(motion, u[:, k], None if all_valid[k] else valid[:, k])
        return
    for sl in step.windows:
        poses = ekf.predict_steps(motion, u[:, sl], None if all_valid[sl].all() else valid[:, sl])
        xs.extend(poses.unbind(1))
    if step.windows:
        xs.pop()


def _held_times(grid: TimeGrid, dtype: torch.dtype, dev: torch.device) -> torch.Tensor:
    """(B, T) grid times with padding holding the last valid time: a window's elapsed time ends at
    the trajectory's last valid step."""
    T = grid.num_steps
    last = torch.where(grid.valid, torch.arange(T, device=grid.valid.device), 0).cummax(1).values
    return torch.nan_to_num(grid.t.gather(1, last), nan=0.0).to(device=dev, dtype=dtype)


def run_filter(
    grid: TimeGrid,
    motion: DiffDrive,
    x0: torch.Tensor,
    P0: torch.Tensor,
    streams: Sequence[Stream] = (),
    *,
    perturb: Mapping[str, PerturbSpec] | None = None,
    seed: int = 0,
    num_landmarks: int = 0,
    reacquire: Reacquire | None = None,
    record_cov: bool = True,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
    layout: str = "auto",
    compile: bool = False,
    progress: bool = False,
    first_estimates: bool = False,
) -> FilterResult:
    """Run the batched EKF over every trajectory of ``grid`` with the given measurement streams.

    Each step: predict with the step's wheel travels (Eq. 12), then the updates of each stream's
    slots in the order the streams are given (Eq. 13, gated per stream). A stream with ``offset``
    updates through :class:`~ssavlad_torch.observation.OffsetPositionFix`. A stream with ``bias``
    (:class:`~ssavlad_torch.fusion.GaussMarkov`) gets two bias columns in the state, after the
    landmarks, decayed over the elapsed time before each step's updates and added to its fixes
    (:class:`~ssavlad_torch.observation.Biased`).

    Args:
        grid: from :func:`~ssavlad_torch.fusion.make_grid` (B trajectories, T steps).
        motion: the motion model.
        x0: (B, 3) initial poses; P0: (B, 3, 3) or (3, 3).
        streams: measurement sources (:class:`~ssavlad_torch.fusion.Stream`), each with B trajectories.
        perturb: per stream name, a :class:`~ssavlad_torch.fusion.Perturbation` for every
            trajectory, or a sequence of B (one per trajectory, ``None`` for none).
        seed: seeds the perturbations.
        num_landmarks: EKF-SLAM state size L (streams whose model is in SLAM mode need it).
        reacquire: heading-loss handling (None: off).
        record_cov: keep the pose covariance of every step. This predicts one step at a time;
            False predicts the steps between measurements together (exact, see
            :meth:`~ssavlad_torch.ekf.BatchedEKF.predict_steps`, and several times faster).
        dtype, device, layout, compile: of the filter (:class:`~ssavlad_torch.ekf.BatchedEKF`).
        progress: show a tqdm bar over time steps.
        first_estimates: EKF-SLAM with first-estimates Jacobians (FEJ-EKF,
            :mod:`ssavlad_torch.ekf.first_estimates`); needs ``num_landmarks``.

    Returns:
        :class:`FilterResult`.
    """
    _check(streams, perturb, num_landmarks)
    gen = torch.Generator().manual_seed(int(seed))
    binned = [_bin(grid, s, (perturb or {}).get(s.name), gen) for s in streams]
    dev = torch.device(device) if device is not None else grid.t.device
    B, T = grid.batch_size, grid.num_steps
    x0 = as_tensor(x0, "x0")
    bias_start = x0.shape[1] + 2 * int(num_landmarks)  # bias columns follow the pose and the landmarks
    runs, bias_cov, re_hook = _stream_runs(binned, reacquire, bias_start, B, dtype, dev)
    ekf = BatchedEKF(x0, P0, num_landmarks=num_landmarks, bias_cov=bias_cov, dtype=dtype, device=dev,
                     layout=layout, compile=compile, first_estimates=first_estimates)
    schedule = _schedule([bs.n_slots for bs in binned], B, T, record_cov)
    xs, Ps = _execute(schedule, ekf, motion, grid, runs, dtype, dev, record_cov=record_cov, progress=progress)
    return _result(grid, ekf, runs, re_hook, xs, Ps if record_cov else None, dev, num_landmarks=num_landmarks)


def _execute(
    schedule: Sequence[_Step], ekf: BatchedEKF, motion: DiffDrive, grid: TimeGrid, runs: Sequence[_StreamRun],
    dtype: torch.dtype, dev: torch.device, *, record_cov: bool, progress: bool,
) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Execute the schedule on ``ekf``: at each step the prediction (Eq. 12), the hooks' time update
    over the elapsed time, the streams' updates (Eq. 13), then the pose is recorded.

    Returns:
        T poses (B, 3) and, with ``record_cov``, T pose covariances (B, 3, 3) (else empty).
    """
    hooks = list({id(h): h for r in runs for h in r.hooks}.values())  # each once, in stream order
    t_grid = _held_times(grid, dtype, dev)
    u = grid.u.to(device=dev, dtype=dtype)
    valid = grid.valid.to(dev)
    all_valid = grid.valid.all(0).cpu().numpy()
    xs: list[torch.Tensor] = []
    Ps: list[torch.Tensor] = []
    bar = tqdm(total=grid.num_steps, disable=not progress, desc="filter", unit="step")
    for step in schedule:
        k, prev = step.k, step.prev
        _predict(ekf, motion, step, u, valid, all_valid, xs)
        bar.update(k - prev + (k == 0))
        if k > prev:
            elapsed = t_grid[:, k] - t_grid[:, prev]
            for h in hooks:
                h.elapse(ekf, elapsed)
        for i, s in step.updates:
            runs[i].update(ekf, k, s)
        xs.append(ekf.x[:, :3].clone())
        if record_cov:
            Ps.append(ekf.P[:, :3, :3].clone())
    bar.close()
    return xs, Ps


def _result(
    grid: TimeGrid, ekf: BatchedEKF, runs: Sequence[_StreamRun], re_hook: _ReacquireHook | None,
    xs: list[torch.Tensor], Ps: list[torch.Tensor] | None, dev: torch.device, *, num_landmarks: int,
) -> FilterResult:
    """The :class:`FilterResult` of a finished run: the T recorded poses ``xs`` (B, 3) and pose
    covariances ``Ps`` (B, 3, 3) (None: not recorded), each stream's diagnostics and counts, the SLAM
    map."""
    lms = lcov = linit = None
    if num_landmarks:
        lms, lcov = ekf.landmarks()
        linit = ekf.initialized.clone()
    no_reacq = torch.zeros(grid.batch_size, dtype=torch.long, device=dev)
    return FilterResult(
        t=grid.t.to(dev), valid=grid.valid.to(dev), x=torch.stack(xs, 1),
        P=None if Ps is None else torch.stack(Ps, 1),
        nis={r.name: r.nis for r in runs}, log_likelihood={r.name: r.log_likelihood for r in runs},
        accepted={r.name: r.accepted for r in runs},
        counts={r.name: r.counts() for r in runs},
        reacquisitions=re_hook.count if re_hook is not None else no_reacq,
        landmarks=lms, landmark_cov=lcov, landmark_initialized=linit, filter=ekf,
    )
