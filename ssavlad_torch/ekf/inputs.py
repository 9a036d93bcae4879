"""Argument checks of :class:`~ssavlad_torch.ekf.BatchedEKF`'s methods: each returns the argument
as a tensor of the filter's dtype and device, or raises ``ValueError`` naming it."""

from __future__ import annotations

import math
import weakref

import torch

from .._checks import as_tensor, check_finite, check_shape
from ..geometry import POSE_DIM
from . import _smallmat as sm

__all__ = ["motion_input", "pose_matrix", "batch_mask", "measurement", "model_input", "landmark_index",
           "check_covariance", "check_covariance_once", "check_finite_at"]


def motion_input(u, *, B: int, steps: bool, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """Motion inputs (B, k), or (B, W, k) for W ``steps``."""
    u = as_tensor(u, "u", dtype=dtype, device=device)
    if u.ndim != 2 + steps or u.shape[0] != B:
        raise ValueError(f"u: expected shape (B={B}, {'W, ' if steps else ''}k), got {tuple(u.shape)}")
    return u


def pose_matrix(Q, name: str, B: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """A (3, 3) or (B, 3, 3) pose covariance."""
    Q = as_tensor(Q, name, dtype=dtype, device=device)
    if Q.ndim == 2:
        check_shape(Q, name, (POSE_DIM, POSE_DIM))
    else:
        check_shape(Q, name, ("B", POSE_DIM, POSE_DIM), B=B)
    return Q


def batch_mask(mask, B: int, device: torch.device) -> torch.Tensor:
    """A (B,) per-trajectory mask."""
    mask = as_tensor(mask, "mask", device=device)
    check_shape(mask, "mask", ("B",), B=B)
    return mask


def measurement(z, R, mask, gate: float | None, *, B: int, m: int, dtype: torch.dtype, device: torch.device):
    """``z`` (B, m), ``R`` (m, m) or (B, m, m), and ``mask`` (B,) or (B, m) expanded to (B, m) bool
    (or None); ``gate`` must be a probability."""
    z = as_tensor(z, "z", dtype=dtype, device=device)
    check_shape(z, "z", ("B", m), B=B)
    R = as_tensor(R, "R", dtype=dtype, device=device)
    if R.ndim == 2:
        check_shape(R, "R", (m, m))
    else:
        check_shape(R, "R", ("B", m, m), B=B)
    if gate is not None and not 0.0 < float(gate) < 1.0:
        raise ValueError(f"gate: expected a probability in (0, 1), got {gate}")
    if mask is not None:
        mask = as_tensor(mask, "mask", device=device).bool()
        if mask.shape == (B,):
            mask = mask[:, None].expand(B, m)
        elif mask.shape != (B, m):
            raise ValueError(f"mask: expected shape (B={B},) or (B={B}, m={m}), got {tuple(mask.shape)}")
    return z, R, mask


def model_input(model, landmark, event, *, B: int, dtype: torch.dtype, device: torch.device):
    """The per-event input of a model that is not a landmark model: ``event`` (B, ...) or None;
    floating-point events must be finite and take the filter's dtype. For a landmark model, None
    (its input is ``landmark``, see :func:`landmark_index`)."""
    name = type(model).__name__
    if model.uses_landmark:
        if event is not None:
            raise ValueError(f"event: {name} is a landmark model; its per-event input is landmark=")
        return None
    if landmark is not None:
        raise ValueError(f"landmark: {name} is not a landmark model (a per-event input goes in event=)")
    if event is None:
        return None
    event = as_tensor(event, "event", device=device)
    if event.ndim == 0 or event.shape[0] != B:
        raise ValueError(f"event: expected shape (B={B}, ...), got {tuple(event.shape)}")
    if event.is_floating_point():
        event = event.to(dtype)
        check_finite(event, "event")
    return event


def landmark_index(landmark, model, present: torch.Tensor, num_landmarks: int, *, B: int,
                   device: torch.device) -> torch.Tensor:
    """The landmark index (B,) of a landmark model, as long and clamped into range; every
    trajectory with a present component (``present`` (B, m)) must index a landmark of the map, or
    of the state in SLAM mode (``num_landmarks`` columns)."""
    if landmark is None:
        raise ValueError(f"landmark: {type(model).__name__} needs a landmark index per trajectory (B,)")
    landmark = as_tensor(landmark, "landmark", device=device)
    check_shape(landmark, "landmark", ("B",), B=B)
    if landmark.is_floating_point() or landmark.dtype == torch.bool:
        raise ValueError(f"landmark: expected an integer tensor, got {landmark.dtype}")
    landmark = landmark.long()
    if model.in_state and num_landmarks == 0:
        raise ValueError(f"model: {model!r} is in SLAM mode but the filter has no landmark columns")
    n_lm = num_landmarks if model.in_state else model.table.shape[0]
    bad = present.any(-1) & ((landmark < 0) | (landmark >= n_lm))
    if bool(bad.any()):
        raise ValueError(f"landmark: {int(bad.sum())} active measurements index outside [0, {n_lm})")
    return landmark.clamp(0, max(n_lm - 1, 0))


def _where_bad(bad: torch.Tensor) -> str:
    """' (trajectory b)' for the first True of a (B,) flag, '' for a shared (0-dim) one."""
    if bad.ndim == 0:
        return ""
    return f" (trajectory {int(bad.nonzero()[0, 0])}; {int(bad.sum())} of {bad.numel()} trajectories)"


def check_covariance(M: torch.Tensor, name: str, *, definite: bool = True) -> None:
    """Raise unless the (m, m) or (B, m, m) ``M`` is finite, symmetric and positive definite
    (``definite``; else positive semi-definite), naming the first bad trajectory.

    Vectorised: one pass of entrywise tests and an unrolled Cholesky factorisation (:mod:`._smallmat`,
    each step one elementwise pass over the batch), then one host sync. Symmetry is to a relative
    ``sqrt(eps)`` of the largest entry; semi-definiteness is definiteness of ``M + sqrt(eps) s I``
    with ``s`` the largest diagonal entry (or the
    smallest normal number, so that a zero matrix is semi-definite).

    >>> check_covariance(torch.eye(2), "R")
    >>> check_covariance(-0.05 * torch.eye(2), "R")
    Traceback (most recent call last):
    ...
    ValueError: R: not positive definite (a Cholesky pivot <= 0)
    >>> check_covariance(torch.tensor([[1.0, 0.5], [0.0, 1.0]]), "R")
    Traceback (most recent call last):
    ...
    ValueError: R: not symmetric (|R - R^T| up to 0.5)
    """
    finite = torch.isfinite(M).all(-1).all(-1)
    Mf = torch.where(finite[..., None, None], M, torch.eye(M.shape[-1], dtype=M.dtype, device=M.device))
    tol = torch.finfo(M.dtype).eps ** 0.5 if M.is_floating_point() else 0.0
    asym_abs = (Mf - Mf.mT).abs().amax((-2, -1))
    asym = asym_abs > tol * Mf.abs().amax((-2, -1))
    if not definite:
        tiny = torch.finfo(M.dtype).tiny
        scale = Mf.diagonal(dim1=-2, dim2=-1).abs().amax(-1).clamp_min(tiny)
        Mf = Mf + (tol * scale)[..., None, None] * torch.eye(M.shape[-1], dtype=M.dtype, device=M.device)
    spd = sm.cholesky(sm.entries(Mf))[2] if M.shape[-1] else torch.ones_like(finite)
    fails = torch.stack(torch.broadcast_tensors(~finite, asym, ~spd))  # (3,) or (3, B)
    if not bool(fails.any()):  # the one host sync of a valid call
        return
    if bool(fails[0].any()):
        raise ValueError(f"{name}: holds NaN or inf{_where_bad(fails[0])}")
    if bool(fails[1].any()):
        worst = float(asym_abs.amax())
        raise ValueError(f"{name}: not symmetric (|{name} - {name}^T| up to {worst:.3g})"
                         f"{_where_bad(fails[1])}")
    kind = "definite" if definite else "semi-definite"
    raise ValueError(f"{name}: not positive {kind} (a Cholesky pivot <= 0){_where_bad(fails[2])}")


def check_covariance_once(original, M: torch.Tensor, name: str, seen: dict, *, definite: bool = True) -> None:
    """:func:`check_covariance` of ``M`` (``original`` converted), skipped when ``original`` is the
    very tensor last checked under ``name`` (a weak reference in ``seen``) and unmodified since (its
    version counter, bumped by every in-place write): a constant R passed at every step is checked
    once."""
    if isinstance(original, torch.Tensor):
        ref = seen.get(name)
        if ref is not None and ref[0]() is original and ref[1] == original._version:
            return
    check_covariance(M, name, definite=definite)
    if isinstance(original, torch.Tensor):
        seen[name] = (weakref.ref(original), original._version)


def check_finite_at(values: torch.Tensor, name: str, what: str, kind: str, step0: int,
                    use: torch.Tensor | None = None, *, stepped: bool = False,
                    allow_nan: bool = False) -> None:
    """Raise if ``values`` (B, ...) holds inf (or NaN, unless ``allow_nan``: there NaN means
    "missing") where ``use`` (broadcastable bool, default everywhere) is True, naming the first
    such trajectory, its component and the filter's step: ``kind`` step ``step0`` (plus the index
    along dimension 1 when ``stepped``: (B, W, ...) values of W steps). One host sync when all is
    well.

    A valid call costs one reduction, the sum (``nansum`` with ``allow_nan``): NaN and inf
    propagate through a sum, so a finite sum proves every value finite. A non-finite sum (a bad
    value, maybe where ``use`` is False, or an overflow of large finite values) runs the exact
    entrywise test, which alone raises (at every call it made the compiled filter step at B = 1e5
    2.6x slower, docs/benchmarks.md).

    >>> check_finite_at(torch.tensor([[0.1, 0.2], [float("inf"), 0.0]]), "u", "non-finite odometry",
    ...                 "predict", 7)
    Traceback (most recent call last):
    ...
    ValueError: u: non-finite odometry inf in trajectory 1, component 0 at predict step 7 (1 such values)
    """
    if values.is_floating_point() and math.isfinite(float(values.nansum() if allow_nan else values.sum())):
        return
    bad = torch.isinf(values) if allow_nan else ~torch.isfinite(values)
    if use is not None:
        bad = bad & use
    if not bool(bad.any()):
        return
    idx = bad.nonzero()[0].tolist()
    step = step0 + (idx[1] if stepped else 0)
    comp = idx[2:] if stepped else idx[1:]
    where = f", component {comp[0] if len(comp) == 1 else comp}" if comp else ""
    v = float(values[tuple(idx)])
    raise ValueError(f"{name}: {what} {v} in trajectory {idx[0]}{where} at {kind} step {step}"
                     f" ({int(bad.sum())} such values)")
