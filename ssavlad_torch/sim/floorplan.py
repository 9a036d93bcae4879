"""Floor plans: walls (with door openings) of one building floor, as 2-D segments in metres.

A plan is an outer rectangle ``size = (width, depth)`` plus interior walls; rooms and corridors are
the spaces the walls enclose. A door is a gap ``(centre, width)`` measured along its wall from the
wall's start. Each wall piece between doors is one segment; both faces of a segment are seen (and
textured) separately. In YAML::

    floorplan:
      size: [20.0, 15.0]
      wall_height: 2.5
      walls:
        - {start: [0, 6], end: [20, 6], doors: [[2.5, 1.2], [7.5, 1.2]]}
        - {start: [5, 0], end: [5, 6]}

Geometry helpers are batched NumPy (float64): segment crossings, distances to walls, line of sight.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["WallConfig", "FloorplanConfig", "Floorplan", "build_floorplan"]

_EPS = 1e-9


@dataclass(frozen=True)
class WallConfig:
    """One straight wall from ``start`` to ``end`` (m) with door gaps ``(centre, width)`` along it."""

    start: tuple[float, float]
    end: tuple[float, float]
    doors: tuple[tuple[float, float], ...] = ()


@dataclass(frozen=True)
class FloorplanConfig:
    """The building floor: outer rectangle ``[0, width] x [0, depth]`` and interior walls."""

    size: tuple[float, float] = (20.0, 15.0)
    wall_height: float = 2.5
    walls: tuple[WallConfig, ...] = ()


@dataclass
class Floorplan:
    """Wall segments of a floor.

    Attributes:
        segments: (S, 2, 2) start and end point of each segment (m).
        wall: (S,) index of the configured wall each segment comes from (outline walls first:
            south, east, north, west; then ``config.walls`` in order).
        size: (width, depth) of the outline (m).
        height: wall height (m).
    """

    segments: np.ndarray
    wall: np.ndarray
    size: tuple[float, float]
    height: float
    config: FloorplanConfig = field(repr=False, default_factory=FloorplanConfig)

    def __len__(self) -> int:
        return len(self.segments)

    @property
    def lengths(self) -> np.ndarray:
        """(S,) segment lengths (m)."""
        return np.linalg.norm(self.segments[:, 1] - self.segments[:, 0], axis=1)

    @property
    def left_normals(self) -> np.ndarray:
        """(S, 2) unit normals pointing to the left of each segment's start -> end direction."""
        d = self.segments[:, 1] - self.segments[:, 0]
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        return np.stack([-d[:, 1], d[:, 0]], axis=1)

    def inside(self, xy: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """(N,) whether points (N, 2) lie inside the outline, at least ``margin`` from it."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        w, h = self.size
        return ((xy[:, 0] >= margin) & (xy[:, 0] <= w - margin)
                & (xy[:, 1] >= margin) & (xy[:, 1] <= h - margin))

    def crossings(self, p0: np.ndarray, p1: np.ndarray, *, strict: bool = False) -> np.ndarray:
        """(N, S) whether the segment ``p0[n] -> p1[n]`` (N, 2) intersects wall segment ``s``.

        By default touching counts as crossing (closed segments), so a path that grazes a wall end
        is caught. ``strict=True`` counts only proper crossings: the query segment's own end points
        touching a wall (an anchor mounted on a wall) and collinear overlaps do not count.
        """
        p0 = np.asarray(p0, dtype=np.float64).reshape(-1, 2)[:, None]
        p1 = np.asarray(p1, dtype=np.float64).reshape(-1, 2)[:, None]
        a, b = self.segments[None, :, 0], self.segments[None, :, 1]
        r, s = p1 - p0, b - a
        denom = _cross(r, s)
        q = a - p0
        with np.errstate(divide="ignore", invalid="ignore"):
            t = _cross(q, s) / denom
            u = _cross(q, r) / denom
        if strict:
            return (np.abs(denom) > _EPS) & (t > 1e-9) & (t < 1 - 1e-9) & (u >= -_EPS) & (u <= 1 + _EPS)
        proper = (np.abs(denom) > _EPS) & (t >= -_EPS) & (t <= 1 + _EPS) & (u >= -_EPS) & (u <= 1 + _EPS)
        # Parallel and collinear: overlap if the projections of the two segments overlap.
        coll = (np.abs(denom) <= _EPS) & (np.abs(_cross(q, r)) <= _EPS)
        rr = np.maximum((r * r).sum(-1), _EPS)
        t0 = (q * r).sum(-1) / rr
        t1 = ((b - p0) * r).sum(-1) / rr
        overlap = coll & (np.maximum(t0, t1) >= -_EPS) & (np.minimum(t0, t1) <= 1 + _EPS)
        return proper | overlap

    def distance(self, xy: np.ndarray) -> np.ndarray:
        """(N,) distance from points (N, 2) to the nearest wall (m)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)[:, None]
        a, b = self.segments[None, :, 0], self.segments[None, :, 1]
        ab = b - a
        t = np.clip(((xy - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), _EPS), 0.0, 1.0)
        closest = a + t[..., None] * ab
        return np.linalg.norm(xy - closest, axis=-1).min(axis=1)

    def line_of_sight(self, p0: np.ndarray, p1: np.ndarray, ignore: np.ndarray | None = None) -> np.ndarray:
        """(N,) True where no wall blocks ``p0[n] -> p1[n]``; ``ignore`` (N,) is a segment index
        per pair that may be touched (the wall a target point lies on), or -1."""
        p0 = np.asarray(p0, dtype=np.float64).reshape(-1, 2)
        p1 = np.asarray(p1, dtype=np.float64).reshape(-1, 2)
        ignore = np.full(len(p0), -1) if ignore is None else np.asarray(ignore).reshape(-1)
        out = np.empty(len(p0), dtype=bool)
        for i in range(0, len(p0), self._chunk()):  # chunks bound the (n, S) temporaries
            hit = self.crossings(p0[i : i + self._chunk()], p1[i : i + self._chunk()])
            ig = ignore[i : i + self._chunk()]
            rows = np.flatnonzero(ig >= 0)
            hit[rows, ig[rows]] = False
            out[i : i + self._chunk()] = ~hit.any(axis=1)
        return out

    def walls_between(self, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
        """(N,) how many wall segments the straight line ``p0[n] -> p1[n]`` properly crosses
        (end points lying on a wall do not count)."""
        p0 = np.asarray(p0, dtype=np.float64).reshape(-1, 2)
        p1 = np.asarray(p1, dtype=np.float64).reshape(-1, 2)
        c = self._chunk()
        return np.concatenate(
            [self.crossings(p0[i : i + c], p1[i : i + c], strict=True).sum(axis=1)
             for i in range(0, len(p0), c)]
            or [np.zeros(0, dtype=np.int64)]
        )

    def _chunk(self) -> int:
        return max(1, 200_000 // max(1, len(self.segments)))


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def build_floorplan(cfg: FloorplanConfig) -> Floorplan:
    """Turn a :class:`FloorplanConfig` into wall segments, splitting walls at their doors.

    Raises:
        ValueError: a wall leaves the outline, has zero length, or a door does not fit on its
            wall or overlaps another door (the message names the wall).
    """
    w, h = (float(v) for v in cfg.size)
    if not (w > 0 and h > 0):
        raise ValueError(f"floorplan.size: expected two positive numbers, got {cfg.size}")
    if not cfg.wall_height > 0:
        raise ValueError(f"floorplan.wall_height: expected > 0, got {cfg.wall_height}")
    walls = [
        WallConfig((0.0, 0.0), (w, 0.0)), WallConfig((w, 0.0), (w, h)),
        WallConfig((w, h), (0.0, h)), WallConfig((0.0, h), (0.0, 0.0)),
        *cfg.walls,
    ]
    segs: list[tuple[np.ndarray, np.ndarray]] = []
    owner: list[int] = []
    for k, wall in enumerate(walls):
        name = f"floorplan.walls[{k - 4}]" if k >= 4 else "floorplan outline"
        a, b = np.asarray(wall.start, dtype=np.float64), np.asarray(wall.end, dtype=np.float64)
        if a.shape != (2,) or b.shape != (2,):
            raise ValueError(f"{name}: start and end must be [x, y], got {wall.start}, {wall.end}")
        length = float(np.linalg.norm(b - a))
        if length <= 1e-6:
            raise ValueError(f"{name}: zero length ({wall.start} -> {wall.end})")
        for p in (a, b):
            if not (-1e-9 <= p[0] <= w + 1e-9 and -1e-9 <= p[1] <= h + 1e-9):
                raise ValueError(f"{name}: point {p.tolist()} is outside the outline [0, {w}] x [0, {h}]")
        gaps = sorted((float(c) - float(dw) / 2, float(c) + float(dw) / 2) for c, dw in wall.doors)
        edges = [0.0]
        for lo, hi in gaps:
            if lo < edges[-1] - 1e-9 or hi > length + 1e-9 or hi <= lo:
                raise ValueError(
                    f"{name}: door [{lo:.3g}, {hi:.3g}] m does not fit on the wall (length {length:.3g} m) "
                    "or overlaps another door"
                )
            edges += [lo, hi]
        edges.append(length)
        unit = (b - a) / length
        for lo, hi in zip(edges[0::2], edges[1::2]):
            if hi - lo > 1e-6:
                segs.append((a + lo * unit, a + hi * unit))
                owner.append(k)
    segments = np.array([[s[0], s[1]] for s in segs], dtype=np.float64).reshape(-1, 2, 2)
    return Floorplan(
        segments=segments, wall=np.asarray(owner, dtype=np.int64), size=(w, h),
        height=float(cfg.wall_height), config=cfg,
    )
