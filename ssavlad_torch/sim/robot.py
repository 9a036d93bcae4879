"""Differential-drive robot runs through the floor plan: route following, wheel odometry with noise,
camera frame times.

Motion (the differential-drive model, Eqs. 14-18, with the wheel base and theta counter-clockwise):
per odometry step of length ``dt`` the command ``(v, omega)`` gives the travel ``S = v dt`` and
turn ``dtheta = omega dt``; the robot moves along the arc, i.e. by the chord
``D = 2 (S / dtheta) sin(dtheta / 2) = S sinc(dtheta / 2)`` in the direction ``theta + dtheta / 2``.
The ground truth is that model applied to the true commands, so integrating noise-free odometry
returns it exactly.

Odometry noise (consistent with Eq. 19): per step the measured travel and turn are
``S_m = S + N(0, k_s |S|)`` and ``dtheta_m = dtheta + N(0, k_s_theta |S| + k_theta_theta |dtheta|)``.
The heading part is Eq. 19's ``K_Stheta |S| + K_thetatheta |dtheta|`` exactly; the travel noise
moves the robot along its heading, so its x / y variances are ``k_s |S| cos^2`` and
``k_s |S| sin^2``, which Eq. 19's ``K_x |S cos theta|``, ``K_y |S sin theta|`` with
``K_x = K_y = k_s`` bound from above. :meth:`OdometryNoise.eq19` gives those constants.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..datasets.types import Odometry, PoseTrack
from .floorplan import Floorplan

__all__ = [
    "OdometryNoise", "RobotConfig", "Run", "arc_step", "integrate_odometry", "noisy_odometry",
    "offset_route", "follow_route", "check_clearance", "check_route", "sample_free_poses",
]


@dataclass(frozen=True)
class OdometryNoise:
    """Per-step odometry noise variances (see the module docstring).

    Attributes:
        k_s: travel variance per metre travelled (m^2 / m).
        k_s_theta: heading variance per metre travelled (rad^2 / m).
        k_theta_theta: heading variance per radian turned (rad^2 / rad).
    """

    k_s: float = 2e-4
    k_s_theta: float = 5e-5
    k_theta_theta: float = 5e-4

    def __post_init__(self) -> None:
        for name in ("k_s", "k_s_theta", "k_theta_theta"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"robot.odometry_noise.{name}: expected >= 0, got {getattr(self, name)}")

    def eq19(self) -> dict[str, float]:
        """The Eq. 19 process-noise constants that match this noise (``K_x = K_y = k_s``), keyed as
        :class:`ssavlad_torch.motion.DiffDrive`'s keyword arguments."""
        return {"k_x": self.k_s, "k_y": self.k_s, "k_s_theta": self.k_s_theta,
                "k_theta_theta": self.k_theta_theta}


@dataclass(frozen=True)
class RobotConfig:
    """The robot and its sensors' rates.

    Attributes:
        wheel_base: distance between the wheels (m).
        radius: body radius (m); trajectories keep at least this far from walls.
        speed: cruise speed (m/s).
        max_omega: largest turn rate (rad/s).
        lookahead: pure-pursuit look-ahead distance along the route (m).
        odometry_rate_hz: odometry (and ground-truth) rate.
        camera_rate_hz: camera frame rate (a frame every ``round(odometry_rate / camera_rate)`` steps).
        odometry_noise: see :class:`OdometryNoise`.
    """

    wheel_base: float = 0.26
    radius: float = 0.18
    speed: float = 0.5
    max_omega: float = 1.2
    lookahead: float = 0.5
    odometry_rate_hz: float = 20.0
    camera_rate_hz: float = 1.0
    odometry_noise: OdometryNoise = field(default_factory=OdometryNoise)

    def __post_init__(self) -> None:
        for name in ("wheel_base", "speed", "max_omega", "lookahead", "odometry_rate_hz", "camera_rate_hz"):
            if not getattr(self, name) > 0:
                raise ValueError(f"robot.{name}: expected > 0, got {getattr(self, name)}")
        if not self.radius >= 0:
            raise ValueError(f"robot.radius: expected >= 0, got {self.radius}")
        if self.camera_rate_hz > self.odometry_rate_hz:
            raise ValueError("robot.camera_rate_hz: must not exceed odometry_rate_hz")

    @property
    def dt(self) -> float:
        return 1.0 / self.odometry_rate_hz

    @property
    def frame_every(self) -> int:
        return max(1, int(round(self.odometry_rate_hz / self.camera_rate_hz)))


@dataclass
class Run:
    """One simulated run: true poses and commands at the odometry rate, and the frame indices.

    Attributes:
        t: (N,) times (s).
        pose: (N, 3) true (x, y, theta), theta wrapped to (-pi, pi].
        v, omega: (N,) true commands; ``v[i]``, ``omega[i]`` hold from ``t[i]`` to ``t[i + 1]``
            (the last is 0: the robot has stopped).
        frames: (F,) indices into ``t`` of the camera frames.
    """

    t: np.ndarray
    pose: np.ndarray
    v: np.ndarray
    omega: np.ndarray
    frames: np.ndarray

    def ground_truth(self) -> PoseTrack:
        return PoseTrack(self.t, self.pose[:, 0], self.pose[:, 1], self.pose[:, 2])


def _wrap(a: np.ndarray | float) -> np.ndarray:
    return math.pi - np.mod(math.pi - np.asarray(a, dtype=np.float64), 2 * math.pi)


def _sinc_half(dth: np.ndarray) -> np.ndarray:
    """sin(dth / 2) / (dth / 2), stable at 0 (np.sinc is sin(pi x) / (pi x))."""
    return np.sinc(np.asarray(dth) / (2 * math.pi))


def arc_step(pose: np.ndarray, s: np.ndarray, dth: np.ndarray) -> np.ndarray:
    """Differential-drive step (Eqs. 14-18): poses (..., 3), travel ``s`` and turn ``dth`` (...)
    -> new poses (..., 3) (theta not wrapped)."""
    pose = np.asarray(pose, dtype=np.float64)
    d = s * _sinc_half(dth)
    a = pose[..., 2] + 0.5 * dth
    return np.stack([pose[..., 0] + d * np.cos(a), pose[..., 1] + d * np.sin(a), pose[..., 2] + dth], axis=-1)


def integrate_odometry(pose0: np.ndarray, odometry: Odometry) -> np.ndarray:
    """Dead-reckon odometry from ``pose0`` (3,): (N, 3) poses at ``odometry.t`` (theta wrapped).

    Vectorised: the heading is a cumulative sum of the turns and the position a cumulative sum of
    the chords (Eqs. 14-18), so there is no loop over time.
    """
    t, v, w = odometry.t, odometry.v, odometry.omega
    dt = np.diff(t)
    s, dth = v[:-1] * dt, w[:-1] * dt
    theta = pose0[2] + np.concatenate([[0.0], np.cumsum(dth)])
    d = s * _sinc_half(dth)
    a = theta[:-1] + 0.5 * dth
    x = pose0[0] + np.concatenate([[0.0], np.cumsum(d * np.cos(a))])
    y = pose0[1] + np.concatenate([[0.0], np.cumsum(d * np.sin(a))])
    return np.stack([x, y, _wrap(theta)], axis=1)


def noisy_odometry(run: Run, noise: OdometryNoise, rng: np.random.Generator) -> Odometry:
    """Measured odometry of a run: the true commands with the per-step noise of :class:`OdometryNoise`."""
    dt = np.diff(run.t)
    s, dth = run.v[:-1] * dt, run.omega[:-1] * dt
    eps = rng.standard_normal((2, len(dt)))
    s_m = s + np.sqrt(noise.k_s * np.abs(s)) * eps[0]
    dth_m = dth + np.sqrt(noise.k_s_theta * np.abs(s) + noise.k_theta_theta * np.abs(dth)) * eps[1]
    v = np.append(s_m / dt, 0.0)
    w = np.append(dth_m / dt, 0.0)
    return Odometry(run.t.copy(), v, w)


def offset_route(waypoints: np.ndarray, offset: float) -> np.ndarray:
    """The route shifted ``offset`` metres to the left of travel (mitred corners), (N, 2)."""
    p = np.asarray(waypoints, dtype=np.float64)
    if offset == 0 or len(p) < 2:
        return p.copy()
    d = np.diff(p, axis=0)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    n = np.stack([-d[:, 1], d[:, 0]], axis=1)  # (N-1, 2) left normals
    # Miter joins: a corner between legs with normals n1, n2 moves by offset (n1 + n2) / (1 + n1.n2);
    # the ends move by offset n (written as (n + n) / (1 + 1)).
    nv = np.concatenate([2 * n[:1], n[:-1] + n[1:], 2 * n[-1:]], axis=0)
    dots = np.concatenate([[1.0], (n[:-1] * n[1:]).sum(1), [1.0]])
    if np.any(dots < -0.99):
        k = int(np.flatnonzero(dots < -0.99)[0])
        raise ValueError(f"route: waypoint {k} reverses direction; a lateral offset is undefined there")
    return p + offset * nv / (1.0 + dots[:, None])


def check_route(floorplan: Floorplan, waypoints: np.ndarray, radius: float, name: str) -> None:
    """Raise if the straight route legs cross a wall or pass closer than ``radius`` to one."""
    p = np.asarray(waypoints, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or len(p) < 2:
        raise ValueError(f"{name}: expected at least two [x, y] waypoints, got shape {p.shape}")
    if np.any(np.linalg.norm(np.diff(p, axis=0), axis=1) < 1e-6):
        raise ValueError(f"{name}: two consecutive waypoints coincide")
    cross = floorplan.crossings(p[:-1], p[1:]).any(axis=1)
    if cross.any():
        k = int(np.flatnonzero(cross)[0])
        raise ValueError(
            f"{name}: the leg from waypoint {k} {p[k].tolist()} to {p[k + 1].tolist()} crosses a wall"
        )
    # Sample the legs densely for the clearance check.
    n = np.maximum(2, np.ceil(np.linalg.norm(np.diff(p, axis=0), axis=1) / 0.05).astype(int))
    pts = np.concatenate(
        [p[k] + np.linspace(0, 1, n[k])[:, None] * (p[k + 1] - p[k]) for k in range(len(p) - 1)]
    )
    dist = floorplan.distance(pts)
    if dist.min() < radius:
        i = int(np.argmin(dist))
        raise ValueError(
            f"{name}: the route passes {dist[i]:.3f} m from a wall at {pts[i].round(3).tolist()} "
            f"(needs >= {radius} m, the robot radius)"
        )


def check_clearance(floorplan: Floorplan, pose: np.ndarray, t: np.ndarray, radius: float, name: str) -> None:
    """Raise if a trajectory (N, 3) crosses a wall between samples or comes closer than ``radius``."""
    xy = pose[:, :2]
    cross = floorplan.crossings(xy[:-1], xy[1:]).any(axis=1)
    if cross.any():
        k = int(np.flatnonzero(cross)[0])
        raise ValueError(f"{name}: trajectory crosses a wall between t={t[k]:.2f} s and t={t[k + 1]:.2f} s")
    dist = floorplan.distance(xy)
    if dist.min() < radius:
        i = int(np.argmin(dist))
        raise ValueError(
            f"{name}: trajectory comes {dist[i]:.3f} m from a wall at t={t[i]:.2f} s, "
            f"{xy[i].round(3).tolist()} (robot radius {radius} m); move the route's waypoints away"
        )


def follow_route(
    waypoints: np.ndarray, cfg: RobotConfig, *, speed_scale: float = 1.0, max_steps: int | None = None
) -> Run:
    """Drive along a polyline route with a pure-pursuit controller, starting at the first waypoint
    facing the second, until the last waypoint is reached.

    The controller steers towards the route point ``lookahead`` metres ahead of the robot's
    projection on the route: ``omega = 2 v sin(alpha) / lookahead`` (clipped to ``max_omega``), and
    turns on the spot when that point lies more than 90 degrees off the heading. The loop runs over
    time steps (each step depends on the last).
    """
    p = np.asarray(waypoints, dtype=np.float64)
    seg = np.diff(p, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    total = float(cum[-1])
    dt, v_max, look = cfg.dt, cfg.speed * speed_scale, cfg.lookahead
    max_steps = max_steps or int(20 * total / (v_max * dt)) + 1000

    def point_at(s: float) -> np.ndarray:
        s = min(max(s, 0.0), total)
        k = min(int(np.searchsorted(cum, s, side="right")) - 1, len(seg) - 1)
        return p[k] + (s - cum[k]) / seg_len[k] * seg[k]

    def project(xy: np.ndarray, s_prev: float) -> float:
        # Nearest route point within a window ahead of the last progress (never jumps backwards).
        lo, hi = s_prev - 0.2, s_prev + 2.0 * look + 0.5
        best, best_d = s_prev, math.inf
        for k in range(len(seg)):
            if cum[k + 1] < lo or cum[k] > hi:
                continue
            a = float(np.clip(np.dot(xy - p[k], seg[k]) / seg_len[k] ** 2, 0.0, 1.0))
            s = cum[k] + a * seg_len[k]
            s = min(max(s, lo), hi)
            d = float(np.linalg.norm(point_at(s) - xy))
            if d < best_d:
                best, best_d = s, d
        return max(best, s_prev)

    pose = np.array([p[0, 0], p[0, 1], math.atan2(seg[0, 1], seg[0, 0])])
    poses, vs, ws = [pose], [], []
    s_prog = 0.0
    for _ in range(max_steps):
        s_prog = project(pose[:2], s_prog)
        to_end = float(np.linalg.norm(p[-1] - pose[:2]))
        if total - s_prog < 0.02 and to_end < 0.05:
            break
        target = point_at(s_prog + look)
        dx, dy = target - pose[:2]
        alpha = float(_wrap(math.atan2(dy, dx) - pose[2]))
        dist = math.hypot(dx, dy)
        v = v_max * min(1.0, max(dist / look, 0.1))
        if abs(alpha) > math.pi / 2:
            v, w = 0.0, math.copysign(cfg.max_omega, alpha)
        else:
            w = 2.0 * v * math.sin(alpha) / max(dist, 1e-3)
            if abs(w) > cfg.max_omega:
                v *= cfg.max_omega / abs(w)  # slow down in tight turns so the arc is still followed
                w = math.copysign(cfg.max_omega, w)
        pose = arc_step(pose, np.float64(v * dt), np.float64(w * dt))
        poses.append(pose)
        vs.append(v)
        ws.append(w)
    else:
        raise ValueError(f"route: the robot did not reach the last waypoint within {max_steps} steps")
    pose_arr = np.array(poses)
    pose_arr[:, 2] = _wrap(pose_arr[:, 2])
    n = len(pose_arr)
    t = np.arange(n) * dt
    return Run(
        t=t, pose=pose_arr, v=np.append(vs, 0.0), omega=np.append(ws, 0.0),
        frames=np.arange(0, n, cfg.frame_every, dtype=np.int64),
    )


def sample_free_poses(
    floorplan: Floorplan, n: int, clearance: float, rng: np.random.Generator
) -> np.ndarray:
    """(n, 3) poses uniform over the free floor (at least ``clearance`` from every wall), headings
    uniform in (-pi, pi]."""
    w, h = floorplan.size
    out = np.zeros((0, 2))
    for _ in range(100):
        cand = rng.uniform([0.0, 0.0], [w, h], size=(max(4 * n, 16), 2))
        out = np.concatenate([out, cand[floorplan.distance(cand) >= clearance]])
        if len(out) >= n:
            break
    else:
        raise ValueError(f"train: could not find {n} free poses with clearance {clearance} m")
    theta = _wrap(rng.uniform(-math.pi, math.pi, n))
    return np.concatenate([out[:n], theta[:, None]], axis=1)
