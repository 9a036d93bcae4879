"""Differential-drive motion model (Eqs. 14-19) with analytic Jacobians.

Inputs are the wheel travels over one step, ``u = (S_L, S_R)`` (m). With wheel base ``b``:

.. math::

    S = (S_L + S_R) / 2, \\qquad \\Delta\\theta = (S_R - S_L) / b,

    D = 2 \\frac{S}{\\Delta\\theta} \\sin\\frac{\\Delta\\theta}{2} = S\\,\\mathrm{sinc}(\\Delta\\theta / 2),

    x' = x + D \\cos(\\theta + \\Delta\\theta/2), \\quad y' = y + D \\sin(\\theta + \\Delta\\theta/2),
    \\quad \\theta' = \\theta + \\Delta\\theta.

Convention: theta is counter-clockwise from the world x axis, so a faster right wheel turns left
(``dtheta > 0``). The paper's Eq. 14 writes ``dtheta = S_L - S_R`` without the wheel base; that is a
clockwise heading in units of the wheel base, and we use the dimensionally consistent CCW form above.
The chord uses the unnormalised sinc ``sin(a)/a`` (:func:`sinc`, 1 at 0), so straight motion
needs no special case. Headings are wrapped to (-pi, pi].

Process noise (Eq. 19) is diagonal,
``Q = diag(k_x |S cos theta|, k_y |S sin theta|, k_s_theta |S| + k_theta_theta |dtheta|)``, plus, if
set, wheel-travel noise propagated through the input Jacobian, ``G Sigma_u G^T`` (Eq. 12), with
``var(S_i) = input_var + input_var_per_m |S_i|``, and, if set, the control-space noise of the
*velocity motion model* (Thrun et al., Probabilistic Robotics, Table 5.3 / 7.4):
``M = diag(a1 v^2 + a2 w^2, a3 v^2 + a4 w^2)`` on the velocities, per step of ``dt`` seconds
``dt^2 M``, i.e. in the step's own travel ``(S, dtheta) = (v dt, w dt)``

.. math::

    \\mathrm{var}(S) = a_1 S^2 + a_2 \\Delta\\theta^2, \\qquad
    \\mathrm{var}(\\Delta\\theta) = a_3 S^2 + a_4 \\Delta\\theta^2,

propagated as ``G_c M_step G_c^T`` with ``G_c = d(x', y', theta') / d(S, dtheta)``. Unlike Eq. 19
(variance per metre), this is per step: on a finer grid the same alphas give less noise per second
(``dt`` times the per-second variance), as in the reference filters that predict once per
odometry message.

:meth:`DiffDrive.step_terms` gives everything one step needs as plain (B,) tensors
(:class:`StepTerms`): the next pose, the nonzero entries of ``F``, the Eq. 19 diagonal, ``G`` and
``Sigma_u``. The filter builds its own matrices from them (:mod:`ssavlad_torch.ekf`); ``jacobians``,
``noise`` (:func:`process_noise`) and ``propagate`` build theirs here, in the same operation order.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Union

import torch

from ._checks import as_tensor, check_shape
from .geometry import wrap_angle

__all__ = ["DiffDrive", "StepTerms", "process_noise", "travels_from_velocity", "sinc", "sinc_derivative"]

Entry = Union[torch.Tensor, float]


def sinc(a: torch.Tensor, sin_a: torch.Tensor | None = None) -> torch.Tensor:
    """Unnormalised sinc ``sin(a) / a`` (1 at 0), any shape; ``sin_a``: ``sin(a)`` if already known.

    Computed as written, not as ``torch.sinc(a / pi)``: that divides by pi and multiplies back (one
    more rounding, and a division in the compiled filter's loop).

    >>> sinc(torch.tensor([0.0, 1e-300, math.pi / 2], dtype=torch.float64)).tolist() == [1, 1, 2 / math.pi]
    True
    """
    zero = a == 0
    safe = torch.where(zero, 1.0, a)  # no 0 / 0 at 0, where autograd would carry a NaN
    return torch.where(zero, 1.0, (torch.sin(a) if sin_a is None else sin_a) / safe)


def sinc_derivative(a: torch.Tensor) -> torch.Tensor:
    """``d/da sin(a)/a = (a cos a - sin a) / a^2``, with a Taylor series for ``|a| < 0.1`` where the
    closed form cancels (series truncation error < 1e-17 there)."""
    a2 = a * a
    series = a * (-1.0 / 3.0 + a2 * (1.0 / 30.0 + a2 * (-1.0 / 840.0 + a2 / 45360.0)))
    small = a.abs() < 0.1
    safe = torch.where(small, torch.ones_like(a), a)
    exact = (safe * torch.cos(safe) - torch.sin(safe)) / (safe * safe)
    return torch.where(small, series, exact)


def travels_from_velocity(
    v: torch.Tensor, omega: torch.Tensor, dt: torch.Tensor | float, wheel_base: float
) -> torch.Tensor:
    """Wheel travels from forward velocity ``v`` (m/s), CCW turn rate ``omega`` (rad/s) and ``dt`` (s).

    ``S = v dt``, ``dtheta = omega dt``, ``S_L = S - b dtheta / 2``, ``S_R = S + b dtheta / 2``.

    Args:
        v, omega, dt: broadcastable tensors (or floats).
        wheel_base: b (m).

    Returns:
        (..., 2) as (S_L, S_R).
    """
    v = torch.as_tensor(v)
    s = v * dt
    dth = torch.as_tensor(omega, dtype=s.dtype, device=s.device) * dt
    half = 0.5 * wheel_base * dth
    return torch.stack(torch.broadcast_tensors(s - half, s + half), dim=-1)


class StepTerms(NamedTuple):
    """One :class:`DiffDrive` step as plain tensors, each (B,) unless said otherwise.

    Attributes:
        pose: the next ``(x, y, theta)`` (Eqs. 14-18), theta wrapped to (-pi, pi].
        F_theta: the entries of the state Jacobian ``F = I + E`` off its identity, rows 0-1 of
            column 2: ``(dx'/dtheta, dy'/dtheta) = (-D sin phi, D cos phi)``.
        q: the Eq. 19 noise diagonal ``(q_x, q_y, q_theta)``.
        G: the input Jacobian ``d(x', y', theta') / d(S_L, S_R)`` as three rows of two entries; its
            heading row is the constant ``(-1/b, 1/b)``, given as Python floats. None unless asked
            for or input noise is set.
        input_var: ``(var S_L, var S_R)``, the diagonal of ``Sigma_u``; None without input noise.
        G_c: the Jacobian ``d(x', y', theta') / d(S, dtheta)``, three rows of two entries (heading
            row ``(0.0, 1.0)``); None without control-space (alpha) noise.
        control_var: ``(var S, var dtheta)`` of the velocity model's alphas; None without them.
    """

    pose: tuple[torch.Tensor, torch.Tensor, torch.Tensor]
    F_theta: tuple[torch.Tensor, torch.Tensor]
    q: tuple[torch.Tensor, torch.Tensor, torch.Tensor]
    G: tuple[tuple[Entry, Entry], ...] | None
    input_var: tuple[torch.Tensor, torch.Tensor] | None
    G_c: tuple[tuple[Entry, Entry], ...] | None = None
    control_var: tuple[torch.Tensor, torch.Tensor] | None = None


def _dot2(a: tuple[Entry, Entry], b: tuple[Entry, Entry]) -> torch.Tensor:
    """``a[0] b[0] + a[1] b[1]``, accumulated with ``addcmul`` where every factor is a tensor: the
    operation order of the EKF's unrolled kernels, so both give the same bits."""
    acc = a[0] * b[0]
    if isinstance(a[1], torch.Tensor) and isinstance(b[1], torch.Tensor):
        return torch.addcmul(acc, a[1], b[1])
    return acc + a[1] * b[1]


def _matrix(rows: list[list[torch.Tensor]]) -> torch.Tensor:
    """(B, r, c) from an r x c nested list of (B,) tensors, stored batch-last (a view of an
    (r, c, B) tensor, as the EKF's kernels store them): a reduction's order, and so its rounding,
    depends on the layout, and :meth:`DiffDrive.propagate` must match the step-by-step filter."""
    return torch.stack([e for row in rows for e in row], 0).view(len(rows), len(rows[0]), -1).permute(2, 0, 1)


def process_noise(t: StepTerms) -> torch.Tensor:
    """Q (B, 3, 3): the Eq. 19 diagonal plus, with input noise, ``G Sigma_u G^T`` (Eq. 12), plus,
    with the velocity model's alphas, ``G_c M_step G_c^T``.

    >>> t = DiffDrive(0.5, k_x=0.1, k_y=0.1, input_var=0.01).step_terms(
    ...     torch.zeros(1, 3, dtype=torch.float64), torch.tensor([[0.2, 0.2]], dtype=torch.float64))
    >>> [round(v, 9) for v in process_noise(t)[0].diagonal().tolist()]  # k_x S + 2 var / 4, ...
    [0.025, 0.0008, 0.0802]
    """
    zero = torch.zeros_like(t.q[0])
    Q: list[list[torch.Tensor]] = [[t.q[i] if i == j else zero for j in range(3)] for i in range(3)]
    off_zero = True  # the off-diagonals are still the zeros: set, not added (the kernels' bits)
    for G, var in ((t.G, t.input_var), (t.G_c, t.control_var)):
        if var is None:
            continue
        GS = [tuple(g * v for g, v in zip(row, var)) for row in G]
        for i in range(3):
            for j in range(i, 3):  # upper triangle, mirrored: exactly symmetric
                gsg = _dot2(GS[i], G[j])
                Q[i][j] = Q[j][i] = gsg if (i != j and off_zero) else Q[i][j] + gsg
        off_zero = False
    return _matrix(Q)


class DiffDrive:
    """Differential-drive motion model (Eqs. 14-19) on the pose part ``x[:, :3]`` of a state.

    Args:
        wheel_base: distance between the wheels b (m), > 0.
        k_x, k_y: Eq. 19 coefficients of the x / y variance per metre travelled (m^2 / m).
        k_s_theta: Eq. 19 heading variance per metre travelled (rad^2 / m).
        k_theta_theta: Eq. 19 heading variance per radian turned (rad^2 / rad).
        input_var: constant variance of each wheel travel per step (m^2), propagated as
            ``G Sigma_u G^T`` (Eq. 12).
        input_var_per_m: variance of each wheel travel per metre of that wheel's travel (m^2 / m).
        alpha: ``(a1, a2, a3, a4)`` of the velocity motion model's control-space noise per step,
            ``var(S) = a1 S^2 + a2 dtheta^2``, ``var(dtheta) = a3 S^2 + a4 dtheta^2`` (module
            docstring; a1 dimensionless, a2 m^2 / rad^2, a3 rad^2 / m^2, a4 dimensionless), all >= 0;
            all zero (the default): none.

    Shape:
        x (B, n) with n >= 3 (the first three columns are x, y, theta), u (B, 2) as (S_L, S_R).
    """

    pose_dim = 3

    def __init__(
        self,
        wheel_base: float,
        *,
        k_x: float = 1e-3,
        k_y: float = 1e-3,
        k_s_theta: float = 1e-3,
        k_theta_theta: float = 1e-3,
        input_var: float = 0.0,
        input_var_per_m: float = 0.0,
        alpha: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0),
    ) -> None:
        if not wheel_base > 0:
            raise ValueError(f"wheel_base: expected > 0, got {wheel_base}")
        for name, val in (("k_x", k_x), ("k_y", k_y), ("k_s_theta", k_s_theta),
                          ("k_theta_theta", k_theta_theta), ("input_var", input_var),
                          ("input_var_per_m", input_var_per_m)):
            if not (val >= 0 and math.isfinite(val)):
                raise ValueError(f"{name}: expected a finite value >= 0, got {val}")
        alpha = tuple(float(a) for a in alpha)
        if len(alpha) != 4 or not all(a >= 0 and math.isfinite(a) for a in alpha):
            raise ValueError(f"alpha: expected four finite values >= 0 (a1, a2, a3, a4), got {alpha}")
        self.alpha: tuple[float, float, float, float] = alpha  # type: ignore[assignment]
        self.wheel_base = float(wheel_base)
        self.k_x, self.k_y = float(k_x), float(k_y)
        self.k_s_theta, self.k_theta_theta = float(k_s_theta), float(k_theta_theta)
        self.input_var, self.input_var_per_m = float(input_var), float(input_var_per_m)

    def __repr__(self) -> str:
        return (
            f"DiffDrive(wheel_base={self.wheel_base}, k_x={self.k_x}, k_y={self.k_y}, "
            f"k_s_theta={self.k_s_theta}, k_theta_theta={self.k_theta_theta}, "
            f"input_var={self.input_var}, input_var_per_m={self.input_var_per_m}, alpha={self.alpha})"
        )

    def _check(self, x: torch.Tensor, u: torch.Tensor) -> None:
        if x.ndim != 2 or x.shape[1] < 3:
            raise ValueError(f"x: expected shape (B, n>=3), got {tuple(x.shape)}")
        check_shape(u, "u", ("B", 2), B=x.shape[0])

    def _terms(self, x: torch.Tensor, u: torch.Tensor):
        """``S``, ``dtheta``, ``sinc(dtheta / 2)``, the chord ``D`` (Eqs. 14-16), ``cos``/``sin`` of
        the heading theta and of the chord's direction ``phi = theta + dtheta / 2``. Four
        transcendentals, not five: phi's come from theta's and ``dtheta / 2``'s by the angle-sum
        formulas, and the sinc reuses ``sin(dtheta / 2)`` (the compiled filter's step is
        compute-bound, docs/benchmarks.md)."""
        s = 0.5 * (u[:, 0] + u[:, 1])
        dth = (u[:, 1] - u[:, 0]) * (1.0 / self.wheel_base)
        a = 0.5 * dth
        sin_a, cos_a = torch.sin(a), torch.cos(a)
        sa = sinc(a, sin_a)
        th = x[:, 2]
        ct, st = torch.cos(th), torch.sin(th)
        c = ct * cos_a - st * sin_a
        sn = st * cos_a + ct * sin_a
        return s, dth, sa, s * sa, (ct, st), (c, sn)

    @property
    def has_input_noise(self) -> bool:
        return self.input_var > 0 or self.input_var_per_m > 0

    @property
    def has_control_noise(self) -> bool:
        """Whether the velocity model's alphas are set (any > 0)."""
        return any(a > 0 for a in self.alpha)

    def control_variance(self, s: torch.Tensor, dth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(var S, var dtheta)`` (B,) each, of steps with travel ``s`` and turn ``dth`` (B,)."""
        a1, a2, a3, a4 = self.alpha
        s2, d2 = s * s, dth * dth
        return a1 * s2 + a2 * d2, a3 * s2 + a4 * d2

    def step_terms(self, x: torch.Tensor, u: torch.Tensor, *, need_G: bool = False) -> StepTerms:
        """Everything one step needs (Eqs. 14-19), sharing subexpressions, as plain (B,) tensors.

        Args:
            x: (B, n) state, n >= 3 (only the pose is read).
            u: (B, 2) wheel travels (S_L, S_R).
            need_G: also return the input Jacobian (it is always computed for input noise).

        Returns:
            The :class:`StepTerms` of the step.

        >>> m = DiffDrive(0.5, input_var=1e-4)
        >>> x, u = torch.zeros(1, 3, dtype=torch.float64), torch.tensor([[0.1, 0.1]], dtype=torch.float64)
        >>> t = m.step_terms(x, u)  # 10 cm straight ahead along x
        >>> [float(p) for p in t.pose], [float(e) for e in t.F_theta], t.G[2]
        ([0.1, 0.0, 0.0], [-0.0, 0.1], (-2.0, 2.0))
        """
        s, dth, sa, d, (ct, st), (c, sn) = self._terms(x, u)
        dc, ds = d * c, d * sn
        pose = (x[:, 0] + dc, x[:, 1] + ds, wrap_angle(x[:, 2] + dth))
        q = (self.k_x * (s * ct).abs(), self.k_y * (s * st).abs(),
             self.k_s_theta * s.abs() + self.k_theta_theta * dth.abs())
        G = None
        if need_G or self.has_input_noise:
            # dD/dS and dD/d(dtheta); then the chain through dS/dS_i = 1/2, d(dtheta)/dS_i = -+1/b.
            dd_dth = 0.5 * s * sinc_derivative(0.5 * dth)
            inv_b = 1.0 / self.wheel_base
            cols = []
            for dth_du in (-inv_b, inv_b):
                dd = 0.5 * sa + dth_du * dd_dth
                cols.append((dd * c - ds * (0.5 * dth_du), dd * sn + dc * (0.5 * dth_du), dth_du))
            G = tuple((cols[0][r], cols[1][r]) for r in range(3))
        var_u = None
        if self.has_input_noise:
            var_u = tuple(self.input_var + self.input_var_per_m * u[:, k].abs() for k in range(2))
        G_c = var_c = None
        if self.has_control_noise:
            # d(pose)/dS = (sinc c, sinc sn, 0); d(pose)/d(dtheta): the chord's length and its angle phi.
            dd_dth = 0.5 * s * sinc_derivative(0.5 * dth)
            G_c = ((sa * c, dd_dth * c - 0.5 * ds), (sa * sn, dd_dth * sn + 0.5 * dc), (0.0, 1.0))
            var_c = self.control_variance(s, dth)
        return StepTerms(pose, (-ds, dc), q, G, var_u, G_c, var_c)

    def f(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Next pose (Eqs. 14-18).

        Args:
            x: (B, n) state, n >= 3.
            u: (B, 2) wheel travels (S_L, S_R).

        Returns:
            (B, 3) the new (x, y, theta), theta wrapped to (-pi, pi] (stored batch-last).
        """
        self._check(x, u)
        _, dth, _, d, _, (c, sn) = self._terms(x, u)
        return torch.stack([x[:, 0] + d * c, x[:, 1] + d * sn, wrap_angle(x[:, 2] + dth)], dim=0).T

    def jacobians(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Analytic Jacobians of :meth:`f`.

        Returns:
            ``F`` (B, 3, 3) with respect to the pose and ``G`` (B, 3, 2) with respect to (S_L, S_R),
            both stored batch-last.
        """
        self._check(x, u)
        t = self.step_terms(x, u, need_G=True)
        one, zero = torch.ones_like(x[:, 0]), torch.zeros_like(x[:, 0])
        F = _matrix([[one, zero, t.F_theta[0]], [zero, one, t.F_theta[1]], [zero, zero, one]])
        G = _matrix([[e if isinstance(e, torch.Tensor) else torch.full_like(one, e) for e in row]
                     for row in t.G])
        return F, G

    def noise(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Process noise covariance (Eq. 19, plus propagated input noise per Eq. 12).

        Args:
            x: (B, n) state.
            u: (B, 2) wheel travels.

        Returns:
            Q (B, 3, 3), stored batch-last.
        """
        self._check(x, u)
        return process_noise(self.step_terms(x, u))

    def propagate(
        self, x0: torch.Tensor, u: torch.Tensor, mask: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """W predict steps (Eq. 12) at once, for stretches without measurements.

        Each step's Jacobian is ``F_k = I + E_k`` with ``E_k`` nonzero only in rows 0-1 of column 2
        (``-D sin phi``, ``D cos phi``), so ``E_i E_j = 0`` and every product of them is a sum:
        ``F_W ... F_1 = I + sum_k E_k``. The W sequential covariance steps therefore collapse to

        ``P_W = Phi P_0 Phi^T + sum_k A_k Q_k A_k^T``, ``Phi = I + sum_k E_k``, ``A_k = I + sum_{i>k} E_i``,

        with every ``F_k`` and ``Q_k`` evaluated, as the step-by-step filter does, at the predicted
        pose before step k (closed-form dead reckoning, :meth:`pose_trajectory`). Extra state
        (landmarks) is untouched by the motion: its cross-covariance is ``Phi P_pl``.

        Args:
            x0: (B, n) state, n >= 3 (only the pose is read).
            u: (B, W, 2) wheel travels of the W steps.
            mask: (B, W) bool; False steps leave the trajectory untouched (no motion, no noise).

        Returns:
            ``(poses, Phi, Qc)``: the pose after each step (B, W, 3), the composite Jacobian
            (B, 3, 3) and the accumulated process noise (B, 3, 3).
        """
        check_shape(u, "u", ("B", "W", 2), B=x0.shape[0])
        B, W = u.shape[:2]
        if mask is not None:
            check_shape(mask, "mask", ("B", "W"), B=B, W=W)
            u = u * mask.unsqueeze(-1).to(u.dtype)
        poses = self.pose_trajectory(x0[:, :3], u)  # (B, W + 1, 3)
        # Per-step F and Q from the same formulas as one step, on the (B * W) pre-step poses.
        t = self.step_terms(poses[:, :-1].reshape(B * W, 3), u.reshape(B * W, 2))
        Q = process_noise(t).reshape(B, W, 3, 3)
        if mask is not None:
            Q = Q * mask[..., None, None].to(Q.dtype)
        e = _matrix([list(t.F_theta)]).reshape(B, W, 2)  # rows 0-1 of E_k's column 2
        total = e.sum(1)
        after = total.unsqueeze(1) - torch.cumsum(e, dim=1)  # sum over i > k
        A = torch.eye(3, dtype=u.dtype, device=u.device).expand(B, W, 3, 3).clone()
        A[..., :2, 2] = after
        Qc = (A @ Q @ A.transpose(-1, -2)).sum(1)
        Phi = torch.eye(3, dtype=u.dtype, device=u.device).expand(B, 3, 3).clone()
        Phi[:, :2, 2] = total
        return poses[:, 1:], Phi, 0.5 * (Qc + Qc.transpose(-1, -2))

    def chords(self, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Each step's chord length and turn from wheel travels ``u`` (..., 2) = (s_l, s_r): the
        robot moves ``d = s sinc(dth / 2)`` along its mid-step heading and turns
        ``dth = (s_r - s_l) / b``, ``s = (s_l + s_r) / 2`` (Eq. 12's mean). Returns (d, dth), (...,).

        >>> u = torch.tensor([[0.1, 0.1], [0.0, 0.5]], dtype=torch.float64)  # straight; a 1 rad turn
        >>> d, dth = DiffDrive(wheel_base=0.5).chords(u)
        >>> [round(v, 4) for v in d.tolist()], dth.tolist()
        ([0.1, 0.2397], [0.0, 1.0])
        """
        s = 0.5 * (u[..., 0] + u[..., 1])
        dth = (u[..., 1] - u[..., 0]) / self.wheel_base
        return s * sinc(0.5 * dth), dth

    def pose_trajectory(self, x0: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Dead reckoning: integrate ``u`` (B, T, 2) from ``x0`` (B, 3) -> poses (B, T + 1, 3).

        Closed form (no loop over time): the heading is a cumulative sum of the turns, and the
        positions are cumulative sums of the chords along the mid-step headings.
        """
        x0 = as_tensor(x0, "x0")
        check_shape(x0, "x0", ("B", 3))
        u = as_tensor(u, "u", dtype=x0.dtype, device=x0.device)
        check_shape(u, "u", ("B", "T", 2), B=x0.shape[0])
        d, dth = self.chords(u)
        th = x0[:, 2:3] + torch.cumsum(dth, dim=1)
        phi = th - 0.5 * dth
        xs = x0[:, 0:1] + torch.cumsum(d * torch.cos(phi), dim=1)
        ys = x0[:, 1:2] + torch.cumsum(d * torch.sin(phi), dim=1)
        steps = torch.stack([xs, ys, wrap_angle(th)], dim=-1)
        return torch.cat([x0[:, None], steps], dim=1)
