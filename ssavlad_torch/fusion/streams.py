"""Measurement streams and their binning onto the time grid.

A :class:`Stream` holds the time-stamped measurements of one source for every trajectory (position
fixes from vision retrieval or the WSN centroid, pose fixes, landmark sightings), each with its own
covariance. A :class:`Perturbation` switches a source off, silences it, drops a fraction of its
events or corrupts a fraction with outliers (seeded), to test robustness.

Binning (:func:`_bin`) places each kept event at the end of the grid step that contains it (the
first grid time >= its time, :func:`~ssavlad_torch.fusion.bin_times`); several events of a stream
in one step become "slots", applied one after the other.

Shapes: B trajectories, E events per trajectory, T grid steps, S slots per step, m measurement
components.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace
from typing import Callable, Sequence

import numpy as np
import torch

from .._checks import as_tensor, check_shape
from ..datasets.types import Sightings
from ..ekf import UpdateMethod
from ..observation import ObservationModel, PositionFix
from .grid import TimeGrid, bin_times
from .policies import AdaptiveNoise, GaussMarkov

__all__ = ["Stream", "Perturbation"]

logger = logging.getLogger(__name__)

def _pad(seqs: Sequence, name: str, trailing: tuple[int, ...], dtype: torch.dtype,
         fill: float) -> torch.Tensor:
    """Per-trajectory arrays (E_b, *trailing) -> one (B, max E_b, *trailing) tensor, ``fill`` after
    each row's end."""
    arrs = [torch.as_tensor(np.asarray(s) if not torch.is_tensor(s) else s).to(dtype) for s in seqs]
    for b, a in enumerate(arrs):
        if tuple(a.shape[1:]) != trailing:
            want = f"(E, {', '.join(map(str, trailing))})" if trailing else "(E,)"
            raise ValueError(f"{name}[{b}]: expected shape {want}, got {tuple(a.shape)}")
    E = max([a.shape[0] for a in arrs] + [0])
    out = torch.full((len(arrs), E, *trailing), fill, dtype=dtype)
    for b, a in enumerate(arrs):
        out[b, : a.shape[0]] = a
    return out


def _check_offset(name: str, model: ObservationModel, offset: Sequence, t: torch.Tensor,
                  valid: torch.Tensor) -> torch.Tensor:
    """Pad and check a stream's per-event body-frame offsets: (B, E, 2)."""
    if not isinstance(model, PositionFix):
        raise ValueError(f"{name}: offsets apply to PositionFix streams, not {type(model).__name__}")
    off = _pad(offset, f"{name}.offset", (2,), torch.float64, 0.0)
    if off.shape[:2] != t.shape:
        raise ValueError(f"{name}: t and offset differ in length per trajectory")
    bad = (~torch.isfinite(off).all(-1) & valid).nonzero()
    if len(bad):
        b, e = (int(v) for v in bad[0])
        raise ValueError(f"{name}.offset[{b}][{e}]: not finite ({len(bad)} such events)")
    return off


@dataclass
class Stream:
    """Time-stamped measurements of one source, for every trajectory (padded).

    Build with :meth:`from_lists` (one array per trajectory). ``model`` is the observation model
    (:class:`~ssavlad_torch.observation.PositionFix` for vision / WSN fixes, ``PoseFix``,
    ``RangeBearing`` or ``LandmarkPose`` for sightings, with a known map or in SLAM mode).

    Attributes:
        name: the source's name (``"wsn"``, ``"vision"``, ``"landmarks"``), keys the diagnostics.
        t: (B, E) event times (s).
        z: (B, E, m) measurements (NaN components are missing).
        R: (m, m) shared or (B, E, m, m) per-event covariance.
        valid: (B, E) bool.
        model: the observation model.
        landmark: (B, E) landmark index for landmark models, else None.
        gate: chi-square gate probability for this stream, or None.
        adaptive: innovation-based R scaling (:class:`~ssavlad_torch.fusion.AdaptiveNoise`), or None.
        offset: (B, E, 2) for a :class:`~ssavlad_torch.observation.PositionFix` stream whose fixes
            measure a point at a body-frame offset from the robot (a windowed WSN centroid: see
            :func:`~ssavlad_torch.fusion.odometry_offsets`); each update then uses
            :class:`~ssavlad_torch.observation.OffsetPositionFix`. None: the fixes are of the robot.
        bias: the fixes' time-correlated error as a state (:class:`~ssavlad_torch.fusion.GaussMarkov`,
            position fixes only), or None (R covers the whole error).
        update: a robust or iterated measurement update for this stream
            (:class:`~ssavlad_torch.ekf.UpdateMethod`), or None (Eq. 13).

    >>> s = Stream.from_lists("fix", [[0.5, 1.0], [2.0]], [[[0, 0], [1, 0]], [[2, 1]]], 0.1 * np.eye(2),
    ...                       PositionFix())
    >>> s.z.shape, s.valid.tolist()
    (torch.Size([2, 2, 2]), [[True, True], [True, False]])
    """

    name: str
    t: torch.Tensor
    z: torch.Tensor
    R: torch.Tensor
    valid: torch.Tensor
    model: ObservationModel
    landmark: torch.Tensor | None = None
    gate: float | None = None
    adaptive: AdaptiveNoise | None = None
    offset: torch.Tensor | None = None
    bias: GaussMarkov | None = None
    update: UpdateMethod | None = None

    def __post_init__(self) -> None:
        if self.bias is not None and not isinstance(self.model, PositionFix):
            raise ValueError(f"{self.name}: a bias state applies to PositionFix streams, "
                             f"not {type(self.model).__name__}")

    @classmethod
    def from_lists(
        cls,
        name: str,
        t: Sequence,
        z: Sequence,
        R: np.ndarray | torch.Tensor | Sequence,
        model: ObservationModel,
        *,
        landmark: Sequence | None = None,
        gate: float | None = None,
        adaptive: AdaptiveNoise | None = None,
        offset: Sequence | None = None,
        bias: GaussMarkov | None = None,
    ) -> "Stream":
        """Pad per-trajectory arrays: ``t[b]`` (E_b,), ``z[b]`` (E_b, m), ``landmark[b]`` (E_b,),
        ``offset[b]`` (E_b, 2); ``R`` is (m, m) or a list of (E_b, m, m)."""
        m = model.dim
        tt = _pad(t, f"{name}.t", (), torch.float64, float("nan"))
        zz = _pad(z, f"{name}.z", (m,), torch.float64, float("nan"))
        if zz.shape[:2] != tt.shape:
            raise ValueError(f"{name}: t and z differ in length per trajectory")
        lens = (~torch.isnan(tt)).sum(1)
        valid = torch.arange(tt.shape[1])[None, :] < lens[:, None]
        if not isinstance(R, (list, tuple)):  # one (m, m) for every event; a list is per trajectory
            RR = as_tensor(np.asarray(R) if not torch.is_tensor(R) else R, f"{name}.R", dtype=torch.float64)
            check_shape(RR, f"{name}.R", (m, m))
        else:
            RR = _pad(R, f"{name}.R", (m, m), torch.float64, 0.0)
        lm = None
        if model.uses_landmark:
            if landmark is None:
                raise ValueError(f"{name}: {type(model).__name__} needs landmark indices")
            lm = _pad(landmark, f"{name}.landmark", (), torch.long, -1)
        off = None if offset is None else _check_offset(name, model, offset, tt, valid)
        return cls(name=name, t=tt, z=zz, R=RR, valid=valid, model=model, landmark=lm, gate=gate,
                   adaptive=adaptive, offset=off, bias=bias)

    @classmethod
    def from_sightings(
        cls,
        name: str,
        sightings: Sequence[Sightings | None],
        model: ObservationModel,
        R: np.ndarray | torch.Tensor | Sequence,
        *,
        gate: float | None = None,
    ) -> "Stream":
        """A landmark stream from per-trajectory :class:`~ssavlad_torch.datasets.types.Sightings`.

        For a 2-component model (:class:`~ssavlad_torch.observation.RangeBearing`) ``z`` is
        (range, bearing); for a 3-component one (:class:`~ssavlad_torch.observation.LandmarkPose`,
        Eq. 20) it is the landmark's position in the robot frame ``r (cos b, sin b)`` and
        ``rel_theta`` (NaN where the sensor gives none: that component is then missing).
        """
        if model.dim not in (2, 3) or not model.uses_landmark:
            raise ValueError(f"model: expected RangeBearing or LandmarkPose, got {model!r}")
        ts, zs, ls = [], [], []
        for s in sightings:
            if s is None:
                s = Sightings(t=np.zeros(0), landmark=np.zeros(0, np.int64), range=np.zeros(0),
                              bearing=np.zeros(0))
            if model.dim == 2:
                z = np.stack([s.range, s.bearing], 1)
            else:
                z = np.stack([s.range * np.cos(s.bearing), s.range * np.sin(s.bearing), s.rel_theta], 1)
            ts.append(s.t)
            zs.append(z)
            ls.append(s.landmark)
        return cls.from_lists(name, ts, zs, R, model, landmark=ls, gate=gate)

    @property
    def per_event_R(self) -> bool:
        """R is (B, E, m, m), one per event."""
        return self.R.ndim == 4

    def take(self, index: torch.Tensor | Sequence[int]) -> "Stream":
        """The stream of the trajectories ``index``, matching :meth:`~ssavlad_torch.fusion.TimeGrid.take`."""
        i = torch.as_tensor(index, dtype=torch.long)
        sel = lambda a: None if a is None else a[i]  # noqa: E731
        return replace(self, t=sel(self.t), z=sel(self.z), valid=sel(self.valid), landmark=sel(self.landmark),
                       R=sel(self.R) if self.per_event_R else self.R, offset=sel(self.offset),
                       bias=None if self.bias is None else self.bias.take(i))

    def repeat(self, n: int) -> "Stream":
        """``n`` copies of every trajectory, matching :meth:`~ssavlad_torch.fusion.TimeGrid.repeat`."""
        return self.take(torch.arange(self.t.shape[0]).repeat_interleave(n))


@dataclass(frozen=True)
class Perturbation:
    """Per-source corruption for robustness tests (seeded by :func:`~ssavlad_torch.fusion.run_filter`'s
    ``seed``).

    :func:`~ssavlad_torch.fusion.run_filter` takes one per stream (applied to every trajectory) or a
    sequence of B, one per trajectory, so different scenarios run side by side in one batch.

    Attributes:
        enabled: False switches the source off.
        drop_rate: fraction of events dropped at random.
        outlier_rate: fraction of (kept) events corrupted by additive noise.
        outlier_std: standard deviation of that noise per component (a float or one per component);
            e.g. 5 m on a position fix.
        silent_after: the source goes silent at this time (s, on the stream's clock): later events
            are dropped (a failing source), ``None``: never.
        seed: a trajectory's own random seed for its drops and outliers (so its draws do not depend
            on which other trajectories share the batch); ``None``: the run's generator.
    """

    enabled: bool = True
    drop_rate: float = 0.0
    outlier_rate: float = 0.0
    outlier_std: float | tuple[float, ...] = 5.0
    silent_after: float | None = None
    seed: int | None = None

    def __post_init__(self) -> None:
        for name in ("drop_rate", "outlier_rate"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"Perturbation.{name}: expected in [0, 1], got {v}")


#: One perturbation for every trajectory, a sequence of B (None: none for that one), or None.
PerturbSpec = Perturbation | Sequence[Perturbation | None] | None


def _perturb(stream: Stream, p: PerturbSpec,
             gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
    """Apply a perturbation (one for all trajectories, or one per trajectory).

    Returns:
        The (possibly corrupted) z (B, E, m), the kept-event mask (B, E) and (B,) counts ``events``,
        ``off``, ``silenced``, ``dropped``, ``corrupted``.
    """
    valid, z = stream.valid, stream.z
    B, m = valid.shape[0], z.shape[-1]
    zeros = torch.zeros(B, dtype=torch.long)
    counts = {"events": valid.sum(1)}
    counts.update({k: zeros.clone() for k in ("off", "silenced", "dropped", "corrupted")})
    if p is None:
        return z, valid, counts
    rows = [p] * B if isinstance(p, Perturbation) else list(p)
    if len(rows) != B:
        raise ValueError(f"perturb[{stream.name!r}]: expected one Perturbation or {B} (one per trajectory), "
                         f"got {len(rows)}")
    rows = [r if r is not None else Perturbation() for r in rows]
    col = lambda f: torch.tensor([f(r) for r in rows], dtype=torch.float64)[:, None]  # noqa: E731
    enabled = col(lambda r: float(r.enabled)) > 0
    counts["off"] = (valid & ~enabled).sum(1)
    keep = valid & enabled
    silent = col(lambda r: math.inf if r.silent_after is None else r.silent_after)
    late = keep & (stream.t >= silent)
    counts["silenced"] = late.sum(1)
    keep = keep & ~late
    row_gens = {i: torch.Generator().manual_seed(int(r.seed))
                for i, r in enumerate(rows) if r.seed is not None}

    def draw(fn: Callable[..., torch.Tensor], shape: torch.Size) -> torch.Tensor:
        # (B, ...) random numbers; seeded rows from their own generator
        out = fn(shape, generator=gen, dtype=torch.float64)
        for i, g in row_gens.items():  # once per run, not per step
            out[i] = fn(shape[1:], generator=g, dtype=torch.float64)
        return out

    drop_rate = col(lambda r: r.drop_rate)
    if bool((drop_rate > 0).any()):
        drop = (draw(torch.rand, valid.shape) < drop_rate) & keep
        counts["dropped"] = drop.sum(1)
        keep = keep & ~drop
    outlier_rate = col(lambda r: r.outlier_rate)
    if bool((outlier_rate > 0).any()):
        bad = (draw(torch.rand, valid.shape) < outlier_rate) & keep
        # (B, m): one standard deviation per trajectory and component
        std = torch.stack([torch.as_tensor(r.outlier_std, dtype=torch.float64).expand(m) for r in rows])
        noise = draw(torch.randn, z.shape) * std[:, None, :]
        z = torch.where(bad[..., None], z + noise, z)
        for d in stream.model.angle_dims:  # keep corrupted angles in range
            z[..., d] = torch.atan2(torch.sin(z[..., d]), torch.cos(z[..., d]))
        counts["corrupted"] = bad.sum(1)
    return z, keep, counts


@dataclass
class _Binned:
    """A stream's kept events on the grid: event (b, e) is slot s of step k."""

    stream: Stream
    z: torch.Tensor                  # (B, T, S, m), NaN where no event
    R: torch.Tensor                  # (m, m) or (B, T, S, m, m)
    landmark: torch.Tensor | None    # (B, T, S)
    offset: torch.Tensor | None      # (B, T, S, 2)
    has: torch.Tensor                # (B, T, S) bool: an event is there
    n_slots: np.ndarray              # (T,) slots used at each step (max over trajectories)
    counts: dict[str, torch.Tensor]  # (B,) each, see FilterResult.counts

    def to(self, device: torch.device, dtype: torch.dtype) -> "_Binned":
        """The same events with the tensors the filter reads on ``device`` (floats as ``dtype``)."""
        return replace(self, z=self.z.to(device=device, dtype=dtype), has=self.has.to(device),
                       R=self.R.to(device=device, dtype=dtype),
                       landmark=None if self.landmark is None else self.landmark.to(device),
                       offset=None if self.offset is None else self.offset.to(device=device, dtype=dtype))


def _slots(step: torch.Tensor, use: torch.Tensor, T: int) -> torch.Tensor:
    """(B, E) slot of each used event: its rank among its trajectory's events in the same step
    (stable, so in time order)."""
    B = step.shape[0]
    b_idx = torch.arange(B)[:, None].expand_as(step)
    key = torch.where(use, b_idx * (T + 1) + step, torch.full_like(step, B * (T + 1)))
    flat = key.reshape(-1)
    order = torch.argsort(flat, stable=True)
    sk = flat[order]
    first = torch.searchsorted(sk, sk, side="left")
    rank = torch.empty_like(flat)
    rank[order] = torch.arange(flat.numel()) - first
    return rank.reshape(step.shape)


def _bin(grid: TimeGrid, stream: Stream, p: PerturbSpec, gen: torch.Generator) -> _Binned:
    """Perturb ``stream`` (drawing from ``gen``) and place its kept events on ``grid``'s steps."""
    B, T = grid.batch_size, grid.num_steps
    if stream.t.shape[0] != B:
        raise ValueError(f"stream {stream.name!r}: has {stream.t.shape[0]} trajectories, the grid {B}")
    z, keep, counts = _perturb(stream, p, gen)
    step = bin_times(grid, stream.t, keep.to(grid.t.device)).cpu()
    counts["outside"] = (keep & (step < 0)).sum(1)
    n_out = int(counts["outside"].sum())
    if n_out:
        logger.info("stream %r: %d of %d events fall outside their trajectory's grid and are not used",
                    stream.name, n_out, int(keep.sum()))
    use = step >= 0
    m = stream.model.dim
    slot = _slots(step, use, T)
    S = int(slot[use].max()) + 1 if bool(use.any()) else 0
    bb, ee = use.nonzero(as_tuple=True)
    kk, ss = step[bb, ee], slot[bb, ee]
    zb = torch.full((B, T, S, m), float("nan"), dtype=torch.float64)
    zb[bb, kk, ss] = z[bb, ee]
    has = torch.zeros(B, T, S, dtype=torch.bool)
    has[bb, kk, ss] = True
    if stream.per_event_R:
        Rb = torch.zeros(B, T, S, m, m, dtype=torch.float64)
        Rb[..., range(m), range(m)] = 1.0  # identity where no event: keeps the unused slots harmless
        Rb[bb, kk, ss] = stream.R[bb, ee]
    else:
        Rb = stream.R
    lm = None
    if stream.landmark is not None:
        lm = torch.zeros(B, T, S, dtype=torch.long)
        lm[bb, kk, ss] = stream.landmark[bb, ee]
    off = None
    if stream.offset is not None:
        off = torch.zeros(B, T, S, 2, dtype=torch.float64)
        off[bb, kk, ss] = stream.offset[bb, ee]
    n_slots = has.any(0).sum(-1).numpy() if S else np.zeros(T, dtype=np.int64)
    counts["applied"] = use.sum(1)
    return _Binned(stream, zb, Rb, lm, off, has, n_slots, counts)
