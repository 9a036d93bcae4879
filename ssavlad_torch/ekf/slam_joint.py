"""Multi-robot EKF-SLAM with ONE shared landmark map: R robot poses and L landmarks in one state.

State of each of G independent groups (batched): ``x`` (G, n), ``P`` (G, n, n), ``n = 3 R + 2 L``;
robot ``r``'s pose in columns ``3 r .. 3 r + 2``, landmark ``i`` in ``3 R + 2 i``, ``3 R + 2 i + 1``
(zeros, with zero covariance, until initialised). With R = 1 this is the single-robot EKF-SLAM of
:class:`~ssavlad_torch.ekf.BatchedEKF` (tested equal).

- Time update (Eq. 12) of every robot of every group at once, over W steps:
  :meth:`~ssavlad_torch.motion.DiffDrive.propagate` gives each robot's composite Jacobian ``Phi_r``
  and noise ``Qc_r``; ``P <- Phi P Phi^T + blockdiag(Qc)`` with ``Phi = blockdiag(Phi_1..Phi_R, I)``.
- A sighting (robot ``r``, landmark ``i``, ``z = (range, bearing)``) of an initialised landmark is a
  Joseph-form update (Eq. 13) with ``H`` nonzero on robot r's pose and landmark i's columns only,
  gated by the chi-square quantile of its NIS. Every robot's sighting refines the one map, and
  through the map's cross-covariances, the other robots' poses.
- A first sighting initialises the landmark from the inverse observation ``m = g(p_r, z)``:
  ``P_mm = G_x P_rr G_x^T + G_z R G_z^T``, ``P_m* = G_x P_r*`` (:mod:`.slam` for one robot).
- A sighting of another robot ``j`` of the same group (target index ``L + j``; MRCLAM's
  cooperative sightings) is the same update with
  :class:`~ssavlad_torch.observation.RelativeRangeBearing`: ``H`` nonzero on both robots' pose
  columns, so it corrects both and correlates them.
- A known map (``known_landmarks``): every landmark initialised at its given position with zero
  covariance. Its rows of ``P`` stay zero (``K = P H^T S^-1`` is zero there), so a sighting
  updates the poses only, as a known-map EKF: 5 robots with known landmarks in one state, for the
  robots' sightings of each other.
"""

from __future__ import annotations

import torch

from .._checks import as_tensor, check_shape
from ..geometry import POSE_DIM, wrap_angle
from ..observation import RangeBearing, RelativeRangeBearing
from .batch_first import sym
from .gating import gate_thresholds

__all__ = ["JointSLAM"]


class JointSLAM:
    """G groups of R robots sharing L landmarks each, one EKF state per group.

    Args:
        x0: (G, R, 3) initial poses.
        P0: (3, 3), (R, 3, 3) or (G, R, 3, 3) initial pose covariances (robots uncorrelated).
        num_landmarks: L.
        dtype, device: of the state (float64 and ``x0``'s device by default).
        known_landmarks: (L, 2) or (G, L, 2) a known map (see the module docstring), or None
            (EKF-SLAM: landmarks unknown until first sighted).

    Attributes:
        x: (G, n); P: (G, n, n); initialized: (G, L) bool.

    >>> f64 = torch.float64
    >>> slam = JointSLAM(torch.zeros(1, 2, 3, dtype=f64), 0.01 * torch.eye(3, dtype=f64), 1)
    >>> d = slam.sight(torch.tensor([1]), torch.tensor([0]), torch.tensor([[2.0, 0.0]], dtype=f64),
    ...                0.01 * torch.eye(2, dtype=f64)[None], torch.tensor([True]))
    >>> d["initialized"].tolist(), slam.landmarks()[0][0, 0].tolist()
    ([True], [2.0, 0.0])
    """

    def __init__(self, x0: torch.Tensor, P0: torch.Tensor, num_landmarks: int, *,
                 dtype: torch.dtype = torch.float64, device: torch.device | str | None = None,
                 known_landmarks: torch.Tensor | None = None) -> None:
        x0 = as_tensor(x0, "x0")
        check_shape(x0, "x0", ("G", "R", POSE_DIM))
        dev = torch.device(device) if device is not None else x0.device
        G, R, _ = x0.shape
        L = int(num_landmarks)
        if L < 0:
            raise ValueError(f"num_landmarks: expected >= 0, got {num_landmarks}")
        P0 = as_tensor(P0, "P0").to(device=dev, dtype=dtype)
        if P0.shape[-2:] != (POSE_DIM, POSE_DIM) or P0.ndim > 4:
            raise ValueError(f"P0: expected (3, 3), (R, 3, 3) or (G, R, 3, 3), got {tuple(P0.shape)}")
        P0 = P0.expand(G, R, POSE_DIM, POSE_DIM)
        self.G, self.R, self.L = G, R, L
        self.n = POSE_DIM * R + 2 * L
        self.dtype, self.device = dtype, dev
        self.x = torch.zeros(G, self.n, dtype=dtype, device=dev)
        self.x[:, :POSE_DIM * R] = x0.to(device=dev, dtype=dtype).reshape(G, POSE_DIM * R)
        self.x[:, 2:POSE_DIM * R:POSE_DIM] = wrap_angle(self.x[:, 2:POSE_DIM * R:POSE_DIM])
        self.P = torch.zeros(G, self.n, self.n, dtype=dtype, device=dev)
        self.P[:, :POSE_DIM * R, :POSE_DIM * R] = self._block_diag(sym(P0))
        self.initialized = torch.zeros(G, L, dtype=torch.bool, device=dev)
        self._model = RangeBearing()  # SLAM mode: the inverse observation of a first sighting
        self._pair = RelativeRangeBearing()  # every update: the robot's pose and its target's (below)
        if known_landmarks is not None:
            lm = as_tensor(known_landmarks, "known_landmarks").to(device=dev, dtype=dtype)
            if lm.shape[-2:] != (L, 2) or lm.ndim not in (2, 3) or lm.ndim == 3 and lm.shape[0] not in (1, G):
                raise ValueError(f"known_landmarks: expected (L={L}, 2) or (G={G}, L, 2), "
                                 f"got {tuple(lm.shape)}")
            self.x[:, POSE_DIM * R:] = lm.expand(G, L, 2).reshape(G, 2 * L)
            self.initialized[:] = True

    def _block_diag(self, blocks: torch.Tensor) -> torch.Tensor:
        """(G, R, 3, 3) -> (G, 3R, 3R) block diagonal."""
        G, R = blocks.shape[:2]
        eye = torch.eye(R, dtype=blocks.dtype, device=blocks.device)
        return (blocks[:, :, :, None, :] * eye[None, :, None, :, None]).reshape(G, R * POSE_DIM, R * POSE_DIM)

    def poses(self) -> torch.Tensor:
        """(G, R, 3) the robots' poses."""
        return self.x[:, :POSE_DIM * self.R].reshape(self.G, self.R, POSE_DIM)

    # -- time update --------------------------------------------------------------------------------
    def predict(self, motion, u: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """W time updates of every robot (Eq. 12), exact (see ``motion.propagate``).

        Args:
            motion: a :class:`~ssavlad_torch.motion.DiffDrive` (``propagate``).
            u: (G, R, W, 2) wheel travels; mask: (G, R, W) bool, False steps leave a robot still.

        Returns:
            (G, R, W, 3) each robot's pose after each step.
        """
        G, R, n3 = self.G, self.R, POSE_DIM * self.R
        W = u.shape[2]
        m = None if mask is None else mask.reshape(G * R, W)
        poses, Phi, Qc = motion.propagate(self.poses().reshape(G * R, POSE_DIM), u.reshape(G * R, W, 2), m)
        Phi = Phi.reshape(G, R, POSE_DIM, POSE_DIM)

        def rows(P: torch.Tensor) -> torch.Tensor:  # blockdiag(Phi, I) @ P
            top = (Phi @ P[:, :n3].reshape(G, R, POSE_DIM, -1)).reshape(G, n3, -1)
            return torch.cat([top, P[:, n3:]], 1)

        P = rows(rows(self.P).transpose(1, 2)).transpose(1, 2)
        P[:, :n3, :n3] += self._block_diag(Qc.reshape(G, R, POSE_DIM, POSE_DIM))
        self.P = sym(P)
        self.x = self.x.clone()
        self.x[:, :n3] = poses[:, -1].reshape(G, n3)
        return poses.reshape(G, R, W, POSE_DIM)

    def add_pose_noise(self, Q: torch.Tensor, mask: torch.Tensor) -> None:
        """``P_rr += Q`` (3, 3) for the robots where ``mask`` (G, R) is True (re-acquisition)."""
        blocks = Q.to(self.P) * mask.to(self.P)[..., None, None]
        P = self.P.clone()
        P[:, :POSE_DIM * self.R, :POSE_DIM * self.R] += self._block_diag(blocks)
        self.P = P

    # -- measurement update / initialisation ----------------------------------------------------------
    def _pose_cols(self, robot: torch.Tensor) -> torch.Tensor:
        return POSE_DIM * robot[:, None] + torch.arange(POSE_DIM, device=self.device)  # (G, 3)

    def _lm_cols(self, landmark: torch.Tensor) -> torch.Tensor:
        return POSE_DIM * self.R + 2 * landmark[:, None] + torch.arange(2, device=self.device)  # (G, 2)

    def sight(self, robot: torch.Tensor, target: torch.Tensor, z: torch.Tensor, R: torch.Tensor,
              present: torch.Tensor, gate: float | None = None) -> dict[str, torch.Tensor]:
        """One range-bearing sighting per group: an update (Eq. 13), or the landmark's initialisation.

        Args:
            robot: (G,) long, the sighting robot.
            target: (G,) long, what it sighted: landmark ``target`` if ``< L``, else robot
                ``target - L`` of the same group (a sighting of itself is ignored).
            z: (G, 2) range (m) and bearing (rad); R: (G, 2, 2) its covariance.
            present: (G,) bool, which groups have a sighting (others are untouched).
            gate: chi-square gate probability for updates (None: no gate).

        Returns:
            ``initialized`` (G,) (first sightings of a landmark), ``active`` (G,) (updates tried),
            ``accepted`` (G,), ``nis`` (G,) (NaN where no update was tried).
        """
        dev, L = self.device, self.L
        robot, target = robot.to(dev).long(), target.to(dev).long()
        is_robot = target >= L
        other = (target - L).clamp(0, self.R - 1)
        present = present.to(dev).bool() & ~(is_robot & (other == robot))
        z = torch.where(present[:, None], z.to(self.P), torch.zeros((), dtype=self.dtype, device=dev))
        R = R.to(self.P)
        lm = target.clamp(0, max(L - 1, 0))
        known = is_robot | (self.initialized.gather(1, lm[:, None])[:, 0] if L else False)
        init, active = present & ~known, present & known
        pc = self._pose_cols(robot)
        lc = self._lm_cols(lm).clamp(max=self.n - 1)
        # The target's columns: a robot's pose, or a landmark's (x, y) and a stand-in third column
        # (the pair model's heading column of H is zero).
        tc = torch.where(is_robot[:, None], self._pose_cols(other), torch.cat([lc, lc[:, :1]], 1))
        cols = torch.cat([pc, tc], 1)  # (G, 6)
        x_up, P_up, nis, ok = self._update(cols, z, R)
        accepted = active & ok
        if gate is not None:
            accepted &= nis <= gate_thresholds(float(gate), 2, self.dtype, dev)[2]
        self.x = torch.where(accepted[:, None], x_up, self.x)
        self.P = torch.where(accepted[:, None, None], P_up, self.P)
        if bool(init.any()):  # first sightings are rare: L per group in a whole run
            x_in, P_in = self._initialize(self.x.gather(1, pc), pc, lc, z, R)
            self.x = torch.where(init[:, None], x_in, self.x)
            self.P = torch.where(init[:, None, None], P_in, self.P)
        if L:
            onehot = torch.nn.functional.one_hot(lm, L).bool()
            self.initialized = self.initialized | (onehot & init[:, None])
        nan = torch.full_like(nis, float("nan"))
        return {"initialized": init, "active": active, "accepted": accepted,
                "nis": torch.where(active, nis, nan)}

    def _update(self, cols, z, R):
        """Joseph-form update of every group with its sighting (the caller selects): ``cols`` (G, 6)
        the state columns of the sighting robot's pose and of its target (the pair model's view)."""
        G, n = self.G, self.n
        view = self.x.gather(1, cols)
        zhat = self._pair.h(view)
        Hv = self._pair.jacobian(view)  # (G, 2, 6)
        H = torch.zeros(G, 2, n, dtype=self.dtype, device=self.device)
        H = H.scatter_add(2, cols[:, None, :].expand(G, 2, 2 * POSE_DIM), Hv)  # a repeated column adds 0
        y = self._pair.residual(z, zhat)
        PHt = self.P @ H.transpose(1, 2)
        S = sym(H @ PHt + R)
        Lc, info = torch.linalg.cholesky_ex(S)
        ok = info == 0
        Lc = torch.where(ok[:, None, None], Lc, torch.eye(2, dtype=self.dtype, device=self.device))
        w = torch.cholesky_solve(y[..., None], Lc)  # S^-1 y
        nis = (y[..., None] * w).sum((1, 2))
        K = torch.cholesky_solve(PHt.transpose(1, 2), Lc).transpose(1, 2)  # P H^T S^-1, (G, n, 2)
        x = self.x + (K @ y[..., None])[..., 0]
        x[:, 2:POSE_DIM * self.R:POSE_DIM] = wrap_angle(x[:, 2:POSE_DIM * self.R:POSE_DIM])
        IKH = torch.eye(n, dtype=self.dtype, device=self.device) - K @ H
        P = sym(IKH @ self.P @ IKH.transpose(1, 2) + K @ R @ K.transpose(1, 2))
        return x, P, nis, ok

    def _initialize(self, pose, pc, lc, z, R):
        """Every group's state with its sighted landmark placed where ``z`` sees it."""
        G, n = self.G, self.n
        m_xy = self._model.inverse(pose, z)
        Gx, Gz = self._model.inverse_jacobians(pose, z)
        Prow = self.P.gather(1, pc[:, :, None].expand(G, POSE_DIM, n))  # (G, 3, n): robot r's rows
        Ppp = Prow.gather(2, pc[:, None, :].expand(G, POSE_DIM, POSE_DIM))
        rows = Gx @ Prow  # (G, 2, n)
        Pmm = sym(Gx @ Ppp @ Gx.transpose(1, 2) + Gz @ R @ Gz.transpose(1, 2))
        rows = rows.scatter(2, lc[:, None, :].expand(G, 2, 2), Pmm)
        P = self.P.scatter(1, lc[:, :, None].expand(G, 2, n), rows)
        P = P.scatter(2, lc[:, None, :].expand(G, n, 2), rows.transpose(1, 2))
        return self.x.scatter(1, lc, m_xy), P

    def landmarks(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Landmark positions (G, L, 2) and covariances (G, L, 2, 2); NaN where not initialised."""
        G, L, o = self.G, self.L, POSE_DIM * self.R
        xy = self.x[:, o:].reshape(G, L, 2)
        cols = o + 2 * torch.arange(L, device=self.device)[:, None] + torch.arange(2, device=self.device)
        cov = self.P[:, cols[:, :, None], cols[:, None, :]]
        nan = torch.full((), float("nan"), dtype=self.dtype, device=self.device)
        ini = self.initialized
        return torch.where(ini[..., None], xy, nan), torch.where(ini[..., None, None], cov, nan)
