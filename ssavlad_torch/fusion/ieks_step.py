"""The step of the iterated extended Kalman smoother (:mod:`.ieks`): its size, and the line search
along the Gauss-Newton step (Saerkkae and Svensson 2020, "Levenberg-Marquardt and line-search
extended Kalman smoothers", ICASSP). Batched over trajectories, any device and dtype.
"""

from __future__ import annotations

from typing import Callable

import torch

from ..geometry import wrap_angle


def step_sizes(pose_a: torch.Tensor, pose_b: torch.Tensor, lm_a: torch.Tensor, lm_b: torch.Tensor,
               valid_vis: torch.Tensor, lm_ok: torch.Tensor) -> torch.Tensor:
    """(B,) each trajectory's largest change of a valid visited pose component or a known landmark
    coordinate, between poses (B, K, 3) and landmarks (B, L, 2); ``valid_vis`` (B, K), ``lm_ok`` (B, L)."""
    d = pose_b - pose_a
    d = torch.cat([d[..., :2], wrap_angle(d[..., 2:])], -1).abs().amax(-1)
    dp = torch.where(valid_vis, d, 0.0).amax(1)
    dl = torch.where(lm_ok[..., None], (lm_b - lm_a).abs(), 0.0)
    return torch.maximum(dp, dl.flatten(1).amax(1)) if dl.numel() else dp


def line_search(cost: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], pose_ref: torch.Tensor,
                lm_ref: torch.Tensor, lm_ok: torch.Tensor, pose_gn: torch.Tensor, lm_gn: torch.Tensor,
                frozen: torch.Tensor, max_halvings: int
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Backtracking along the Gauss-Newton step (Saerkkae and Svensson 2020): per trajectory the
    first of ``alpha = 1, 1/2, ..., 2^-max_halvings`` with ``cost(x_ref + alpha (x_gn - x_ref)) <
    cost(x_ref)``; ``cost(poses, lm)`` -> (B,), poses (B, K, 3), landmarks (B, L, 2). A landmark
    without a reference (``lm_ok`` False) takes its Gauss-Newton value. ``alpha = 1`` is ``x_gn``
    itself (bit for bit); trajectories in ``frozen`` (B,), and those whose cost falls at no alpha,
    keep ``x_ref`` (alpha 0).

    Returns poses (B, K, 3), landmarks (B, L, 2), alpha (B,), the cost there (B,)."""
    lm_cur = torch.where(lm_ok[..., None], lm_ref, lm_gn)
    d = pose_gn - pose_ref
    d = torch.cat([d[..., :2], wrap_angle(d[..., 2:])], -1)
    best = cost(pose_ref, lm_cur)
    alpha = torch.zeros_like(best)
    found = frozen.clone()
    pose, lm = pose_ref, lm_cur
    for h in range(int(max_halvings) + 1):  # a loop over step lengths, each batched over trajectories
        a = 0.5**h
        if h:
            p_c = pose_ref + a * d
            p_c = torch.cat([p_c[..., :2], wrap_angle(p_c[..., 2:])], -1)
            l_c = lm_cur + a * (lm_gn - lm_cur)
        else:
            p_c, l_c = pose_gn, lm_gn
        c = cost(p_c, l_c)
        take = ~found & (c < best)
        pose = torch.where(take[:, None, None], p_c, pose)
        lm = torch.where(take[:, None, None], l_c, lm)
        alpha = torch.where(take, a, alpha)
        best = torch.where(take, c, best)
        found = found | take
        if bool(found.all()):
            break
    return pose, lm, alpha, best
