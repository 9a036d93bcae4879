"""The simulated wireless sensor network: anchor nodes and the beacons each robot receives.

Anchors sit on a grid over the floor or on the walls. Every anchor broadcasts at
``beacon_rate_hz``; reception follows the path-loss model of :mod:`ssavlad_torch.wsn`
(:func:`~ssavlad_torch.wsn.simulate_beacons`), with ``wall_loss_db`` of extra attenuation for each
wall between anchor and robot (the straight line's wall crossings).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from ..datasets.types import Beacons, PointSet, PoseTrack
from ..wsn import PathLoss, simulate_beacons
from .floorplan import Floorplan

__all__ = ["WSNConfig", "place_anchors", "simulate_beacon_logs"]


@dataclass(frozen=True)
class WSNConfig:
    """Anchor layout and radio.

    Attributes:
        layout: ``"grid"`` (a regular grid over the outline, centred) or ``"walls"`` (evenly along
            the visible wall faces, 5 cm in front of them; spots where another wall joins are skipped).
        spacing: grid pitch, or distance between anchors along a wall (m).
        margin: grid distance from the outline (m).
        beacon_rate_hz: beacons per second per anchor.
        wall_loss_db: attenuation per wall crossed (dB).
        path_loss: the channel (:class:`~ssavlad_torch.wsn.PathLoss`).
    """

    layout: str = "grid"
    spacing: float = 5.0
    margin: float = 1.0
    beacon_rate_hz: float = 2.0
    wall_loss_db: float = 3.0
    path_loss: PathLoss = field(default_factory=PathLoss)

    def __post_init__(self) -> None:
        if self.layout not in ("grid", "walls"):
            raise ValueError(f"wsn.layout: expected 'grid' or 'walls', got {self.layout!r}")
        if not self.spacing > 0 or not self.beacon_rate_hz > 0:
            raise ValueError("wsn.spacing and wsn.beacon_rate_hz must be > 0")
        if not self.wall_loss_db >= 0:
            raise ValueError(f"wsn.wall_loss_db: expected >= 0, got {self.wall_loss_db}")


def place_anchors(floorplan: Floorplan, cfg: WSNConfig, visible_faces: np.ndarray | None = None) -> PointSet:
    """Anchor positions (ids 1..A) for the configured layout.

    Args:
        floorplan: the walls.
        cfg: the layout.
        visible_faces: (2 S,) bool, which faces can be seen from inside (``TextureAtlas.visible``);
            needed for ``layout="walls"``.
    """
    w, h = floorplan.size
    if cfg.layout == "grid":
        axes = []
        for extent in (w, h):
            span = extent - 2 * cfg.margin
            if span < 0:
                raise ValueError(f"wsn.margin {cfg.margin} leaves no room on a {w} x {h} m floor")
            n = int(np.floor(span / cfg.spacing + 1e-9)) + 1
            start = (extent - (n - 1) * cfg.spacing) / 2
            axes.append(start + cfg.spacing * np.arange(n))
        gx, gy = np.meshgrid(axes[0], axes[1])
        xy = np.stack([gx.ravel(), gy.ravel()], axis=1)
    else:
        if visible_faces is None:
            raise ValueError("place_anchors: layout 'walls' needs visible_faces")
        seg = floorplan.segments
        pts = []
        for f in np.flatnonzero(visible_faces):
            a, b = seg[f // 2]
            length = float(np.linalg.norm(b - a))
            normal = floorplan.left_normals[f // 2] * (1.0 if f % 2 == 0 else -1.0)
            n = int(np.floor(length / cfg.spacing))
            s = (np.arange(n) + 0.5) * length / max(n, 1)
            pts.append(a + s[:, None] / length * (b - a) + 0.05 * normal)
        xy = np.concatenate(pts) if pts else np.zeros((0, 2))
        # Drop spots where another wall meets this one (the anchor would sit inside that wall).
        xy = xy[floorplan.distance(xy) > 0.04]
    return PointSet(np.arange(1, len(xy) + 1), xy)


def simulate_beacon_logs(
    anchors: PointSet,
    tracks: list[PoseTrack],
    floorplan: Floorplan,
    cfg: WSNConfig,
    *,
    generator: torch.Generator,
) -> list[Beacons]:
    """Beacons received along each robot's true track, one slot per anchor every ``1 / beacon_rate_hz``.

    All robots are simulated in one batched call (tracks padded to the longest by repeating their
    last pose; padded slots are dropped).

    Returns:
        One :class:`Beacons` per track: time-ordered, anchors in index order within a slot.
    """
    A = len(anchors)
    if A == 0 or not tracks:
        return [Beacons(np.zeros(0), np.zeros(0, np.int64), np.zeros(0)) for _ in tracks]
    slot_t = [np.arange(tr.t[0], tr.t[-1] + 1e-9, 1.0 / cfg.beacon_rate_hz) for tr in tracks]
    T = max(len(s) for s in slot_t)
    xy = np.zeros((len(tracks), T, 2))
    for r, (tr, st) in enumerate(zip(tracks, slot_t)):
        pose, _ = tr.interp(st, max_gap=np.inf)
        xy[r, : len(st)] = pose[:, :2]
        xy[r, len(st) :] = pose[-1, :2]
    pairs_r = np.repeat(xy.reshape(-1, 2), A, axis=0)
    pairs_a = np.tile(anchors.xy, (len(tracks) * T, 1))
    walls = floorplan.walls_between(pairs_r, pairs_a).reshape(len(tracks), T, A)
    rssi = simulate_beacons(
        torch.as_tensor(anchors.xy), torch.as_tensor(xy), cfg.path_loss, generator=generator,
        extra_loss_db=torch.as_tensor(walls * cfg.wall_loss_db, dtype=torch.float64),
    ).numpy()
    out = []
    for r, st in enumerate(slot_t):
        got = rssi[r, : len(st)]
        ti, ai = np.nonzero(~np.isnan(got))
        out.append(Beacons(t=st[ti], anchor=ai, rssi=got[ti, ai]))
    return out
