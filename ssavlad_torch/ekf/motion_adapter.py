"""A motion model's step as the entry grids of the batch-last kernels (:mod:`._smallmat`).

A motion model with ``step_terms(x, u)`` (:class:`~ssavlad_torch.motion.DiffDrive`) hands over
plain (B,) tensors (:class:`~ssavlad_torch.motion.StepTerms`); here its structure becomes grids:
``F = I + E`` with the identity and the zeros as Python numbers (skipped in products), the Eq. 19
diagonal ``Q`` with zero off-diagonals, plus ``G Sigma_u G^T`` (Eq. 12) where input noise is set,
plus ``G_c M_step G_c^T`` where the velocity model's alphas are.
Any other motion model is read through ``f``, ``jacobians`` and ``noise`` (dense grids).
"""

from __future__ import annotations

import torch

from ..geometry import POSE_DIM
from . import _smallmat as sm

__all__ = ["transition_grids"]


def transition_grids(motion, x: torch.Tensor, u: torch.Tensor) -> tuple[list[torch.Tensor], sm.Grid, sm.Grid]:
    """One step of ``motion`` at states ``x`` (B, n) with inputs ``u`` (B, k).

    Returns:
        The next pose as three (B,) tensors, and the Jacobian ``F`` and process noise ``Q`` of
        Eq. 12 as 3 x 3 grids.
    """
    if not hasattr(motion, "step_terms"):
        F, Q = motion.jacobians(x, u)[0], motion.noise(x, u)
        return list(motion.f(x, u).unbind(1)), sm.entries(F), sm.entries(Q)
    t = motion.step_terms(x, u)
    F: sm.Grid = [[1.0, 0.0, t.F_theta[0]], [0.0, 1.0, t.F_theta[1]], [0.0, 0.0, 1.0]]
    Q: sm.Grid = [[t.q[i] if i == j else 0.0 for j in range(POSE_DIM)] for i in range(POSE_DIM)]
    for rows, var in ((t.G, t.input_var), (t.G_c, t.control_var)):
        if var is None:
            continue
        G = [list(row) for row in rows]
        GS = [[sm.mul(g, v) for g, v in zip(row, var)] for row in G]
        GSG = sm.mm_sym(GS, sm.transpose(G))
        Q = [[sm.add(Q[i][j], GSG[i][j]) for j in range(POSE_DIM)] for i in range(POSE_DIM)]
    return list(t.pose), F, Q
