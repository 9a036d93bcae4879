"""The shared-map EKF-SLAM run: every robot of a group in ONE state
(:class:`~ssavlad_torch.ekf.slam_joint.JointSLAM`).

:func:`run_joint_slam` is :func:`~ssavlad_torch.fusion.run_filter` for a range-bearing SLAM stream
whose trajectories are grouped: trajectory ``b = g R + r`` is robot ``r`` of group ``g``, and the
robots of a group share one landmark map. The same schedule (composite predictions between steps
with sightings), the same binning of the sightings onto the grid, and at each step the sightings
of all robots in slot order (slot 0 of every robot, then slot 1, ...), each gated. The
re-acquisition policy (:class:`~ssavlad_torch.fusion.Reacquire`) counts rejections per robot.

Cooperative sightings: a stream event whose ``landmark`` index is ``L + j`` is a sighting of robot
``j`` of the same group (:meth:`~ssavlad_torch.ekf.slam_joint.JointSLAM.sight`), gated as the
landmark sightings. It is used only while robot ``j``'s own grid is valid at that step, and not by
the re-acquisition count (a rejected sighting of another robot may be that robot's error, not the
sighting robot's); its counts are ``counts["robots"]`` (``dropped``: robot j off its grid, or a
robot's sighting of itself). ``known_landmarks`` gives a known map (the poses alone are estimated).
All robots of a group share one clock: step k is the same time for each (the caller's grid).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tqdm import tqdm

from ..ekf.slam_joint import JointSLAM
from ..geometry import POSE_DIM
from ..motion import DiffDrive
from .grid import TimeGrid
from .policies import Reacquire
from .runner import _schedule
from .streams import Stream, _bin

__all__ = ["JointSLAMResult", "run_joint_slam"]


@dataclass
class JointSLAMResult:
    """Output of :func:`run_joint_slam` (B = G R trajectories).

    Attributes:
        x: (B, T, 3) pose estimates after each step's updates.
        landmarks, landmark_cov, landmark_initialized: (G, L, 2), (G, L, 2, 2), (G, L).
        counts: ``{stream name: {"initialized", "accepted", "rejected": (B,)}}`` sightings per
            trajectory (as :class:`~ssavlad_torch.fusion.FilterResult`'s).
        reacquisitions: (B,).
        filter: the final :class:`~ssavlad_torch.ekf.slam_joint.JointSLAM`.
    """

    x: torch.Tensor
    landmarks: torch.Tensor
    landmark_cov: torch.Tensor
    landmark_initialized: torch.Tensor
    counts: dict[str, dict[str, torch.Tensor]]
    reacquisitions: torch.Tensor
    filter: JointSLAM


def _step_events(has: torch.Tensor, G: int, R: int) -> tuple[torch.Tensor, torch.Tensor]:
    """One step's sightings (B, S) in slot order, compacted per group: ``order`` (G, S R) flat
    indices ``s R + r`` (present ones first) and ``count`` (G,)."""
    S = has.shape[1]
    flat = has.reshape(G, R, S).transpose(1, 2).reshape(G, S * R)
    order = torch.argsort((~flat).to(torch.int8), dim=1, stable=True)
    return order, flat.sum(1)


def _count(cnt: dict[str, torch.Tensor], one: torch.Tensor, d: dict[str, torch.Tensor], is_rob: torch.Tensor,
           drop: torch.Tensor) -> None:
    """Add one slot's outcomes to the per-robot counts (``one``: (G, R) the sighting robot)."""
    rej = d["active"] & ~d["accepted"]
    for key, val in (("initialized", d["initialized"]), ("accepted", d["accepted"] & ~is_rob),
                     ("rejected", rej & ~is_rob), ("r_accepted", d["accepted"] & is_rob),
                     ("r_rejected", rej & is_rob), ("r_dropped", drop)):
        cnt[key] += (one & val[:, None]).long()


def _sight_step(slam: JointSLAM, b, k: int, Rb: torch.Tensor, valid: torch.Tensor, run: torch.Tensor,
                cnt: dict[str, torch.Tensor], reacquire: Reacquire | None,
                Qre: torch.Tensor | None) -> torch.Tensor:
    """Step ``k``'s sightings of every group, in slot order; returns the re-acquisition run counts
    (G, R) (``cnt`` is updated in place)."""
    G, R, L = slam.G, slam.R, slam.L
    gi = torch.arange(G, device=slam.device)
    order, count = _step_events(b.has[:, k, :int(b.n_slots[k])], G, R)
    for j in range(int(count.max())):
        r, s = order[:, j] % R, order[:, j] // R
        bb = gi * R + r
        target = b.landmark[bb, k, s]
        is_rob = target >= L
        other = (target - L).clamp(0, R - 1)
        drop = (j < count) & is_rob & ~(valid[gi, other, k] & (other != r))
        d = slam.sight(r, target, b.z[bb, k, s], Rb[bb, k, s], (j < count) & ~drop, gate=b.stream.gate)
        one = torch.nn.functional.one_hot(r, R).bool()
        _count(cnt, one, d, is_rob, drop)
        if Qre is not None:  # landmark sightings only (module docstring)
            one = one & ~is_rob[:, None]
            rej = d["active"] & ~d["accepted"]
            run = torch.where(one & d["accepted"][:, None], 0, run + (one & rej[:, None]).long())
            trig = run >= reacquire.after
            if bool(trig.any()):
                slam.add_pose_noise(Qre, trig)
                cnt["reacq"] += trig.long()
                run = torch.where(trig, 0, run)
    return run


def run_joint_slam(grid: TimeGrid, motion: DiffDrive, x0: torch.Tensor, P0: torch.Tensor, stream: Stream, *,
                   num_landmarks: int, groups: int = 1, reacquire: Reacquire | None = None,
                   known_landmarks: torch.Tensor | None = None,
                   dtype: torch.dtype = torch.float64, device: torch.device | str | None = None,
                   progress: bool = False) -> JointSLAMResult:
    """Shared-map EKF-SLAM over ``grid``'s B trajectories, in ``groups`` groups of B / groups robots.

    Args:
        grid: the time grid (B trajectories, T steps).
        motion: the motion model (``propagate``).
        x0: (B, 3) initial poses; P0: (3, 3) or (B, 3, 3).
        stream: range-bearing sightings (B trajectories, ``landmark`` indices, per-event or one R):
            index ``i < L`` a landmark, ``L + j`` robot j of the same group (module docstring);
            its model is not used (the joint filter has its own).
        num_landmarks: L, landmarks per group.
        groups: G; B must be a multiple.
        reacquire: heading-loss handling per robot (None: off).
        known_landmarks: (L, 2) a known map, or None (EKF-SLAM).
        dtype, device: of the filter (device: the grid's by default).

    Returns:
        :class:`JointSLAMResult`.
    """
    B, T = grid.batch_size, grid.num_steps
    if groups < 1 or B % groups:
        raise ValueError(f"groups: expected a divisor of the {B} trajectories, got {groups}")
    if stream.landmark is None:
        raise ValueError(f"stream {stream.name!r}: a SLAM stream needs landmark indices")
    G, R = groups, B // groups
    L = int(num_landmarks)
    used = stream.landmark[stream.valid] if stream.valid.any() else stream.landmark[:0]
    if used.numel() and (int(used.min()) < 0 or int(used.max()) >= L + R):
        raise ValueError(f"stream {stream.name!r}: landmark indices must lie in [0, L + R = {L + R}) (L "
                         f"landmarks, then the group's R robots), got {int(used.min())}..{int(used.max())}")
    dev = torch.device(device) if device is not None else grid.t.device
    b = _bin(grid, stream, None, torch.Generator().manual_seed(0)).to(dev, dtype)
    P0 = torch.as_tensor(P0, dtype=dtype, device=dev).expand(B, POSE_DIM, POSE_DIM)
    x0 = torch.as_tensor(x0, dtype=dtype, device=dev).reshape(G, R, POSE_DIM)
    slam = JointSLAM(x0, P0.reshape(G, R, POSE_DIM, POSE_DIM), L, dtype=dtype, device=dev,
                     known_landmarks=known_landmarks)
    u, valid = grid.u.to(dev, dtype).reshape(G, R, T, 2), grid.valid.to(dev).reshape(G, R, T)
    Rb = b.R if b.stream.per_event_R else b.R.expand(B, T, max(b.z.shape[2], 1), 2, 2)
    Qre = None if reacquire is None else torch.diag(
        torch.tensor([reacquire.var_xy, reacquire.var_xy, reacquire.var_theta], dtype=dtype, device=dev))
    run = torch.zeros(G, R, dtype=torch.long, device=dev)
    cnt = {k: torch.zeros(G, R, dtype=torch.long, device=dev)
           for k in ("initialized", "accepted", "rejected", "reacq", "r_accepted", "r_rejected", "r_dropped")}
    xs: list[torch.Tensor] = []
    bar = tqdm(total=T, disable=not progress, desc="joint slam", unit="step")
    for step in _schedule([b.n_slots], B, T, False):
        k = step.k
        if k == step.prev + 1:
            slam.predict(motion, u[:, :, k:k + 1], valid[:, :, k:k + 1])
        for sl in step.windows:
            poses = slam.predict(motion, u[:, :, sl], valid[:, :, sl])
            xs.extend(poses.reshape(B, -1, POSE_DIM).unbind(1))
        if step.windows:
            xs.pop()
        bar.update(k - step.prev + (k == 0))
        if int(b.n_slots[k]):
            run = _sight_step(slam, b, k, Rb, valid, run, cnt, reacquire, Qre)
        xs.append(slam.poses().reshape(B, POSE_DIM).clone())
    bar.close()
    lm, lcov = slam.landmarks()
    counts = {stream.name: {k: cnt[k].reshape(B) for k in ("initialized", "accepted", "rejected")}}
    if used.numel() and int(used.max()) >= L:
        counts["robots"] = {k: cnt["r_" + k].reshape(B) for k in ("accepted", "rejected", "dropped")}
    return JointSLAMResult(x=torch.stack(xs, 1), landmarks=lm, landmark_cov=lcov,
                           landmark_initialized=slam.initialized.clone(), counts=counts,
                           reacquisitions=cnt["reacq"].reshape(B), filter=slam)
