"""The synthetic indoor world: floor plan, textured walls, a ray-casting camera, robots with
odometry, poster landmarks and a WSN, generated from a YAML config into the dataset format.

Entry points: :func:`generate_world` / :func:`ensure_world` (write a dataset), :class:`World`
(the static scene and its :class:`Renderer`), :func:`load_world_config`.
"""

from .conditions import Condition, apply_condition
from .floorplan import Floorplan, FloorplanConfig, WallConfig, build_floorplan
from .generate import ensure_world, generate_world
from .render import CameraConfig, Renderer, ShadingConfig
from .robot import OdometryNoise, RobotConfig
from .world import World, WorldConfig, load_world_config, world_config_from_dict

__all__ = [
    "Condition", "apply_condition", "Floorplan", "FloorplanConfig", "WallConfig", "build_floorplan",
    "ensure_world", "generate_world", "CameraConfig", "Renderer", "ShadingConfig", "OdometryNoise",
    "RobotConfig", "World", "WorldConfig", "load_world_config", "world_config_from_dict",
]
