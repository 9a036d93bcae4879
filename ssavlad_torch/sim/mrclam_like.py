"""Simulated MRCLAM-format runs with known noise: the generative model of the MRCLAM filter exactly,
to check that :mod:`ssavlad_torch.evaluation.mrclam_tune` recovers the noise it was given.

Each robot drives piecewise-constant commands ``(v, omega)`` on a grid of ``dt`` (steering back
toward the centre of a ring of landmarks when it strays). Its true pose follows the
differential-drive model (Eqs. 14-18) plus Gaussian noise of the Eq. 19 form, evaluated at the
true pose before each step,

    w ~ N(0, diag(k_xy |S cos theta|, k_xy |S sin theta|, k_s_theta |S| + k_theta_theta |dtheta|)),

and the odometry reports the commands. Every ``every`` steps the robot sights up to two
landmarks within ``max_range``: range with std ``sigma_range + sigma_range_per_m r``, bearing with
std ``sigma_bearing``, time-stamped just before the grid time so the filter applies them there.

:func:`write_mrclam` writes a run in the MRCLAM file format (``load_mrclam`` reads it back).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..datasets.types import Dataset, Odometry, PointSet, PoseTrack, RobotLog, Sightings

__all__ = ["simulate_mrclam", "write_mrclam"]


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.angle(np.exp(1j * a))


def _drive(rng: np.random.Generator, noise: dict[str, float], T: int, dt: float) -> tuple[np.ndarray, ...]:
    """One robot: commands v, omega (T,) and true poses (T, 3)."""
    v, w, poses = np.zeros(T), np.zeros(T), np.zeros((T, 3))
    pose = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-np.pi, np.pi)])
    poses[0] = pose
    vc = wc = 0.0
    left = 0
    for k in range(T - 1):
        if left <= 0:  # a new command: straight stretches and turns alike
            vc, wc = rng.uniform(0.05, 0.3), rng.choice([0.0, rng.uniform(-0.8, 0.8)])
            left = rng.integers(20, 100)
        left -= 1
        wk = wc
        if np.hypot(*pose[:2]) > 4.0:  # steer back toward the centre
            wk = 2.0 * _wrap(np.arctan2(-pose[1], -pose[0]) - pose[2])
        v[k], w[k] = vc, np.clip(wk, -1.0, 1.0)
        s, dth = v[k] * dt, w[k] * dt
        d = s * np.sinc(dth / (2 * np.pi))  # the chord S sinc(dtheta / 2)
        phi = pose[2] + 0.5 * dth
        q = (noise["k_xy"] * abs(s * np.cos(pose[2])), noise["k_xy"] * abs(s * np.sin(pose[2])),
             noise["k_s_theta"] * abs(s) + noise["k_theta_theta"] * abs(dth))
        pose = pose + np.array([d * np.cos(phi), d * np.sin(phi), dth]) + rng.normal(size=3) * np.sqrt(q)
        pose[2] = _wrap(pose[2])
        poses[k + 1] = pose
    return v, w, poses


def simulate_mrclam(noise: dict[str, float], *, robots: int = 4, steps: int = 600, dt: float = 0.1,
                    every: int = 3, max_range: float = 5.0, seed: int = 0,
                    wheel_base: float = 0.26) -> Dataset:
    """Simulate ``robots`` runs of ``steps`` grid steps (module docstring).

    Args:
        noise: the true values, keyed as :data:`~ssavlad_torch.evaluation.mrclam_tune.PARAMETERS`
            (``k_xy``, ``k_s_theta``, ``k_theta_theta``, ``sigma_range``, ``sigma_range_per_m``,
            ``sigma_bearing``).
        dt: the odometry period and the grid step the filter should use (s).
        every: sight landmarks every this many steps.

    Returns:
        A :class:`~ssavlad_torch.datasets.types.Dataset` like ``load_mrclam``'s: 9 landmarks (subjects
        6-14), robots ``Robot1`` ...
    """
    rng = np.random.default_rng(seed)
    lm = np.array([[x, y] for x in (-4.0, 0.0, 4.0) for y in (-4.0, 0.0, 4.0)]) + rng.normal(0, 0.5, (9, 2))
    logs = []
    for b in range(robots):
        v, w, poses = _drive(rng, noise, steps, dt)
        t = 100.0 + dt * np.arange(steps)
        st, sl, sr, sb = [], [], [], []
        for k in range(every, steps, every):
            dx = lm - poses[k, :2]
            r = np.hypot(dx[:, 0], dx[:, 1])
            for i in rng.permutation(np.flatnonzero(r < max_range))[:2]:
                st.append(t[k] - 1e-6)
                sl.append(i)
                sr.append(r[i] + rng.normal() * (noise["sigma_range"] + noise["sigma_range_per_m"] * r[i]))
                bearing = np.arctan2(dx[i, 1], dx[i, 0]) - poses[k, 2]
                sb.append(_wrap(bearing + rng.normal() * noise["sigma_bearing"]))
        logs.append(RobotLog(
            name=f"Robot{b + 1}", odometry=Odometry(t=t, v=v, omega=w),
            ground_truth=PoseTrack(t=t, x=poses[:, 0], y=poses[:, 1], theta=poses[:, 2]),
            sightings=Sightings(t=np.array(st), landmark=np.array(sl, dtype=np.int64), range=np.array(sr),
                                bearing=np.array(sb))))
    return Dataset(name="simulated", root=Path("."), robots=logs,
                   landmarks=PointSet(ids=np.arange(6, 6 + len(lm)), xy=lm), meta={"wheel_base": wheel_base})


def write_mrclam(dataset: Dataset, folder: str | Path) -> Path:
    """Write a dataset (e.g. :func:`simulate_mrclam`'s) as MRCLAM files: ``Barcodes.dat`` (barcode
    = subject + 100), ``Landmark_Groundtruth.dat``, ``RobotN_{Odometry,Measurement,Groundtruth}.dat``.

    The robots are subjects 1, 2, ... as in MRCLAM, skipping the landmarks' subject numbers (more
    than 5 robots would otherwise share barcodes with landmarks 6, 7, ..., which the loader rejects).
    """
    root = Path(folder)
    root.mkdir(parents=True, exist_ok=True)
    ids = dataset.landmarks.ids
    taken = set(ids.tolist())
    robot_subjects = [s for s in range(1, len(dataset.robots) + len(taken) + 1) if s not in taken]
    subjects = robot_subjects[:len(dataset.robots)] + ids.tolist()
    np.savetxt(root / "Barcodes.dat", np.array([[s, s + 100] for s in subjects]), fmt="%d",
               header="Subject #    Barcode #")
    np.savetxt(root / "Landmark_Groundtruth.dat",
               np.column_stack([ids, dataset.landmarks.xy, np.full((len(ids), 2), 1e-3)]),
               fmt=["%d", "%.9f", "%.9f", "%.6f", "%.6f"],
               header="Subject #  x [m]  y [m]  x std [m]  y std [m]")
    for r in dataset.robots:
        od, gt, s = r.odometry, r.ground_truth, r.sightings
        np.savetxt(root / f"{r.name}_Odometry.dat", np.column_stack([od.t, od.v, od.omega]), fmt="%.9f",
                   header="Time [s]    forward velocity [m/s]    angular velocity[rad/s]")
        np.savetxt(root / f"{r.name}_Groundtruth.dat", np.column_stack([gt.t, gt.x, gt.y, gt.theta]),
                   fmt="%.9f", header="Time [s]    x [m]    y [m]    orientation [rad]")
        np.savetxt(root / f"{r.name}_Measurement.dat",
                   np.column_stack([s.t, ids[s.landmark] + 100, s.range, s.bearing]),
                   fmt=["%.9f", "%d", "%.9f", "%.9f"],
                   header="Time [s]    Barcode #    range [m]    bearing [rad]")
    return root
