"""A vectorised ray-casting pinhole camera for the floor plan (grayscale, 320x240 by default).

For a batch of camera poses, every image column casts one horizontal ray and intersects it with all
wall segments at once (a (B, W, S) tensor op); the nearest hit gives the distance ``t``, the depth
``z = t cos(phi)`` along the optical axis (``phi`` the column's angle off the axis), the face and
the position along it. A wall at depth ``z`` covers image rows
``cy - (H_wall - h_cam) fy / z .. cy + h_cam fy / z`` (the pinhole projection of its top and bottom
edges), i.e. a strip ``H_wall fy / z`` pixels high; partially covered pixels at the strip's ends are
blended by coverage. Wall texels are sampled from the mip-mapped atlas with trilinear filtering,
the level chosen from the texel footprint of a pixel (rows: ``texels_per_m z / fy``; columns: the
change of the texel coordinate between neighbouring columns on the same face), so the texture does
not alias and SIFT keypoints stay stable from frame to frame. Floor and ceiling are shaded by
distance. No Python loop runs over pixels, columns or poses (only over chunks of poses, to bound
memory).

Conventions: pose ``(x, y, theta)`` in the world frame, ``theta`` counter-clockwise from +x; image
column 0 is the left edge; pixel centres at integer coordinates, principal point at the centre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from .._checks import as_tensor, check_shape
from .floorplan import Floorplan
from .textures import TextureAtlas

__all__ = ["CameraConfig", "ShadingConfig", "RenderInfo", "Renderer"]


@dataclass(frozen=True)
class CameraConfig:
    """Pinhole camera on the robot, optical axis horizontal along the robot's heading.

    Attributes:
        width, height: image size (pixels).
        hfov_deg: horizontal field of view, edge to edge (degrees).
        height_m: camera height above the floor (m).
    """

    width: int = 320
    height: int = 240
    hfov_deg: float = 60.0
    height_m: float = 1.2

    def __post_init__(self) -> None:
        if int(self.width) < 2 or int(self.height) < 2:
            raise ValueError(f"camera: width and height must be >= 2, got {self.width}x{self.height}")
        if not 1.0 <= self.hfov_deg <= 170.0:
            raise ValueError(f"camera.hfov_deg: expected in [1, 170], got {self.hfov_deg}")

    @property
    def fx(self) -> float:
        return (self.width / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)

    @property
    def fy(self) -> float:
        return self.fx  # square pixels

    @property
    def cx(self) -> float:
        return (self.width - 1) / 2.0

    @property
    def cy(self) -> float:
        return (self.height - 1) / 2.0

    def intrinsics(self) -> dict[str, float]:
        """fx, fy, cx, cy (pixels), width, height, camera height (m), hfov (deg), for meta.json."""
        return {
            "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": int(self.width),
            "height": int(self.height), "camera_height": float(self.height_m),
            "hfov_deg": float(self.hfov_deg),
        }


@dataclass(frozen=True)
class ShadingConfig:
    """Lighting: wall value = texture * (ambient + diffuse |cos incidence|) * exp(-t / falloff_m);
    floor and ceiling fade from ``floor`` / ``ceiling`` towards ``far`` with distance."""

    ambient: float = 0.6
    diffuse: float = 0.4
    falloff_m: float = 40.0
    floor: float = 0.45
    ceiling: float = 0.8
    far: float = 0.3
    fade_m: float = 6.0


def _pack_pyramid(levels: list[np.ndarray]) -> tuple[np.ndarray, list[float], list[float]]:
    """Pack mip levels into one image: level 0 on top, the others side by side below it (2-texel
    gaps). Returns the image and each level's x and y offset."""
    h0, w0 = levels[0].shape
    rest_h = max((lv.shape[0] for lv in levels[1:]), default=0)
    rest_w = sum(lv.shape[1] + 2 for lv in levels[1:])
    packed = np.zeros((h0 + (2 + rest_h if len(levels) > 1 else 0), max(w0, rest_w)), np.float32)
    packed[:h0, :w0] = levels[0]
    xo, yo, x = [0.0], [0.0], 0
    for lv in levels[1:]:
        packed[h0 + 2 : h0 + 2 + lv.shape[0], x : x + lv.shape[1]] = lv
        xo.append(float(x))
        yo.append(float(h0 + 2))
        x += lv.shape[1] + 2
    return packed, xo, yo


class RenderInfo(NamedTuple):
    """Per-column ray hits. All (B, W): ``t`` distance along the ray (m), ``z`` depth along the
    optical axis (m), ``face`` index of the face hit (``2 * segment + side``), ``s`` distance along
    the segment (m)."""

    t: torch.Tensor
    z: torch.Tensor
    face: torch.Tensor
    s: torch.Tensor


class Renderer:
    """Renders grayscale views of a textured floor plan.

    Args:
        floorplan: the walls.
        atlas: their textures (:func:`~ssavlad_torch.sim.textures.build_atlas`).
        camera: intrinsics and mounting height.
        shading: lighting constants.
        device: where the geometry, the atlas and the images live.
        chunk: poses rendered at once (bounds the (chunk, W, S) intersection tensors).

    Example:
        >>> import numpy as np
        >>> from ssavlad_torch.sim.floorplan import FloorplanConfig, build_floorplan
        >>> from ssavlad_torch.sim.textures import TextureConfig, build_atlas
        >>> plan = build_floorplan(FloorplanConfig(size=(10.0, 8.0), wall_height=2.5))
        >>> atlas = build_atlas(plan, TextureConfig(pool=("noise",), levels=4), np.random.default_rng(0))
        >>> img = Renderer(plan, atlas, CameraConfig(width=64, height=48)).render(
        ...     torch.tensor([[2.0, 4.0, 0.0]]))
        >>> tuple(img.shape), img.dtype, bool(((img >= 0) & (img <= 1)).all())
        ((1, 48, 64), torch.float32, True)
    """

    def __init__(
        self,
        floorplan: Floorplan,
        atlas: TextureAtlas,
        camera: CameraConfig | None = None,
        shading: ShadingConfig | None = None,
        *,
        device: torch.device | str = "cpu",
        chunk: int = 16,
    ) -> None:
        self.camera = camera or CameraConfig()
        self.shading = shading or ShadingConfig()
        self.device = torch.device(device)
        self.chunk = int(chunk)
        f64 = dict(dtype=torch.float64, device=self.device)
        seg = torch.as_tensor(floorplan.segments, **f64)
        self.seg_a = seg[:, 0]
        self.seg_e = seg[:, 1] - seg[:, 0]
        self.seg_len = torch.linalg.vector_norm(self.seg_e, dim=1)
        self.seg_nl = torch.stack([-self.seg_e[:, 1], self.seg_e[:, 0]], dim=1) / self.seg_len[:, None]
        self.wall_height = float(floorplan.height)
        if abs(atlas.wall_height - self.wall_height) > 1e-9:
            raise ValueError(
                f"atlas: wall height {atlas.wall_height} differs from the floor plan's {self.wall_height}"
            )
        if len(atlas.u0) != 2 * len(floorplan):
            raise ValueError(f"atlas: has {len(atlas.u0)} faces, the floor plan {2 * len(floorplan)}")
        self.face_u0 = torch.as_tensor(atlas.u0, **f64)
        self.face_flip = torch.as_tensor(atlas.flip, dtype=torch.bool, device=self.device)
        self.face_len = torch.as_tensor(atlas.length, **f64)
        self.ppm = float(atlas.texels_per_m)
        self.n_levels = len(atlas.levels)
        packed, xo, yo = _pack_pyramid(atlas.levels)
        # (1, 1, Hp, Wp)
        self.tex = torch.as_tensor(packed, dtype=torch.float32, device=self.device)[None, None]
        f32 = dict(dtype=torch.float32, device=self.device)
        self.lvl_x0 = torch.as_tensor(xo, **f32)
        self.lvl_y0 = torch.as_tensor(yo, **f32)
        self.lvl_w = torch.as_tensor([lv.shape[1] for lv in atlas.levels], **f32)
        self.lvl_h = torch.as_tensor([lv.shape[0] for lv in atlas.levels], **f32)
        self.lvl_scale = torch.as_tensor([2.0**-k for k in range(self.n_levels)], **f32)
        cam = self.camera
        cols = torch.arange(cam.width, **f64)
        rows = torch.arange(cam.height, **f64)
        self.col_phi = torch.atan((cam.cx - cols) / cam.fx)  # (W,) ray angle, left positive
        self.col_cos = torch.cos(self.col_phi)
        self.row_slope = (cam.cy - rows) / cam.fy  # (H,) height gained per metre of depth
        sh = self.shading
        # Floor / ceiling values per row (rows at or near the horizon get the far value).
        with torch.no_grad():
            below = (rows - cam.cy).clamp_min(1e-6)
            above = (cam.cy - rows).clamp_min(1e-6)
            z_floor = cam.height_m * cam.fy / below
            z_ceil = (self.wall_height - cam.height_m) * cam.fy / above
            floor = sh.far + (sh.floor - sh.far) * torch.exp(-z_floor / sh.fade_m)
            ceil = sh.far + (sh.ceiling - sh.far) * torch.exp(-z_ceil / sh.fade_m)
            self.background = torch.where(rows > cam.cy, floor, ceil).to(torch.float32)  # (H,)

    def __repr__(self) -> str:
        c = self.camera
        return (
            f"Renderer({c.width}x{c.height}, hfov={c.hfov_deg} deg, segments={len(self.seg_len)}, "
            f"atlas={int(self.lvl_h[0])}x{int(self.lvl_w[0])} x {self.n_levels} levels, "
            f"device={self.device})"
        )

    def cast(self, poses: torch.Tensor) -> RenderInfo:
        """Cast one ray per image column from each pose (B, 3) and return the nearest wall hits."""
        p = poses[:, None, None, :2]  # (B, 1, 1, 2)
        ang = poses[:, 2:3] + self.col_phi[None]  # (B, W)
        d = torch.stack([torch.cos(ang), torch.sin(ang)], dim=-1)[:, :, None, :]  # (B, W, 1, 2)
        e = self.seg_e[None, None]  # (1, 1, S, 2)
        q = self.seg_a[None, None] - p  # (B, 1, S, 2)
        denom = d[..., 0] * e[..., 1] - d[..., 1] * e[..., 0]  # (B, W, S)
        safe = torch.where(denom.abs() > 1e-12, denom, torch.ones_like(denom))
        t = (q[..., 0] * e[..., 1] - q[..., 1] * e[..., 0]) / safe
        u = (q[..., 0] * d[..., 1] - q[..., 1] * d[..., 0]) / safe
        ok = (denom.abs() > 1e-12) & (t > 1e-9) & (u >= 0) & (u <= 1)
        t = torch.where(ok, t, torch.full_like(t, math.inf))
        tmin, idx = t.min(dim=-1)  # (B, W)
        frac = u.gather(-1, idx[..., None])[..., 0]
        s = frac * self.seg_len[idx]
        facing = (d[:, :, 0, :] * self.seg_nl[idx]).sum(-1)  # < 0: the ray meets the left face
        face = 2 * idx + (facing >= 0).long()
        return RenderInfo(t=tmin, z=tmin * self.col_cos[None], face=face, s=s)

    def _sample(self, level: torch.Tensor, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """Bilinear texture lookup at mip ``level`` (B, 1, W) for level-0 texel coordinates
        ``u`` (B, 1, W) and ``v`` (B, H, W); one fused ``grid_sample`` over the packed pyramid."""
        scale = self.lvl_scale[level]
        # Texel-centre coordinates inside the level, clamped so filtering never leaves its region.
        x = torch.minimum((u * scale - 0.5).clamp_min(0), self.lvl_w[level] - 1) + self.lvl_x0[level]
        y = torch.minimum((v * scale - 0.5).clamp_min(0), self.lvl_h[level] - 1) + self.lvl_y0[level]
        hp, wp = self.tex.shape[-2:]
        gx = (x * (2.0 / (wp - 1)) - 1.0).expand_as(y)
        gy = y * (2.0 / (hp - 1)) - 1.0
        grid = torch.stack([gx, gy], dim=-1).reshape(1, -1, y.shape[-1], 2)
        out = F.grid_sample(self.tex, grid, mode="bilinear", padding_mode="border", align_corners=True)
        return out.reshape(y.shape)

    def _render_chunk(self, poses: torch.Tensor) -> tuple[torch.Tensor, RenderInfo]:
        cam, sh = self.camera, self.shading
        info = self.cast(poses)
        t, z, face, s = info
        hit = torch.isfinite(t)
        z = torch.where(hit, z, torch.full_like(z, 1e6))
        along = torch.where(self.face_flip[face], self.face_len[face] - s, s)
        u = self.face_u0[face] + self.ppm * along  # (B, W) level-0 texel column
        # Texel footprint of one pixel: vertical from the depth, horizontal from the neighbours.
        dv = self.ppm * z / cam.fy
        du_step = (u[:, 1:] - u[:, :-1]).abs()
        same = face[:, 1:] == face[:, :-1]
        inf = torch.full_like(du_step, math.inf)
        step = torch.where(same, du_step, inf)
        pad = torch.full_like(step[:, :1], math.inf)
        left, right = torch.cat([pad, step], 1), torch.cat([step, pad], 1)
        both = torch.isfinite(left) & torch.isfinite(right)
        du = torch.where(both, 0.5 * (left + right), torch.minimum(left, right))
        du = torch.where(torch.isfinite(du), du, dv)
        lod = torch.log2(torch.maximum(du, dv).clamp_min(1.0)).clamp(0, self.n_levels - 1)
        l0 = torch.floor(lod).long().clamp(0, self.n_levels - 1)
        l1 = (l0 + 1).clamp(max=self.n_levels - 1)
        blend = (lod - l0).to(torch.float32)[:, None, :]
        # Height on the wall seen by each pixel, and the strip coverage of each pixel.
        zc = z[:, None, :]  # (B, 1, W)
        # v = ppm (H_wall - h) with the seen height h = h_cam + slope(row) z, in float32 per pixel.
        v = (self.ppm * (self.wall_height - cam.height_m)
             - (self.ppm * self.row_slope).to(torch.float32)[None, :, None] * zc.to(torch.float32))
        u3 = u.to(torch.float32)[:, None, :]
        l03, l13 = l0[:, None, :], l1[:, None, :]
        tex = self._sample(l03, u3, v) * (1 - blend) + self._sample(l13, u3, v) * blend
        light = sh.ambient + sh.diffuse * self._cos_incidence(poses, face)
        light = light * torch.exp(-torch.where(hit, t, torch.zeros_like(t)) / sh.falloff_m)
        wall = tex * light.to(torch.float32)[:, None, :]
        rows = torch.arange(cam.height, dtype=torch.float32, device=self.device)[None, :, None]
        inv_z = torch.where(hit, 1.0 / z, torch.zeros_like(z))[:, None, :]  # no wall: empty strip
        top = (cam.cy - (self.wall_height - cam.height_m) * cam.fy * inv_z).to(torch.float32)
        bottom = (cam.cy + cam.height_m * cam.fy * inv_z).to(torch.float32)
        cover = (torch.minimum(rows + 0.5, bottom) - torch.maximum(rows - 0.5, top)).clamp_(0, 1)
        bg = self.background[None, :, None]
        img = bg + cover * (wall - bg)
        return img.clamp_(0.0, 1.0), info

    def _cos_incidence(self, poses: torch.Tensor, face: torch.Tensor) -> torch.Tensor:
        """(B, W) |cos| of the angle between each column's ray and the normal of the face it hits."""
        ang = poses[:, 2:3] + self.col_phi[None]
        nl = self.seg_nl[face // 2]
        return (torch.cos(ang) * nl[..., 0] + torch.sin(ang) * nl[..., 1]).abs()

    @torch.no_grad()
    def render(
        self, poses: torch.Tensor | np.ndarray, *, return_info: bool = False
    ) -> torch.Tensor | tuple[torch.Tensor, RenderInfo]:
        """Render the views from camera poses.

        Args:
            poses: (B, 3) as (x, y, theta), metres and radians.
            return_info: also return the per-column :class:`RenderInfo`.

        Returns:
            images (B, H, W) float32 in [0, 1] on the renderer's device (and the info if asked).
        """
        poses = as_tensor(poses, "poses", dtype=torch.float64, device=self.device)
        check_shape(poses, "poses", ("B", 3))
        imgs, infos = [], []
        for i in range(0, poses.shape[0], self.chunk):  # chunks bound memory; each is one batched op
            img, info = self._render_chunk(poses[i : i + self.chunk])
            imgs.append(img)
            infos.append(info)
        cam = self.camera
        if not imgs:
            empty = torch.zeros((0, cam.height, cam.width), dtype=torch.float32, device=self.device)
            z = torch.zeros((0, cam.width), dtype=torch.float64, device=self.device)
            return (empty, RenderInfo(z, z, z.long(), z)) if return_info else empty
        out = torch.cat(imgs)
        if not return_info:
            return out
        return out, RenderInfo(*(torch.cat([getattr(i, k) for i in infos]) for k in RenderInfo._fields))
