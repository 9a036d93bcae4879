"""Generate a synthetic world dataset and write it in the project's format (docs/datasets.md).

Robots (runs) of a generated world:

- ``db``: the database traversal along ``route``: frames (traversal ``"db"``) with true poses,
  odometry, ground truth, poster sightings and WSN beacons.
- ``query0`` .. ``query{n-1}``: one per entry of ``queries``: the same route shifted sideways by
  the condition's ``lateral_offset``, driven at ``speed_scale`` times the speed, images changed by
  the condition (light, blur, noise); frames (traversal ``"query"``), ground truth, odometry,
  sightings, beacons.
- ``cal0`` .. : one per entry of ``calibration``, driven like a query (traversal ``"cal"``): a
  held-out run with ground truth on which the evaluation calibrates the fixes' noise.
- ``train``: ``train.count`` frames (traversal ``"train"``) at random free poses, for codebook
  training; no other streams.

The output is written into a temporary folder beside ``out_dir`` and renamed onto it when complete,
so ``out_dir`` never holds half a world; every file is written atomically, and the same config and
seed give byte-identical files.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np
from tqdm.auto import tqdm

from .. import __version__
from .._io import atomic_write_bytes
from ..datasets.format import FORMAT, load_dataset, write_dataset
from ..datasets.types import Beacons, Dataset, Frames, RobotLog
from .conditions import Condition, apply_condition, to_uint8
from .landmarks import simulate_sightings
from .network import simulate_beacon_logs
from .robot import (
    Run,
    check_clearance,
    check_route,
    follow_route,
    noisy_odometry,
    offset_route,
    sample_free_poses,
)
from .world import World, WorldConfig, load_world_config, seeded_rng, seeded_torch

__all__ = ["generate_world", "ensure_world", "world_meta"]

log = logging.getLogger(__name__)


def _as_config(config: WorldConfig | str | os.PathLike, seed: int | None) -> WorldConfig:
    if isinstance(config, WorldConfig):
        return dataclasses.replace(config, seed=int(seed)) if seed is not None else config
    return load_world_config(config, seed=seed)


def world_meta(cfg: WorldConfig, world: World, conditions: dict[str, Condition]) -> dict:
    """The ``meta.json`` content of a generated world (no timestamps or paths: it is reproducible)."""
    noise = cfg.robot.odometry_noise
    return {
        "units": {"length": "m", "angle": "rad", "time": "s", "rssi": "dBm"},
        "source": "synthetic",
        "seed": int(cfg.seed),
        "wheel_base": float(cfg.robot.wheel_base),
        "robot_radius": float(cfg.robot.radius),
        "camera": cfg.camera.intrinsics(),
        "rates": {
            "odometry_hz": float(cfg.robot.odometry_rate_hz),
            "camera_hz": float(cfg.robot.odometry_rate_hz / cfg.robot.frame_every),
            "beacon_hz": float(cfg.wsn.beacon_rate_hz),
        },
        "noise": {
            "odometry": {
                "model": (
                    "per step: S_m = S + N(0, k_s |S|), "
                    "dtheta_m = dtheta + N(0, k_s_theta |S| + k_theta_theta |dtheta|)"
                ),
                **dataclasses.asdict(noise),
                "eq19": noise.eq19(),
            },
            "sightings": dataclasses.asdict(cfg.sightings),
            "wsn": {
                "path_loss": dataclasses.asdict(cfg.wsn.path_loss),
                "wall_loss_db": float(cfg.wsn.wall_loss_db),
                "beacon_rate_hz": float(cfg.wsn.beacon_rate_hz),
            },
        },
        "conditions": {k: dataclasses.asdict(c) for k, c in conditions.items()},
        "walls": world.floorplan.segments.reshape(-1, 4).tolist(),
        "wall_height": float(world.floorplan.height),
        "posters": [
            {"id": int(i), "picture": p}
            for i, p in zip(world.posters.landmarks.ids.tolist(), world.posters.picture)
        ],
        "generator": {"package": "ssavlad_torch", "version": __version__, "config": cfg.to_dict()},
    }


def _write_frames(
    world: World, robot: str, poses: np.ndarray, cond: Condition, out: Path, seed: int, sub: int, bar: tqdm
) -> list[str]:
    """Render, change and write one robot's frames as ``images/<robot>/<frame>.png``."""
    gen = seeded_torch(seed, "images", sub)
    paths = []
    chunk = world.renderer.chunk
    for i in range(0, len(poses), chunk):
        imgs = world.renderer.render(poses[i : i + chunk])
        if not cond.is_identity:
            imgs = apply_condition(imgs, cond, generator=gen)
        for k, img in enumerate(to_uint8(imgs)):
            p = out / "images" / robot / f"{i + k:05d}.png"
            ok, buf = cv2.imencode(".png", img)
            if not ok:
                raise RuntimeError(f"PNG encoding failed for {p}")
            atomic_write_bytes(p, buf.tobytes())
            paths.append(str(p))
        bar.update(len(imgs))
    return paths


def _drive(world: World, name: str, route: np.ndarray, speed_scale: float) -> Run:
    cfg = world.config.robot
    check_route(world.floorplan, route, cfg.radius, f"{name} route")
    run = follow_route(route, cfg, speed_scale=speed_scale)
    check_clearance(world.floorplan, run.pose, run.t, cfg.radius, name)
    return run


def _drive_runs(
    world: World, route: np.ndarray
) -> tuple[dict[str, Run], dict[str, Condition], dict[str, str]]:
    """Drive every run of the world: ``db`` along ``route`` (W, 2), then ``query0`` .. and ``cal0`` ..
    along it shifted by their condition's ``lateral_offset`` at its ``speed_scale``.

    Returns:
        By robot name, in that order: the run, its condition and its traversal.
    """
    cfg = world.config
    runs: dict[str, Run] = {"db": _drive(world, "db", route, 1.0)}
    conditions: dict[str, Condition] = {"db": Condition()}
    traversal = {"db": "db"}
    for prefix, trav, conds in (("query", "query", cfg.queries), ("cal", "cal", cfg.calibration)):
        for q, cond in enumerate(conds):
            name = f"{prefix}{q}"
            runs[name] = _drive(world, name, offset_route(route, cond.lateral_offset), cond.speed_scale)
            conditions[name] = cond
            traversal[name] = trav
    return runs, conditions, traversal


def _robot_log(
    world: World, name: str, k: int, run: Run, cond: Condition, trav: str, beacons: Beacons, out: Path,
    bar: tqdm,
) -> RobotLog:
    """Robot ``name``, the k-th run (``k`` seeds its streams): its frames rendered under ``cond`` and
    written below ``out``, its noisy odometry, ground truth, poster sightings and its ``beacons``."""
    cfg = world.config
    fp = run.pose[run.frames]
    images = _write_frames(world, name, fp, cond, out, cfg.seed, k, bar)
    return RobotLog(
        name=name,
        odometry=noisy_odometry(run, cfg.robot.odometry_noise, seeded_rng(cfg.seed, "odometry", k)),
        ground_truth=run.ground_truth(),
        sightings=simulate_sightings(
            world.posters, run.t[run.frames], fp, world.floorplan, cfg.camera.hfov_deg, cfg.sightings,
            seeded_rng(cfg.seed, "sightings", k),
        ),
        beacons=beacons,
        frames=Frames(
            t=run.t[run.frames], image=images, x=fp[:, 0], y=fp[:, 1], theta=fp[:, 2],
            traversal=[trav] * len(fp), frame=np.arange(len(fp)),
        ),
    )


def _train_log(world: World, poses: np.ndarray, k: int, out: Path, bar: tqdm) -> RobotLog:
    """The ``train`` robot: frames only, at the (n, 3) ``poses``, unchanged, seeded by ``k``."""
    images = _write_frames(world, "train", poses, Condition(), out, world.config.seed, k, bar)
    n = len(poses)
    return RobotLog(name="train", frames=Frames(
        t=np.arange(n, dtype=np.float64), image=images, x=poses[:, 0], y=poses[:, 1],
        theta=poses[:, 2], traversal=["train"] * n, frame=np.arange(n),
    ))


def generate_world(
    config: WorldConfig | str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    seed: int | None = None,
    progress: bool = True,
    device: str = "cpu",
) -> Dataset:
    """Generate a world and write it to ``out_dir`` (replacing a previous dataset there).

    Args:
        config: a :class:`WorldConfig` or the path of its YAML file.
        out_dir: the dataset folder to create. An existing folder is replaced only if it is empty or
            holds a dataset (a ``meta.json`` of this format); anything else is refused.
        seed: overrides ``config.seed``.
        progress: show tqdm progress bars.
        device: where to render.

    Returns:
        The written dataset, loaded back with :func:`~ssavlad_torch.datasets.load_dataset`.
    """
    cfg = _as_config(config, seed)
    out = Path(out_dir)
    _check_replaceable(out)
    if len(cfg.route) < 2:
        raise ValueError("route: expected at least two waypoints")
    world = World.build(cfg, device=device)
    runs, conditions, traversal = _drive_runs(world, np.asarray(cfg.route, dtype=np.float64))
    train_poses = sample_free_poses(
        world.floorplan, int(cfg.train.count), cfg.train.clearance, seeded_rng(cfg.seed, "train")
    )
    beacons = simulate_beacon_logs(
        world.anchors, [r.ground_truth() for r in runs.values()], world.floorplan, cfg.wsn,
        generator=seeded_torch(cfg.seed, "beacons"),
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes it private; the dataset is an ordinary folder
        n_frames = sum(len(r.frames) for r in runs.values()) + len(train_poses)
        with tqdm(total=n_frames, desc=f"make-world {cfg.name}", unit="frame", disable=not progress) as bar:
            robots = [_robot_log(world, name, k, run, conditions[name], traversal[name], beacons[k], tmp, bar)
                      for k, (name, run) in enumerate(runs.items())]
            robots.append(_train_log(world, train_poses, len(runs), tmp, bar))
        ds = Dataset(
            name=cfg.name, root=tmp, robots=robots, landmarks=world.posters.landmarks, anchors=world.anchors,
            meta=world_meta(cfg, world, conditions),
        )
        write_dataset(ds, tmp)
        _swap_in(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("generated world %s: %d frames in %s", cfg.name, n_frames, out)
    return load_dataset(out)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _check_replaceable(out: Path) -> None:
    if not out.exists():
        return
    if not out.is_dir():
        raise FileExistsError(f"{out}: exists and is not a folder")
    if any(out.iterdir()) and not _is_dataset(out):
        raise FileExistsError(
            f"{out}: folder is not empty and holds no dataset (meta.json); refusing to replace it"
        )


def _is_dataset(out: Path) -> bool:
    try:
        return json.loads((out / "meta.json").read_text(encoding="utf-8")).get("format") == FORMAT
    except (OSError, ValueError, AttributeError):
        return False


def _swap_in(tmp: Path, out: Path) -> None:
    """Rename the finished ``tmp`` onto ``out``; a previous ``out`` is moved aside, then deleted."""
    old = None
    if out.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
        os.rmdir(old)
        os.replace(out, old)
    os.replace(tmp, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def ensure_world(
    config: WorldConfig | str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    seed: int | None = None,
    progress: bool = True,
    device: str = "cpu",
) -> Dataset:
    """Load the world in ``out_dir`` if it was generated from the same config, seed and package
    version; otherwise generate it (see :func:`generate_world`)."""
    cfg = _as_config(config, seed)
    out = Path(out_dir)
    if _is_dataset(out):
        try:
            ds = load_dataset(out)
        except (OSError, ValueError) as e:
            log.warning("regenerating %s: the existing dataset does not load (%s)", out, e)
        else:
            gen = ds.meta.get("generator", {})
            if gen.get("config") == cfg.to_dict() and gen.get("version") == __version__:
                log.info("world %s is up to date in %s", cfg.name, out)
                return ds
    return generate_world(cfg, out, progress=progress, device=device)
