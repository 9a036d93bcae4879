"""Fusion: odometry on a common time grid, measurement streams binned onto it, one batched EKF.

The data flow, one module per stage:

1. **grid** (:mod:`.grid`): :func:`make_grid` integrates each trajectory's odometry into wheel
   travels per grid step of ``dt`` seconds, the inputs of the prediction (Eq. 12), and pads the
   trajectories to a common length T with a validity mask (:class:`TimeGrid`, (B, T)).
2. **streams** (:mod:`.streams`): a :class:`Stream` holds the time-stamped measurements of one
   source for every trajectory (position fixes from vision retrieval or the WSN centroid, pose
   fixes, landmark sightings), each with its own covariance. A :class:`Perturbation` may switch it
   off, silence it, drop or corrupt events (seeded). Its kept events are binned onto the grid: an
   event at time ``t`` is applied at the end of the step that contains it (the first grid time
   >= ``t``, :func:`bin_times`); several events of a stream in one step become slots (B, T, S).
3. **policies** (:mod:`.policies`): per-source behaviour during a run, each through one hook the
   runner calls: :class:`GaussMarkov` (a time-correlated fix error as two state columns, decayed
   over the elapsed time), :class:`AdaptiveNoise` (R scaled from the innovations), and
   :class:`Reacquire` (after ``after`` consecutive gate rejections, e.g. a heading loss after a
   long stretch without landmarks, the pose covariance is inflated so the next measurements are
   accepted again).
4. **schedule and filter** (:mod:`.runner`): :func:`run_filter` builds once the list of steps to
   visit, each with its prediction (one step, or a composite window over steps without
   measurements) and its (stream, slot) updates, then runs the
   :class:`~ssavlad_torch.ekf.BatchedEKF` over all trajectories at once: predict (Eq. 12), the
   policies' time update, the updates (Eq. 13), record. Seeds are just more trajectories
   (:meth:`TimeGrid.repeat`, :meth:`Stream.repeat`). It returns a :class:`FilterResult`: pose
   estimates, covariances, per-stream diagnostics (NIS, accepted / rejected counts), and the
   landmark estimates in EKF-SLAM mode.

:func:`dead_reckoning` is the odometry alone; :func:`odometry_offsets` gives the body-frame point a
windowed fix (the WSN centroid) describes.

Shapes: B trajectories, T grid steps, E events per trajectory, S slots per step, m measurement
components, L landmarks.

>>> import numpy as np, torch
>>> from ssavlad_torch.datasets.types import Odometry
>>> from ssavlad_torch.motion import DiffDrive
>>> from ssavlad_torch.observation import PositionFix
>>> od = Odometry(t=np.arange(0.0, 10.1, 0.1), v=np.full(101, 0.5), omega=np.zeros(101))
>>> grid = make_grid([od], dt=0.1, wheel_base=0.3)                         # 1. (B=1, T=101)
>>> fix = Stream.from_lists("fix", [np.arange(1.0, 10.5, 1.0)], [np.c_[0.5 * np.arange(1.0, 10.5, 1.0),
...                         np.zeros(10)]], 0.01 * np.eye(2), PositionFix())  # 2. binned inside run_filter
>>> res = run_filter(grid, DiffDrive(0.3), torch.zeros(1, 3), 1e-4 * torch.eye(3), [fix])  # 4.
>>> res.x.shape, int(res.counts["fix"]["accepted"][0])
(torch.Size([1, 101, 3]), 10)
>>> round(float(res.x[0, -1, 0]), 6)
5.0
"""

from __future__ import annotations

from .grid import TimeGrid, bin_times, dead_reckoning, make_grid, odometry_offsets
from .policies import AdaptiveNoise, GaussMarkov, Reacquire
from .runner import FilterResult, run_filter
from .streams import Perturbation, Stream

__all__ = [
    "TimeGrid",
    "make_grid",
    "Stream",
    "Perturbation",
    "Reacquire",
    "AdaptiveNoise",
    "GaussMarkov",
    "FilterResult",
    "run_filter",
    "dead_reckoning",
    "bin_times",
    "odometry_offsets",
]
