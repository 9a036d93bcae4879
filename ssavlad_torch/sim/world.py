"""The synthetic world's configuration (one dataclass per YAML section) and its static scene.

A YAML file maps onto :class:`WorldConfig`; nested sections map onto their dataclasses, lists onto
tuples, and an unknown key is an error naming its full path (``robot.sped``). See
``configs/world_small.yaml`` for a commented example.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ..config import from_dict, load_yaml, to_plain
from ..datasets.types import PointSet
from .conditions import Condition
from .floorplan import Floorplan, FloorplanConfig, build_floorplan
from .landmarks import PosterConfig, Posters, SightingConfig, place_posters
from .network import WSNConfig, place_anchors
from .render import CameraConfig, Renderer, ShadingConfig
from .robot import RobotConfig
from .textures import TextureAtlas, TextureConfig, build_atlas

__all__ = ["TrainConfig", "WorldConfig", "World", "load_world_config", "world_config_from_dict", "seeded_rng"]


@dataclass(frozen=True)
class TrainConfig:
    """Frames for codebook training: ``count`` views at random free poses (at least ``clearance``
    metres from walls), random headings."""

    count: int = 60
    clearance: float = 0.4


@dataclass(frozen=True)
class WorldConfig:
    """Everything that defines a generated world; with ``seed``, it fixes the output bytes.

    Attributes:
        name: dataset name.
        seed: master seed; every random stream is derived from it and a fixed stream number.
        floorplan, textures, posters, camera, shading, robot, sightings, wsn: the sections.
        route: waypoints (m) of the database traversal ``db``; queries follow it with offsets.
        queries: one :class:`Condition` per query traversal ``query0``, ``query1``, ...
        calibration: one :class:`Condition` per calibration traversal ``cal0``, ... (traversal
            ``"cal"``): driven like a query, held out from evaluation, used to calibrate the
            measurement noise of the vision and WSN fixes.
        train: the ``train`` frames.
    """

    name: str = "world"
    seed: int = 0
    floorplan: FloorplanConfig = field(default_factory=FloorplanConfig)
    textures: TextureConfig = field(default_factory=TextureConfig)
    posters: PosterConfig = field(default_factory=PosterConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    shading: ShadingConfig = field(default_factory=ShadingConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    route: tuple[tuple[float, float], ...] = ()
    queries: tuple[Condition, ...] = ()
    calibration: tuple[Condition, ...] = ()
    train: TrainConfig = field(default_factory=TrainConfig)
    sightings: SightingConfig = field(default_factory=SightingConfig)
    wsn: WSNConfig = field(default_factory=WSNConfig)

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (JSON / YAML serialisable) that :func:`world_config_from_dict` reads back."""
        return to_plain(self)


def world_config_from_dict(data: dict[str, Any]) -> WorldConfig:
    """Build a :class:`WorldConfig` from a nested dict (a parsed YAML file); missing keys take the
    defaults, unknown keys raise naming their path."""
    return from_dict(WorldConfig, data)


def load_world_config(path: str | os.PathLike, *, seed: int | None = None) -> WorldConfig:
    """Read a world YAML file (``seed`` overrides the file's); errors name the file, and the line
    for YAML syntax errors or the key path for bad values."""
    data = load_yaml(path)
    try:
        cfg = world_config_from_dict(data)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    return dataclasses.replace(cfg, seed=int(seed)) if seed is not None else cfg


# Fixed stream numbers: each random part of the world draws from its own stream, so changing one
# part of the config does not reshuffle the others.
STREAMS = {"textures": 1, "posters": 2, "train": 3, "odometry": 4, "sightings": 5, "beacons": 6, "images": 7}


def seeded_rng(seed: int, stream: str, *sub: int) -> np.random.Generator:
    """NumPy generator for a named stream (and sub-stream, e.g. a robot's index)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), STREAMS[stream], *sub]))


def seeded_torch(seed: int, stream: str, *sub: int) -> torch.Generator:
    """CPU torch generator for a named stream."""
    g = torch.Generator()
    g.manual_seed(int(seeded_rng(seed, stream, *sub).integers(0, 2**62)))
    return g


def _densify(route: np.ndarray, step: float) -> np.ndarray:
    """Points every ``step`` metres or less along a polyline (N, 2)."""
    legs = [
        route[k]
        + np.linspace(
            0.0, 1.0, max(2, int(np.ceil(np.linalg.norm(route[k + 1] - route[k]) / step)) + 1)
        )[:, None]
        * (route[k + 1] - route[k])
        for k in range(len(route) - 1)
    ]
    return np.concatenate(legs)


@dataclass
class World:
    """The static scene of a config: walls, textures (with posters painted on), landmarks, anchors,
    and a renderer.

    Attributes:
        config: the configuration.
        floorplan: wall segments.
        atlas: the textures.
        posters: landmark posters (``posters.landmarks`` is the dataset's landmark set).
        anchors: WSN anchor positions.
        renderer: renders views (:meth:`Renderer.render`).
    """

    config: WorldConfig
    floorplan: Floorplan
    atlas: TextureAtlas
    posters: Posters
    anchors: PointSet
    renderer: Renderer

    @classmethod
    def build(cls, config: WorldConfig, *, device: torch.device | str = "cpu") -> "World":
        """Build the scene (seeded by ``config.seed``)."""
        plan = build_floorplan(config.floorplan)
        atlas = build_atlas(plan, config.textures, seeded_rng(config.seed, "textures"))
        viewpoints = None
        if config.posters.along_route and len(config.route) >= 2:
            viewpoints = _densify(np.asarray(config.route, dtype=np.float64), 0.5)
        posters = place_posters(
            plan, atlas, config.posters, seeded_rng(config.seed, "posters"), viewpoints=viewpoints,
            max_range=config.sightings.max_range, max_view_deg=config.sightings.max_view_angle_deg,
        )
        anchors = place_anchors(plan, config.wsn, atlas.visible)
        renderer = Renderer(plan, atlas, config.camera, config.shading, device=device)
        return cls(config, plan, atlas, posters, anchors, renderer)

