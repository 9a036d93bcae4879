"""Observation models for the EKF, with analytic Jacobians and angle-wrapping residuals.

Every model maps a batch of states ``x`` (B, n) to predicted measurements (B, m), gives the Jacobian
``H`` (B, m, n) and a residual ``z - h(x)`` whose angle components are wrapped to (-pi, pi]. The
state's first three columns are the robot pose (x, y, theta), theta counter-clockwise.

The second argument of ``h`` and ``jacobian`` is a per-event input: the landmark index (B,) of a
landmark model, or, for a model that needs one, e.g. :class:`OffsetPositionFix`, its (B, ...) input
(the filter passes it from ``BatchedEKF.update(..., event=...)``), so one model object serves a
whole stream of events.

Landmark models (:class:`LandmarkPose`, Eq. 20, and :class:`RangeBearing`) take a landmark index per
trajectory (B,) and work in one of two modes:

- known map: the landmark table is given to the constructor; ``H`` is nonzero on the pose only;
- EKF-SLAM: no table; landmark ``i``'s position is read from state columns ``3 + 2 i`` and
  ``4 + 2 i`` and ``H`` is nonzero there too. :meth:`inverse` and :meth:`inverse_jacobians` give a
  landmark position from one measurement, to initialise it on first sighting.

:class:`RelativeRangeBearing` is one robot seen by another (MRCLAM's cooperative sightings): its
state is the pair of poses, ``x = (pose_i, pose_j)`` (B, 6).
"""

from __future__ import annotations

import abc

import torch

from ._checks import as_tensor, check_shape
from .geometry import POSE_DIM, landmark_columns, wrap_angle

__all__ = [
    "ObservationModel",
    "PositionFix",
    "OffsetPositionFix",
    "Biased",
    "PoseFix",
    "LandmarkPose",
    "RangeBearing",
    "RelativeRangeBearing",
]

class ObservationModel(abc.ABC):
    """Base class: ``h``, ``jacobian``, ``residual``.

    Attributes:
        dim: measurement dimension m.
        angle_dims: measurement components that are angles (wrapped in residuals).
        uses_landmark: the model needs a landmark index per trajectory.
        in_state: EKF-SLAM mode (landmarks are state columns).
        selection: for linear models whose ``H`` picks state columns, those columns (the filter then
            gathers instead of multiplying); None otherwise.
    """

    dim: int = 0
    angle_dims: tuple[int, ...] = ()
    selection: tuple[int, ...] | None = None
    uses_landmark: bool = False
    in_state: bool = False

    @abc.abstractmethod
    def h(self, x: torch.Tensor, landmark: torch.Tensor | None = None) -> torch.Tensor:
        """Predicted measurement (B, m) of states ``x`` (B, n)."""

    @abc.abstractmethod
    def jacobian(self, x: torch.Tensor, landmark: torch.Tensor | None = None) -> torch.Tensor:
        """``dh/dx`` (B, m, n)."""

    def residual(self, z: torch.Tensor, zhat: torch.Tensor) -> torch.Tensor:
        """``z - zhat`` (B, m) with angle components wrapped to (-pi, pi]."""
        y = z - zhat
        if self.angle_dims:
            idx = list(self.angle_dims)
            y = y.clone()
            y[:, idx] = wrap_angle(y[:, idx])
        return y

    def __repr__(self) -> str:
        return f"{type(self).__name__}(m={self.dim})"


class PositionFix(ObservationModel):
    """Position fix ``z = (x, y)``: a vision retrieval fix or a WSN centroid (Eq. 7)."""

    dim = 2
    selection = (0, 1)

    def h(self, x: torch.Tensor, landmark: torch.Tensor | None = None) -> torch.Tensor:
        return x[:, :2]

    def jacobian(self, x: torch.Tensor, landmark: torch.Tensor | None = None) -> torch.Tensor:
        H = torch.zeros(x.shape[0], 2, x.shape[1], dtype=x.dtype, device=x.device)
        H[:, 0, 0] = 1.0
        H[:, 1, 1] = 1.0
        return H


class OffsetPositionFix(ObservationModel):
    """Position fix of a point at a known body-frame offset ``o`` from the robot:
    ``z = (x, y) + R(theta) o``, one offset per trajectory (B, 2).

    A WSN centroid over a sliding window describes where the robot was during the window, about
    half a window ago (:func:`~ssavlad_torch.fusion.odometry_offsets` gives that point in the
    current body frame from odometry alone). Treating it as a fix of the current position biases it
    backwards along the track. ``H`` has a heading column, ``d(R(theta) o) / d theta``.

    The offset changes with every event: pass it per update as the second argument of :meth:`h` /
    :meth:`jacobian` (``BatchedEKF.update(..., event=o)``). An offset given to the constructor is
    used when none comes with the update.

    Args:
        offset: (B, 2) a fixed offset, or None (it comes with each update).

    >>> x = torch.tensor([[1.0, 2.0, torch.pi / 2]], dtype=torch.float64)
    >>> OffsetPositionFix().h(x, torch.tensor([[-0.5, 0.0]], dtype=torch.float64)).round(decimals=12).tolist()
    [[1.0, 1.5]]
    """

    dim = 2

    def __init__(self, offset: torch.Tensor | None = None) -> None:
        if offset is not None:
            offset = torch.as_tensor(offset)
            check_shape(offset, "offset", ("B", 2))
        self.offset = offset

    def _rotated(self, x: torch.Tensor, event: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """``R(theta) o`` (B,) x 2, ``o`` the update's offset ``event`` or else the constructor's."""
        o = self.offset
        if event is not None:
            o = torch.as_tensor(event)
            check_shape(o, "offset", ("B", 2))
        if o is None:
            raise ValueError("offset: OffsetPositionFix needs a body-frame offset (B, 2), per update or at "
                             "construction")
        if o.shape[0] != x.shape[0]:
            raise ValueError(f"offset: {o.shape[0]} trajectories, the state {x.shape[0]}")
        o = o.to(dtype=x.dtype, device=x.device)
        c, s = torch.cos(x[:, 2]), torch.sin(x[:, 2])
        return c * o[:, 0] - s * o[:, 1], s * o[:, 0] + c * o[:, 1]

    def h(self, x: torch.Tensor, event: torch.Tensor | None = None) -> torch.Tensor:
        ox, oy = self._rotated(x, event)
        return torch.stack([x[:, 0] + ox, x[:, 1] + oy], dim=1)

    def jacobian(self, x: torch.Tensor, event: torch.Tensor | None = None) -> torch.Tensor:
        ox, oy = self._rotated(x, event)
        H = torch.zeros(x.shape[0], 2, x.shape[1], dtype=x.dtype, device=x.device)
        H[:, 0, 0] = 1.0
        H[:, 1, 1] = 1.0
        H[:, 0, 2] = -oy
        H[:, 1, 2] = ox
        return H


class Biased(ObservationModel):
    """A fix with an additive bias that is part of the state: ``z = h(x) + x[c : c + m]``.

    For a source whose errors are correlated in time (a windowed WSN centroid: the connected
    anchors change slowly), the correlated part is a first-order Gauss-Markov state
    (:meth:`~ssavlad_torch.ekf.BatchedEKF.markov_step`) instead of white noise. A white-noise model
    of such fixes reads a run of errors in one direction as motion, and corrects the heading from
    it; with the bias in the state, the other sources (odometry, vision, landmarks) estimate it.
    A per-event input (e.g. an :class:`OffsetPositionFix` offset) is handed to the wrapped model.

    Args:
        model: the fix's model without bias (e.g. :class:`PositionFix`, :class:`OffsetPositionFix`).
        column: the first of its ``m`` bias columns in the state.
    """

    def __init__(self, model: ObservationModel, column: int) -> None:
        if model.uses_landmark:
            raise ValueError(f"model: expected a fix model, got the landmark model {model!r}")
        self.model, self.column = model, int(column)
        self.dim, self.angle_dims = model.dim, model.angle_dims

    def __repr__(self) -> str:
        return f"Biased({self.model!r}, column={self.column})"

    def _check(self, x: torch.Tensor) -> None:
        if not POSE_DIM <= self.column <= x.shape[1] - self.dim:
            last = self.column + self.dim - 1
            raise ValueError(f"column: bias columns {self.column}..{last} are outside the "
                             f"state's {x.shape[1]} columns (bias_cov of the filter?)")

    def h(self, x: torch.Tensor, event: torch.Tensor | None = None) -> torch.Tensor:
        self._check(x)
        return self.model.h(x, event) + x[:, self.column:self.column + self.dim]

    def jacobian(self, x: torch.Tensor, event: torch.Tensor | None = None) -> torch.Tensor:
        self._check(x)
        H = self.model.jacobian(x, event).clone()
        i = torch.arange(self.dim, device=x.device)
        H[:, i, self.column + i] += 1.0
        return H


class PoseFix(ObservationModel):
    """Pose fix ``z = (x, y, theta)``; the heading residual is wrapped."""

    dim = 3
    angle_dims = (2,)
    selection = (0, 1, 2)

    def h(self, x: torch.Tensor, landmark: torch.Tensor | None = None) -> torch.Tensor:
        return x[:, :3]

    def jacobian(self, x: torch.Tensor, landmark: torch.Tensor | None = None) -> torch.Tensor:
        H = torch.zeros(x.shape[0], 3, x.shape[1], dtype=x.dtype, device=x.device)
        H[:, 0, 0] = 1.0
        H[:, 1, 1] = 1.0
        H[:, 2, 2] = 1.0
        return H


class _LandmarkModel(ObservationModel):
    uses_landmark = True

    def __init__(self, table: torch.Tensor | None, width: int, name: str) -> None:
        if table is not None:
            table = as_tensor(table, name)
            check_shape(table, name, ("L", width))
            if not table.is_floating_point():
                table = table.to(torch.float64)
        self.table = table
        self.in_state = table is None

    def _landmark_xy(self, x: torch.Tensor, landmark: torch.Tensor | None) -> torch.Tensor:
        if landmark is None:
            raise ValueError(f"landmark: {type(self).__name__} needs a landmark index per trajectory (B,)")
        landmark = torch.as_tensor(landmark, device=x.device).long()
        if landmark.shape != (x.shape[0],):
            raise ValueError(f"landmark: expected shape (B={x.shape[0]},), got {tuple(landmark.shape)}")
        if self.in_state:
            n_lm = (x.shape[1] - POSE_DIM) // 2
            idx = landmark.clamp(0, max(n_lm - 1, 0))
            return x.gather(1, landmark_columns(idx))
        table = self.table.to(device=x.device, dtype=x.dtype)
        return table[landmark.clamp(0, table.shape[0] - 1), :2]

    def _fill(self, x: torch.Tensor, landmark: torch.Tensor, H_pose: torch.Tensor,
              H_lm: torch.Tensor) -> torch.Tensor:
        """Full Jacobian (B, m, n) from its pose block (B, m, 3) and, in SLAM mode, landmark block
        (B, m, 2)."""
        B, n = x.shape
        H = torch.zeros(B, self.dim, n, dtype=x.dtype, device=x.device)
        H[:, :, :POSE_DIM] = H_pose
        if self.in_state:
            n_lm = (n - POSE_DIM) // 2
            index = torch.as_tensor(landmark, device=x.device).long().clamp(0, max(n_lm - 1, 0))
            cols = landmark_columns(index)
            H.scatter_(2, cols[:, None, :].expand(B, self.dim, 2), H_lm)
        return H

    @abc.abstractmethod
    def inverse(self, x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """Landmark position (B, 2) seen as ``z`` (B, m) from pose ``x[:, :3]``."""

    @abc.abstractmethod
    def inverse_jacobians(self, x: torch.Tensor, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Jacobians of :meth:`inverse`: ``G_x`` (B, 2, 3) w.r.t. the pose, ``G_z`` (B, 2, m)."""


class RangeBearing(_LandmarkModel):
    """Range and bearing to a landmark: ``z = (|m - p|, atan2(m_y - y, m_x - x) - theta)``.

    The native form of the MRCLAM camera sightings. The bearing residual is wrapped.

    Args:
        landmarks: (L, 2) known landmark positions, or None for EKF-SLAM mode.
    """

    dim = 2
    angle_dims = (1,)

    def __init__(self, landmarks: torch.Tensor | None = None) -> None:
        super().__init__(landmarks, 2, "landmarks")

    def __repr__(self) -> str:
        mode = "slam" if self.in_state else f"L={self.table.shape[0]}"
        return f"RangeBearing({mode})"

    def h(self, x: torch.Tensor, landmark: torch.Tensor | None = None) -> torch.Tensor:
        m = self._landmark_xy(x, landmark)
        dx, dy = m[:, 0] - x[:, 0], m[:, 1] - x[:, 1]
        r = torch.sqrt(dx * dx + dy * dy)
        return torch.stack([r, wrap_angle(torch.atan2(dy, dx) - x[:, 2])], dim=-1)

    def jacobian(self, x: torch.Tensor, landmark: torch.Tensor | None = None) -> torch.Tensor:
        m = self._landmark_xy(x, landmark)
        dx, dy = m[:, 0] - x[:, 0], m[:, 1] - x[:, 1]
        # A landmark at the robot's position has no defined bearing; keep H finite there.
        q = (dx * dx + dy * dy).clamp_min(torch.finfo(x.dtype).tiny)
        r = torch.sqrt(q)
        zero = torch.zeros_like(r)
        H_pose = torch.stack(
            [torch.stack([-dx / r, -dy / r, zero], -1),
             torch.stack([dy / q, -dx / q, -torch.ones_like(r)], -1)], dim=1
        )
        H_lm = torch.stack([torch.stack([dx / r, dy / r], -1), torch.stack([-dy / q, dx / q], -1)], dim=1)
        return self._fill(x, landmark, H_pose, H_lm)

    def inverse(self, x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        a = x[:, 2] + z[:, 1]
        return torch.stack([x[:, 0] + z[:, 0] * torch.cos(a), x[:, 1] + z[:, 0] * torch.sin(a)], dim=-1)

    def inverse_jacobians(self, x: torch.Tensor, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        a = x[:, 2] + z[:, 1]
        c, s, r = torch.cos(a), torch.sin(a), z[:, 0]
        one, zero = torch.ones_like(r), torch.zeros_like(r)
        Gx = torch.stack([torch.stack([one, zero, -r * s], -1), torch.stack([zero, one, r * c], -1)], dim=1)
        Gz = torch.stack([torch.stack([c, -r * s], -1), torch.stack([s, r * c], -1)], dim=1)
        return Gx, Gz


class LandmarkPose(_LandmarkModel):
    """Landmark pose relative to the robot (Eq. 20):
    ``z = (R(theta_r)^T (m_i - p_r), theta_i - theta_r)``.

    Args:
        landmarks: (L, 3) known landmark poses (x, y, theta), or None for EKF-SLAM mode.
        landmark_theta: (L,) landmark orientations, required in EKF-SLAM mode (the state holds
            landmark positions only); ignored with a known map.
    """

    dim = 3
    angle_dims = (2,)

    def __init__(self, landmarks: torch.Tensor | None = None, *,
                 landmark_theta: torch.Tensor | None = None) -> None:
        super().__init__(landmarks, 3, "landmarks")
        if self.in_state:
            if landmark_theta is None:
                raise ValueError(
                    "landmark_theta: LandmarkPose in EKF-SLAM mode needs the landmark orientations (L,) "
                    "(the state holds landmark positions only)"
                )
            landmark_theta = as_tensor(landmark_theta, "landmark_theta")
            check_shape(landmark_theta, "landmark_theta", ("L",))
            if not landmark_theta.is_floating_point():
                landmark_theta = landmark_theta.to(torch.float64)
        self.landmark_theta = landmark_theta if self.in_state else None

    def __repr__(self) -> str:
        mode = "slam" if self.in_state else f"L={self.table.shape[0]}"
        return f"LandmarkPose({mode})"

    def _theta(self, x: torch.Tensor, landmark: torch.Tensor) -> torch.Tensor:
        lm = torch.as_tensor(landmark, device=x.device).long()
        table = self.landmark_theta if self.in_state else self.table[:, 2]
        table = table.to(device=x.device, dtype=x.dtype)
        return table[lm.clamp(0, table.shape[0] - 1)]

    def h(self, x: torch.Tensor, landmark: torch.Tensor | None = None) -> torch.Tensor:
        m = self._landmark_xy(x, landmark)
        dx, dy = m[:, 0] - x[:, 0], m[:, 1] - x[:, 1]
        c, s = torch.cos(x[:, 2]), torch.sin(x[:, 2])
        return torch.stack(
            [c * dx + s * dy, -s * dx + c * dy, wrap_angle(self._theta(x, landmark) - x[:, 2])], dim=-1
        )

    def jacobian(self, x: torch.Tensor, landmark: torch.Tensor | None = None) -> torch.Tensor:
        m = self._landmark_xy(x, landmark)
        dx, dy = m[:, 0] - x[:, 0], m[:, 1] - x[:, 1]
        c, s = torch.cos(x[:, 2]), torch.sin(x[:, 2])
        z1, z2 = c * dx + s * dy, -s * dx + c * dy
        zero, one = torch.zeros_like(c), torch.ones_like(c)
        H_pose = torch.stack(
            [torch.stack([-c, -s, z2], -1), torch.stack([s, -c, -z1], -1),
             torch.stack([zero, zero, -one], -1)], dim=1
        )
        H_lm = torch.stack([torch.stack([c, s], -1), torch.stack([-s, c], -1),
                            torch.stack([zero, zero], -1)], dim=1)
        return self._fill(x, landmark, H_pose, H_lm)

    def inverse(self, x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        c, s = torch.cos(x[:, 2]), torch.sin(x[:, 2])
        return torch.stack([x[:, 0] + c * z[:, 0] - s * z[:, 1], x[:, 1] + s * z[:, 0] + c * z[:, 1]], dim=-1)

    def inverse_jacobians(self, x: torch.Tensor, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        c, s = torch.cos(x[:, 2]), torch.sin(x[:, 2])
        one, zero = torch.ones_like(c), torch.zeros_like(c)
        Gx = torch.stack(
            [torch.stack([one, zero, -s * z[:, 0] - c * z[:, 1]], -1),
             torch.stack([zero, one, c * z[:, 0] - s * z[:, 1]], -1)],
            dim=1,
        )
        Gz = torch.stack([torch.stack([c, -s, zero], -1), torch.stack([s, c, zero], -1)], dim=1)
        return Gx, Gz


class RelativeRangeBearing(ObservationModel):
    """Range and bearing of robot j's position seen from robot i's pose, both poses in the state:
    ``x = (x_i, y_i, theta_i, x_j, y_j, theta_j)`` (B, 6),
    ``z = (|p_j - p_i|, atan2(y_j - y_i, x_j - x_i) - theta_i)``.

    :class:`RangeBearing` with robot j's position as the landmark; ``dz/dtheta_j = 0``. A joint
    filter (:class:`~ssavlad_torch.ekf.slam_joint.JointSLAM`) scatters ``H``'s two 3-column blocks
    onto both robots' pose columns. The bearing residual is wrapped.

    >>> x = torch.tensor([[0.0, 0.0, 0.0, 3.0, 4.0, 1.0]], dtype=torch.float64)
    >>> RelativeRangeBearing().h(x).round(decimals=6).tolist()
    [[5.0, 0.927295]]
    """

    dim = 2
    angle_dims = (1,)

    def __init__(self) -> None:
        self._rb = RangeBearing()  # SLAM mode: the target's (x, y) as landmark 0 after the pose

    def _check(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim != 2 or x.shape[1] != 2 * POSE_DIM:
            raise ValueError(f"x: expected (B, 6) pairs of poses, got {tuple(x.shape)}")
        return torch.zeros(x.shape[0], dtype=torch.long, device=x.device)

    def h(self, x: torch.Tensor, landmark: torch.Tensor | None = None) -> torch.Tensor:
        return self._rb.h(x[:, :POSE_DIM + 2], self._check(x))

    def jacobian(self, x: torch.Tensor, landmark: torch.Tensor | None = None) -> torch.Tensor:
        """(B, 2, 6): the observer's pose block, then the target's (its heading column zero)."""
        H = self._rb.jacobian(x[:, :POSE_DIM + 2], self._check(x))
        return torch.cat([H, torch.zeros_like(H[..., :1])], -1)
