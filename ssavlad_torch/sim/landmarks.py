"""Posters: framed photographs on the walls, the world's visual landmarks with poses (x, y, theta),
and the robot's noisy sightings of them (range, bearing and relative orientation, for Eq. 20).

A poster's pose is the centre of its picture on the wall line, ``theta`` the direction its face
looks (the wall normal pointing into the room). The robot sees a poster when it is in the camera's
horizontal field of view, within ``[min_range, max_range]``, in front of the poster at most
``max_view_angle_deg`` off its normal, and no wall blocks the line of sight.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..datasets.types import PointSet, Sightings
from .floorplan import Floorplan
from .textures import PHOTOS, PROCEDURAL, TextureAtlas, make_texture

__all__ = ["PosterConfig", "SightingConfig", "Posters", "place_posters", "simulate_sightings"]


@dataclass(frozen=True)
class PosterConfig:
    """Posters on the walls.

    Attributes:
        count: how many.
        width, height: picture size (m), frame included.
        centre_height: height of the centre above the floor (m).
        frame: dark frame width (m).
        margin: minimum distance from a wall piece's ends and between posters (m).
        pool: pictures to draw from (with replacement).
        along_route: place posters only where the route sees them (in range, in front, in line of
            sight of some route point), so the robots can sight them.
    """

    count: int = 10
    width: float = 0.9
    height: float = 0.7
    centre_height: float = 1.4
    frame: float = 0.04
    margin: float = 0.3
    pool: tuple[str, ...] = (
        "astronaut", "chelsea", "coffee", "rocket", "cat", "camera", "clock", "colorwheel", "logo",
    )
    along_route: bool = True

    def __post_init__(self) -> None:
        bad = [n for n in self.pool if n not in PHOTOS and n not in PROCEDURAL]
        if bad or not self.pool:
            raise ValueError(f"posters.pool: unknown picture(s) {bad}; choose from {PHOTOS + PROCEDURAL}")
        if int(self.count) < 0:
            raise ValueError(f"posters.count: expected >= 0, got {self.count}")
        if not (self.width > 2 * self.frame and self.height > 2 * self.frame):
            raise ValueError("posters: width and height must exceed twice the frame")


@dataclass(frozen=True)
class SightingConfig:
    """Poster sightings, taken at every camera frame.

    Attributes:
        min_range, max_range: detection range (m).
        max_view_angle_deg: largest angle between the poster's normal and the direction to the robot.
        range_std (m), bearing_std (rad), rel_theta_std (rad): Gaussian measurement noise.
    """

    min_range: float = 0.3
    max_range: float = 6.0
    max_view_angle_deg: float = 70.0
    range_std: float = 0.05
    bearing_std: float = 0.02
    rel_theta_std: float = 0.05

    def __post_init__(self) -> None:
        if not 0 <= self.min_range < self.max_range:
            raise ValueError(
                f"sightings: expected 0 <= min_range < max_range, got {self.min_range}, {self.max_range}"
            )
        for name in ("range_std", "bearing_std", "rel_theta_std"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"sightings.{name}: expected >= 0")


@dataclass
class Posters:
    """Placed posters: ``landmarks`` (ids 1..L, xy on the wall line, theta = facing direction),
    ``face`` (L,) atlas face, ``segment`` (L,) wall segment, ``picture`` (L,) names."""

    landmarks: PointSet
    face: np.ndarray
    segment: np.ndarray
    picture: list[str]


def _poster_pose(
    floorplan: Floorplan, face: np.ndarray, s_along: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Centre (N, 2) on the wall line and unit normal (N, 2) of posters at ``s_along`` on ``face``."""
    seg = floorplan.segments[face // 2]
    unit = (seg[:, 1] - seg[:, 0]) / np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1)[:, None]
    nl = floorplan.left_normals[face // 2]
    return seg[:, 0] + s_along[:, None] * unit, np.where((face % 2 == 0)[:, None], nl, -nl)


def _seen_from(floorplan: Floorplan, xy: np.ndarray, normal: np.ndarray, viewpoints: np.ndarray,
               max_range: float, max_view_deg: float) -> bool:
    rel = viewpoints - xy  # poster -> viewpoints
    dist = np.linalg.norm(rel, axis=1)
    front = (rel @ normal) >= np.cos(np.radians(max_view_deg)) * dist
    cand = np.flatnonzero(front & (dist <= max_range) & (dist > 0))
    if cand.size == 0:
        return False
    target = np.broadcast_to(xy + 0.02 * normal, (cand.size, 2))
    return bool(floorplan.line_of_sight(viewpoints[cand], target).any())


def place_posters(
    floorplan: Floorplan,
    atlas: TextureAtlas,
    cfg: PosterConfig,
    rng: np.random.Generator,
    *,
    viewpoints: np.ndarray | None = None,
    max_range: float = np.inf,
    max_view_deg: float = 70.0,
) -> Posters:
    """Place ``cfg.count`` posters on visible wall faces and paint them into the atlas (level 0,
    then the mip levels are rebuilt).

    Args:
        viewpoints: (N, 2) points (the route) from which each poster must be visible (within
            ``max_range``, at most ``max_view_deg`` off its normal, line of sight); ``None``: anywhere.
    """
    ppm = atlas.texels_per_m
    lengths = atlas.length
    usable = np.where(atlas.visible, lengths - 2 * cfg.margin - cfg.width, 0.0).clip(min=0.0)
    placed: list[tuple[int, float]] = []
    for k in range(int(cfg.count)):
        for _ in range(500):
            if usable.sum() <= 0:
                raise ValueError(f"posters: no wall face is long enough for a {cfg.width} m poster")
            f = int(rng.choice(len(usable), p=usable / usable.sum()))
            s = float(rng.uniform(cfg.margin + cfg.width / 2, lengths[f] - cfg.margin - cfg.width / 2))
            if any(g == f and abs(s - s2) < cfg.width + cfg.margin for g, s2 in placed):
                continue
            if viewpoints is not None:
                xy, n = _poster_pose(floorplan, np.array([f]), np.array([s]))
                if not _seen_from(floorplan, xy[0], n[0], viewpoints, max_range, max_view_deg):
                    continue
            placed.append((f, s))
            break
        else:
            raise ValueError(
                f"posters: could not place poster {k + 1} of {cfg.count} (walls too short or full"
                + (", or too few seen from the route)" if viewpoints is not None else ")")
            )
    face = np.array([f for f, _ in placed], dtype=np.int64)
    s_along = np.array([s for _, s in placed], dtype=np.float64)
    segment = face // 2
    xy, normal = _poster_pose(floorplan, face, s_along)
    theta = np.arctan2(normal[:, 1], normal[:, 0])
    pictures = [cfg.pool[int(i)] for i in rng.choice(len(cfg.pool), len(placed))] if placed else []
    level0 = atlas.levels[0]
    wpx, hpx = int(round(cfg.width * ppm)), int(round(cfg.height * ppm))
    fpx = max(1, int(round(cfg.frame * ppm)))
    v_top = int(round((atlas.wall_height - cfg.centre_height - cfg.height / 2) * ppm))
    if v_top < 0 or v_top + hpx > level0.shape[0]:
        raise ValueError("posters: centre_height and height put the poster beyond the wall")
    for f, s, name in zip(face.tolist(), s_along.tolist(), pictures):
        u_c = float(atlas.texel_u(np.array([f]), np.array([s]))[0])
        u_left = int(round(u_c - wpx / 2))
        pic = np.full((hpx, wpx), 0.08, np.float32)
        pic[fpx:-fpx, fpx:-fpx] = make_texture(name, hpx - 2 * fpx, wpx - 2 * fpx, rng)
        level0[v_top : v_top + hpx, u_left : u_left + wpx] = pic
    atlas.rebuild_mips()
    return Posters(
        landmarks=PointSet(np.arange(1, len(placed) + 1), xy, theta), face=face, segment=segment,
        picture=pictures,
    )


def simulate_sightings(
    posters: Posters,
    t: np.ndarray,
    pose: np.ndarray,
    floorplan: Floorplan,
    hfov_deg: float,
    cfg: SightingConfig,
    rng: np.random.Generator,
) -> Sightings:
    """Noisy sightings of the visible posters from poses (T, 3) at times (T,), batched over T x L.

    Returns:
        :class:`Sightings` ordered by time, then landmark index; ``range`` (m), ``bearing`` (rad,
        counter-clockwise from the heading), ``rel_theta`` = poster theta - robot theta (Eq. 20).
    """
    lm = posters.landmarks
    T, L = len(t), len(lm)
    if T == 0 or L == 0:
        return Sightings(np.zeros(0), np.zeros(0, np.int64), np.zeros(0), np.zeros(0), np.zeros(0))
    p = pose[:, None, :2]
    m = lm.xy[None]
    rel = m - p  # (T, L, 2) robot -> poster
    rng_true = np.linalg.norm(rel, axis=-1)
    bearing = _wrap(np.arctan2(rel[..., 1], rel[..., 0]) - pose[:, None, 2])
    normal = np.stack([np.cos(lm.theta), np.sin(lm.theta)], axis=1)[None]  # (1, L, 2)
    cos_view = -(rel * normal).sum(-1) / np.maximum(rng_true, 1e-9)
    seen = (
        (rng_true >= cfg.min_range) & (rng_true <= cfg.max_range)
        & (np.abs(bearing) <= math.radians(hfov_deg) / 2)
        & (cos_view >= math.cos(math.radians(cfg.max_view_angle_deg)))
    )
    ti, li = np.nonzero(seen)
    # Line of sight to a point just in front of the poster (so its own wall does not block it).
    target = lm.xy[li] + 0.02 * normal[0, li]
    clear = floorplan.line_of_sight(pose[ti, :2], target)
    ti, li = ti[clear], li[clear]
    n = len(ti)
    eps = rng.standard_normal((3, n))
    r = np.abs(rng_true[ti, li] + cfg.range_std * eps[0])
    b = _wrap(bearing[ti, li] + cfg.bearing_std * eps[1])
    rel_theta = _wrap(lm.theta[li] - pose[ti, 2] + cfg.rel_theta_std * eps[2])
    return Sightings(t=t[ti], landmark=li, range=r, bearing=b, rel_theta=rel_theta)


def _wrap(a: np.ndarray) -> np.ndarray:
    return math.pi - np.mod(math.pi - a, 2 * math.pi)
