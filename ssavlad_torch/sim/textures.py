"""Wall textures: real photographs shipped with scikit-image and procedural patterns, packed with the
posters into one mip-mapped texture atlas that the renderer samples.

Each visible wall face is split into panels of about ``panel_width`` metres; each panel takes a
texture drawn (with replacement) from the pool. A photograph drawn twice looks the same in both
places, which makes those places deliberately ambiguous, as repeated decor is in real buildings;
procedural textures are drawn from their own seed per panel, so each instance is unique.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import cv2
import numpy as np

from .floorplan import Floorplan

__all__ = [
    "PHOTOS", "PROCEDURAL", "TextureConfig", "TextureAtlas", "photo", "procedural", "make_texture",
    "build_atlas",
]

#: Photographs in ``skimage.data`` that ship with scikit-image (no download needed).
PHOTOS = (
    "astronaut", "brick", "camera", "cat", "chelsea", "clock", "coffee", "coins", "grass", "gravel",
    "moon", "page", "rocket", "text", "logo", "hubble_deep_field", "immunohistochemistry", "retina",
    "colorwheel", "cell",
)
#: Procedural textures, generated from a seed.
PROCEDURAL = ("noise", "blobs", "bricks", "tiles")


@dataclass(frozen=True)
class TextureConfig:
    """Texturing of the walls.

    Attributes:
        pool: texture names for wall panels (from :data:`PHOTOS` and :data:`PROCEDURAL`).
        panel_width: target panel width (m); each face is split into equal panels near it.
        texels_per_m: texture resolution on the walls at mip level 0.
        albedo: (min, max) of the random brightness gain per panel.
        levels: number of mip levels (level k has 2^-k the resolution).
    """

    pool: tuple[str, ...] = (
        "brick", "gravel", "grass", "coffee", "astronaut", "camera", "coins", "page", "text", "clock",
        "cell", "immunohistochemistry", "hubble_deep_field", "noise", "blobs", "bricks", "tiles",
    )
    panel_width: float = 2.5
    texels_per_m: float = 100.0
    albedo: tuple[float, float] = (0.65, 1.0)
    levels: int = 6

    def __post_init__(self) -> None:
        bad = [n for n in self.pool if n not in PHOTOS and n not in PROCEDURAL]
        if bad or not self.pool:
            raise ValueError(f"textures.pool: unknown texture(s) {bad}; choose from {PHOTOS + PROCEDURAL}")
        if not self.panel_width > 0 or not self.texels_per_m > 0:
            raise ValueError("textures.panel_width and textures.texels_per_m must be > 0")
        if not 1 <= int(self.levels) <= 10:
            raise ValueError(f"textures.levels: expected 1..10, got {self.levels}")
        lo, hi = self.albedo
        if not 0 < lo <= hi <= 1:
            raise ValueError(f"textures.albedo: expected 0 < min <= max <= 1, got {self.albedo}")


@functools.lru_cache(maxsize=None)
def _photo_cached(name: str) -> np.ndarray:
    import skimage.data  # optional dependency (extra "sim"), imported only when a photo is used

    img = np.asarray(getattr(skimage.data, name)())
    if img.ndim == 3:
        img = img[..., :3]
        img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
    img = img.astype(np.float32) / 255.0
    img.setflags(write=False)
    return img


def photo(name: str) -> np.ndarray:
    """A scikit-image sample photograph as grayscale float32 (H, W) in [0, 1] (read-only, cached)."""
    if name not in PHOTOS:
        raise ValueError(f"photo: unknown name {name!r}; choose from {PHOTOS}")
    return _photo_cached(name)


def _normalise(a: np.ndarray) -> np.ndarray:
    lo, hi = np.percentile(a, [1, 99])
    return np.clip((a - lo) / max(hi - lo, 1e-6), 0.0, 1.0).astype(np.float32)


def procedural(kind: str, h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """A procedural texture (h, w) float32 in [0, 1].

    ``noise``: multi-octave value noise; ``blobs``: overlapping discs of random gray; ``bricks``:
    bricks with mortar and per-brick shade; ``tiles``: a mosaic of random gray squares.
    """
    if kind == "noise":
        acc = np.zeros((h, w), np.float32)
        for k in range(1, 6):
            cells = rng.random((max(2, h >> (6 - k)), max(2, w >> (6 - k)))).astype(np.float32)
            acc += cv2.resize(cells, (w, h), interpolation=cv2.INTER_CUBIC) * 0.6**k
        return _normalise(acc)
    if kind == "blobs":
        img = np.full((h, w), float(rng.uniform(0.3, 0.7)), np.float32)
        n = int(h * w / 900)
        cx, cy = rng.integers(0, w, n), rng.integers(0, h, n)
        r = rng.integers(3, max(4, h // 10), n)
        g = rng.random(n)
        for x, y, rr, gg in zip(cx.tolist(), cy.tolist(), r.tolist(), g.tolist()):
            cv2.circle(img, (x, y), rr, float(gg), -1, lineType=cv2.LINE_AA)
        return cv2.GaussianBlur(img, (0, 0), 1.0)
    if kind == "bricks":
        bh = max(4, h // int(rng.integers(8, 14)))
        bw = int(bh * rng.uniform(2.0, 3.0))
        img = np.full((h, w), 0.25, np.float32)
        for row, y0 in enumerate(range(0, h, bh)):
            off = (bw // 2) * (row % 2)
            xs = list(range(-off, w, bw))
            shades = rng.uniform(0.45, 0.95, len(xs))
            for x0, s in zip(xs, shades.tolist()):
                cv2.rectangle(img, (x0 + 1, y0 + 1), (x0 + bw - 2, y0 + bh - 2), float(s), -1)
        img += rng.normal(0.0, 0.04, (h, w)).astype(np.float32)
        return np.clip(cv2.GaussianBlur(img, (0, 0), 0.7), 0.0, 1.0)
    if kind == "tiles":
        n = int(rng.integers(6, 12))
        grid = rng.random((n, max(1, round(n * w / h)))).astype(np.float32)
        img = cv2.resize(grid, (w, h), interpolation=cv2.INTER_NEAREST)
        return cv2.GaussianBlur(img, (0, 0), 0.8)
    raise ValueError(f"procedural: unknown kind {kind!r}; choose from {PROCEDURAL}")


def make_texture(name: str, h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """A texture of exactly (h, w): a photograph centre-cropped to the aspect and resized, or a
    procedural pattern generated from ``rng``."""
    if name in PROCEDURAL:
        return procedural(name, h, w, rng)
    img = photo(name)
    ph, pw = img.shape
    if pw / ph > w / h:  # too wide: crop the width
        cw = max(1, round(ph * w / h))
        img = img[:, (pw - cw) // 2 : (pw - cw) // 2 + cw]
    else:
        ch = max(1, round(pw * h / w))
        img = img[(ph - ch) // 2 : (ph - ch) // 2 + ch]
    interp = cv2.INTER_AREA if img.shape[0] > h else cv2.INTER_CUBIC
    return np.clip(cv2.resize(np.ascontiguousarray(img), (w, h), interpolation=interp), 0.0, 1.0)


@dataclass
class TextureAtlas:
    """All wall faces' textures side by side in one image, with its mip pyramid.

    A point at distance ``s`` (m) from a segment's start, at height ``z`` (m) above the floor, on face
    ``f`` (``2 * segment`` = the face on the segment's left, ``2 * segment + 1`` its right) has the
    level-0 texel coordinates ``u = u0[f] + texels_per_m * (length[f] - s if flip[f] else s)`` and
    ``v = texels_per_m * (wall_height - z)``: textures read left to right for a viewer facing the
    face, top row at the top of the wall.

    Attributes:
        levels: mip pyramid, level k (H / 2^k, W / 2^k) float32 in [0, 1].
        u0: (F,) first texel column of each face (level 0); faces never seen (the outline's outside)
            have no texels.
        flip: (F,) whether ``u`` runs against the segment direction on that face.
        length: (F,) face length (m).
        visible: (F,) whether the face can be seen from inside the outline.
        texels_per_m: level-0 resolution.
        wall_height: metres covered by texel rows ``0 .. texels_per_m * wall_height``.
        panels: (face, s0, s1, texture name) of every panel, for inspection.
    """

    levels: list[np.ndarray]
    u0: np.ndarray
    flip: np.ndarray
    length: np.ndarray
    visible: np.ndarray
    texels_per_m: float
    wall_height: float
    panels: list[tuple[int, float, float, str]] = field(default_factory=list)

    def texel_u(self, face: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Level-0 texel column of distance ``s`` (m) along ``face``."""
        face = np.asarray(face)
        along = np.where(self.flip[face], self.length[face] - s, s)
        return self.u0[face] + self.texels_per_m * along

    def rebuild_mips(self) -> None:
        """Recompute levels 1.. from level 0 (after painting posters)."""
        for k in range(1, len(self.levels)):
            prev = self.levels[k - 1]
            self.levels[k] = cv2.resize(
                prev, (prev.shape[1] // 2, prev.shape[0] // 2), interpolation=cv2.INTER_AREA
            )


_PAD = 8  # texels of edge-replicated border around each face, so filtering never bleeds across faces


def build_atlas(floorplan: Floorplan, cfg: TextureConfig, rng: np.random.Generator) -> TextureAtlas:
    """Texture every visible wall face with panels drawn from ``cfg.pool`` (seeded by ``rng``)."""
    ppm = float(cfg.texels_per_m)
    step = 2 ** (int(cfg.levels) - 1)
    tex_h = int(np.ceil(floorplan.height * ppm / step) * step)
    seg = floorplan.segments
    n_faces = 2 * len(seg)
    lengths = np.repeat(floorplan.lengths, 2)
    normals = np.repeat(floorplan.left_normals, 2, axis=0) * np.tile([[1.0], [-1.0]], (len(seg), 1))
    mid = np.repeat(seg.mean(axis=1), 2, axis=0)
    visible = floorplan.inside(mid + 0.05 * normals)
    # Left faces (even) are seen by a viewer on the segment's left; their u runs end -> start.
    flip = np.tile([True, False], len(seg))
    strips: list[np.ndarray] = []
    u0 = np.zeros(n_faces)
    panels: list[tuple[int, float, float, str]] = []
    cursor = 0
    for f in range(n_faces):
        if not visible[f]:
            continue
        width = max(1, int(np.ceil(lengths[f] * ppm)))
        n_pan = max(1, int(round(lengths[f] / cfg.panel_width)))
        edges = np.linspace(0, width, n_pan + 1).round().astype(int)
        strip = np.empty((tex_h, width), np.float32)
        names = rng.choice(len(cfg.pool), n_pan)
        gains = rng.uniform(cfg.albedo[0], cfg.albedo[1], n_pan)
        for p in range(n_pan):
            name = cfg.pool[int(names[p])]
            w = int(edges[p + 1] - edges[p])
            if w <= 0:
                continue
            strip[:, edges[p] : edges[p + 1]] = make_texture(name, tex_h, w, rng) * np.float32(gains[p])
            panels.append((f, float(edges[p] / ppm), float(edges[p + 1] / ppm), name))
        strip = np.pad(strip, ((0, 0), (_PAD, _PAD)), mode="edge")
        u0[f] = cursor + _PAD
        cursor += strip.shape[1]
        strips.append(strip)
    if not strips:
        raise ValueError("build_atlas: no wall face is visible from inside the outline")
    atlas = np.concatenate(strips, axis=1)
    pad_w = (-atlas.shape[1]) % step
    atlas = np.pad(atlas, ((0, 0), (0, pad_w)), mode="edge")
    levels = [np.ascontiguousarray(atlas)] + [np.zeros(0, np.float32)] * (int(cfg.levels) - 1)
    out = TextureAtlas(
        levels=levels, u0=u0, flip=flip, length=lengths, visible=visible, texels_per_m=ppm,
        wall_height=floorplan.height, panels=panels,
    )
    out.rebuild_mips()
    return out
