"""Cooperative sightings on MRCLAM (evaluation): the robots' range-bearing sightings of each other
(``RobotLog.robot_sightings``) as relative measurements between two poses of ONE joint state
(:class:`~ssavlad_torch.ekf.slam_joint.JointSLAM`, :func:`~ssavlad_torch.fusion.joint_slam.run_joint_slam`).

Two variants (``COOP_VARIANTS`` in :mod:`.mrclam`; ``ekf_range_bearing_coop`` is among the
default variants, ``ekf_slam_shared_coop`` is opt-in):

- ``ekf_range_bearing_coop``: the known map; the 5 poses in one state (5 x 3 + 15 x 2 columns, the
  landmark columns fixed with zero covariance), landmark and robot sightings;
- ``ekf_slam_shared_coop``: ``ekf_slam_shared`` (unknown landmarks, one shared map) plus the robot
  sightings.

A robot sighting uses the landmark sightings' noise unchanged (the same camera):
``sigma_range + sigma_range_per_m * r`` and ``sigma_bearing``, the same ``max_range`` and
chi-square gate; nothing is fitted here. Re-acquisition counts landmark sightings only.

**One clock.** A sighting at time t compares robot i's pose with robot j's pose at the same t, so
step k must be the same time for every robot. The other MRCLAM variants give each robot its own
grid starting at its own first sample (Dataset6: up to 4 s apart; a ``--time-fraction`` subset:
up to a minute). :func:`common_clock` puts every robot on one grid from the earliest start: robot
b stands still at its initial pose (ground truth at its first step, as elsewhere) until its own
start (rounded up to the next step, < ``dt`` later), its sightings before that start are not used,
and its errors are scored from that step on. ``ekf_range_bearing`` on this grid is the control:
the same filter without the robot sightings (``eval/mrclam_coop.py`` runs both).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from ..fusion import Reacquire, Stream
from ..fusion.joint_slam import JointSLAMResult, run_joint_slam
from ..observation import RangeBearing
from .mrclam import (
    COOP_VARIANTS,
    MrclamSetup,
    _range_bearing_stream,
    filter_robots,
    odometry_grid,
    robot_starts,
    truth_on_grid,
)

__all__ = ["common_clock", "robot_sighting_stream", "coop_stream", "run_coop_variant"]


def common_clock(setup: MrclamSetup) -> MrclamSetup:
    """``setup`` with every robot on one time grid (step k the same time for all; module docstring).

    Returns:
        A :class:`~.mrclam.MrclamSetup` whose ``grid`` starts at the earliest robot start; robot b's
        travels are zero, its ``truth_valid`` False and its sightings invalid before its first step
        ``k_b`` (its own start rounded up to the grid); ``x0[b]`` is the ground truth at ``k_b``.
    """
    robots = filter_robots(setup.dataset)
    start = np.array(robot_starts(robots))
    t0, dt = float(start.min()), setup.grid.dt
    first = np.ceil((start - t0) / dt - 1e-9).astype(np.int64)  # each robot's first step
    grid = odometry_grid(robots, setup.cfg, setup.grid.wheel_base, [t0] * len(robots),
                         t_end=[float(r.odometry.t[-1]) for r in robots])
    B, T = grid.batch_size, grid.num_steps
    steps = torch.arange(T)[None, :]
    kb = torch.as_tensor(first)[:, None]
    if bool((kb[:, 0] >= grid.valid.sum(1)).any()):
        raise ValueError(f"{setup.dataset.name}: a robot starts after another's grid ends")
    u = torch.where((steps <= kb)[..., None], torch.zeros((), dtype=grid.u.dtype), grid.u)
    grid = dataclasses.replace(grid, u=u)
    truth, ok = truth_on_grid(robots, grid)
    tv = ok & (steps >= kb) & grid.valid
    x0 = truth[torch.arange(B), kb[:, 0]]
    if bool(torch.isnan(x0).any()):
        raise ValueError(f"{setup.dataset.name}: no ground truth at some robot's first step")
    late = setup.s_t >= torch.as_tensor(start)[:, None]  # the sightings the robot's own grid uses
    return dataclasses.replace(setup, grid=grid, x0=x0, truth=truth, truth_valid=tv,
                               s_valid=setup.s_valid & late)


def robot_sighting_stream(setup: MrclamSetup) -> tuple[Stream, dict[str, torch.Tensor]]:
    """The robots' sightings of each other as a range-bearing stream whose ``landmark`` index is
    ``L + j`` for robot j (the :func:`~ssavlad_torch.fusion.joint_slam.run_joint_slam` convention),
    with the landmark sightings' noise.

    Only sightings of a robot of ``setup`` taken while both robots run (each robot's own start to
    its grid's end) are used; the rest are counted per sighting robot (B,): ``unknown_robot`` (a
    subject not among the setup's robots, e.g. under ``--robots``), ``not_running``.
    """
    robots, c = filter_robots(setup.dataset), setup.cfg.range_bearing
    names = [r.name for r in robots]
    L = len(setup.dataset.landmarks)
    index = {int(s): names.index(n) for s, n in setup.dataset.meta.get("robot_subjects", {}).items()
             if n in names}
    start = torch.as_tensor(robot_starts(robots))
    n = setup.grid.valid.sum(1)
    end = setup.grid.t[torch.arange(len(robots)), n - 1]
    ts, zs, tg, Rs = [], [], [], []
    unknown, off = torch.zeros(len(robots), dtype=torch.long), torch.zeros(len(robots), dtype=torch.long)
    for b, r in enumerate(robots):  # B <= 5 robots, once per run
        s = r.robot_sightings
        t = torch.as_tensor(s.t if s is not None else np.zeros(0))
        j = torch.as_tensor([index.get(int(k), -1) for k in (s.subject if s is not None else [])],
                            dtype=torch.long)
        rng = torch.as_tensor(s.range if s is not None else np.zeros(0))
        brg = torch.as_tensor(s.bearing if s is not None else np.zeros(0))
        known = j >= 0
        jj = j.clamp_min(0)
        running = (t >= torch.maximum(start[b], start[jj])) & (t <= torch.minimum(end[b], end[jj]))
        keep = known & running & (rng <= c.max_range if c.max_range is not None else True)
        unknown[b], off[b] = int((~known).sum()), int((known & ~running).sum())
        sr = c.sigma_range + c.sigma_range_per_m * rng[keep]
        R = torch.zeros(int(keep.sum()), 2, 2, dtype=torch.float64)
        R[:, 0, 0], R[:, 1, 1] = sr**2, c.sigma_bearing**2
        ts.append(t[keep])
        zs.append(torch.stack([rng[keep], brg[keep]], -1).reshape(-1, 2))
        tg.append(L + j[keep])
        Rs.append(R)
    stream = Stream.from_lists("robots", ts, zs, Rs, model=RangeBearing(), landmark=tg, gate=c.gate)
    return stream, {"unknown_robot": unknown, "not_running": off}


def coop_stream(setup: MrclamSetup) -> tuple[Stream, dict[str, torch.Tensor]]:
    """The landmark sightings (``ekf_range_bearing``'s stream, indices ``< L``) and the robot
    sightings (:func:`robot_sighting_stream`, ``L + j``) as one stream ``"landmarks"`` (in each step
    a robot's landmark sightings come first); the robot stream's drop counts."""
    lm = _range_bearing_stream(setup)
    rob, dropped = robot_sighting_stream(setup)
    B, E = lm.t.shape
    R = lm.R if lm.per_event_R else lm.R.expand(B, E, 2, 2)
    cat = {k: torch.cat([getattr(lm, k), getattr(rob, k)], 1) for k in ("t", "z", "valid", "landmark")}
    cat["R"] = torch.cat([R, rob.R.reshape(B, -1, 2, 2)], 1)
    cat["landmark"] = torch.where(cat["valid"], cat["landmark"], 0)
    return dataclasses.replace(lm, model=RangeBearing(), **cat), dropped


def run_coop_variant(
    setup: MrclamSetup, variant: str, *, progress: bool = False
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, JointSLAMResult, None]:
    """Run one cooperative variant for all robots (one joint state); the same return as
    :func:`.mrclam.run_variant`, on :func:`common_clock`'s grid. The result's ``counts["robots"]``
    holds the robot sightings' ``accepted``, ``rejected``, ``dropped`` and the stream's drop counts."""
    if variant not in COOP_VARIANTS:
        raise ValueError(f"variant: expected one of {list(COOP_VARIANTS)}, got {variant!r}")
    cs = common_clock(setup)
    stream, dropped = coop_stream(cs)
    lm = setup.dataset.landmarks
    known = torch.as_tensor(lm.xy, dtype=torch.float64) if variant == "ekf_range_bearing_coop" else None
    rc = cs.cfg.reacquire
    reacq = Reacquire(after=rc.after, var_xy=rc.var_xy, var_theta=rc.var_theta) if rc.enabled else None
    res = run_joint_slam(cs.grid, cs.motion, cs.x0, cs.P0, stream, num_landmarks=len(lm), groups=1,
                         reacquire=reacq, known_landmarks=known, progress=progress)
    res.counts.setdefault("robots", {}).update(dropped)
    return res.x[..., :2], cs.truth[..., :2], cs.truth_valid, res, None
