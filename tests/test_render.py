"""Renderer: pinhole geometry against closed forms and a plain loop, turning, anti-aliasing,
similarity of nearby views, SIFT keypoints on rendered frames, batching and determinism."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from ssavlad_torch.sim.conditions import Condition, apply_condition, to_uint8
from ssavlad_torch.sim.floorplan import FloorplanConfig, build_floorplan
from ssavlad_torch.sim.render import CameraConfig, Renderer, ShadingConfig
from ssavlad_torch.sim.robot import follow_route, offset_route
from ssavlad_torch.sim.textures import TextureConfig, build_atlas
from ssavlad_torch.sim.world import World, load_world_config

REPO = Path(__file__).resolve().parents[1]
FLAT = ShadingConfig(ambient=1.0, diffuse=0.0, falloff_m=1e12, floor=0.0, ceiling=0.0, far=0.0)


def _box(size=(10.0, 8.0), walls=(), pool=("noise",), levels=6):
    plan = build_floorplan(FloorplanConfig(size=size, wall_height=2.5, walls=walls))
    atlas = build_atlas(plan, TextureConfig(pool=pool, levels=levels), np.random.default_rng(0))
    return plan, atlas


@pytest.fixture(scope="module")
def white_box():
    """A 10 x 8 m room with plain white walls, black floor and ceiling: pixel value = wall coverage."""
    plan, atlas = _box()
    for lv in atlas.levels:
        lv[:] = 1.0
    return Renderer(plan, atlas, CameraConfig(), FLAT)


@pytest.fixture(scope="module")
def small_world() -> World:
    return World.build(load_world_config(REPO / "configs" / "world_small.yaml"))


@pytest.mark.parametrize("d", [3.5, 5.0, 8.0])
def test_strip_height_at_center_column(white_box, d):
    cam = white_box.camera
    img = white_box.render(torch.tensor([[10.0 - d, 4.0, 0.0]])).numpy()[0]  # facing the east wall x = 10
    expected = 2.5 * cam.fy / d  # pinhole: H_wall fy / z
    for c in (cam.width // 2 - 1, cam.width // 2):  # the two columns either side of the optical axis
        assert abs(img[:, c].sum() - expected) < 0.05
        assert abs(int((img[:, c] > 0.5).sum()) - expected) <= 1.0
    # The strip's ends are where the projections of the wall's top and bottom fall.
    rows = np.flatnonzero(img[:, cam.width // 2] > 0.5)
    assert abs(rows[0] - (cam.cy - (2.5 - cam.height_m) * cam.fy / d)) <= 1.0
    assert abs(rows[-1] - (cam.cy + cam.height_m * cam.fy / d)) <= 1.0


def test_fronto_parallel_wall_has_constant_strip_height(white_box):
    # z (depth along the optical axis), not the ray length, sets the strip height: a wall facing the
    # camera squarely is a rectangle in a pinhole image.
    img = white_box.render(torch.tensor([[5.0, 4.0, 0.0]])).numpy()[0]
    heights = img.sum(axis=0)
    assert np.ptp(heights[40:280]) < 0.05


def _reference_hits(plan, pose, phis):
    """Plain loop: for each ray angle, the nearest intersection distance over all wall segments."""
    out = []
    for phi in phis:
        a = pose[2] + phi
        dx, dy = math.cos(a), math.sin(a)
        best = math.inf
        for (x0, y0), (x1, y1) in plan.segments:
            ex, ey = x1 - x0, y1 - y0
            den = dx * ey - dy * ex
            if abs(den) < 1e-12:
                continue
            qx, qy = x0 - pose[0], y0 - pose[1]
            t = (qx * ey - qy * ex) / den
            u = (qx * dy - qy * dx) / den
            if t > 1e-9 and 0 <= u <= 1:
                best = min(best, t)
        out.append(best)
    return np.array(out)


def test_cast_matches_reference_loop(small_world):
    r = small_world.renderer
    poses = np.array([[1.5, 7.5, 0.3], [10.0, 11.0, 2.0], [17.0, 2.0, -1.0]])
    info = r.cast(torch.as_tensor(poses))
    cam = r.camera
    phis = np.arctan((cam.cx - np.arange(cam.width)) / cam.fx)
    for b, pose in enumerate(poses):
        ref = _reference_hits(small_world.floorplan, pose, phis)
        np.testing.assert_allclose(info.t[b].numpy(), ref, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(info.z[b].numpy(), ref * np.cos(phis), rtol=1e-10, atol=1e-10)


def test_turning_shifts_content_by_the_ray_angles(small_world):
    r = small_world.renderer
    cam = r.camera
    pose = np.array([2.0, 7.5, 0.2])
    phi = lambda c: math.atan((cam.cx - c) / cam.fx)  # noqa: E731
    for c1, c2 in [(40, 200), (10, 300), (150, 290)]:
        alpha = phi(c1) - phi(c2)  # turning left by alpha brings column c1's ray to column c2
        img1, i1 = r.render(torch.as_tensor(pose[None]), return_info=True)
        img2, i2 = r.render(torch.as_tensor((pose + [0, 0, alpha])[None]), return_info=True)
        assert i2.t[0, c2].item() == pytest.approx(i1.t[0, c1].item(), rel=1e-9)
        assert int(i2.face[0, c2]) == int(i1.face[0, c1])
        assert i2.s[0, c2].item() == pytest.approx(i1.s[0, c1].item(), abs=1e-9)
        # Same world ray, different angle off the axis: the column is rescaled about cy by
        # z1 / z2 = cos(phi1) / cos(phi2). Resample column c1 accordingly and compare.
        k = math.cos(phi(c2)) / math.cos(phi(c1))
        rows = np.arange(cam.height)
        col1 = img1[0, :, c1].numpy()
        pred = np.interp(cam.cy + (rows - cam.cy) * k, rows, col1)
        got = img2[0, :, c2].numpy()
        inner = slice(5, cam.height - 5)
        err = np.abs(pred - got)[inner].mean()
        assert err < 0.02
        assert err < 0.25 * np.abs(img1[0, :, c2].numpy() - got)[inner].mean()  # not trivially equal


def test_turning_by_the_fov_abuts_the_views(small_world):
    # Turning left by exactly the field of view puts the new view's right edge on the old view's
    # left edge (the field of view spans the outer pixel boundaries): the edge columns are
    # neighbouring rays, half a pixel either side of the shared boundary, and see adjacent points.
    r = small_world.renderer
    cam = r.camera
    pose = torch.tensor([[12.0, 7.5, 0.1]], dtype=torch.float64)  # left edge ray meets the corridor wall
    turned = pose + torch.tensor([[0.0, 0.0, math.radians(cam.hfov_deg)]], dtype=torch.float64)
    gap = float(turned[0, 2] + r.col_phi[-1] - (pose[0, 2] + r.col_phi[0]))
    half_edge = math.atan(cam.width / 2 / cam.fx) - math.atan(cam.cx / cam.fx)
    assert gap == pytest.approx(2 * half_edge, rel=1e-9)
    assert gap == pytest.approx(float(r.col_phi[0] - r.col_phi[1]), rel=0.01)
    a_info, b_info = r.cast(pose), r.cast(turned)
    assert int(a_info.face[0, 0]) == int(b_info.face[0, -1])
    neighbour = abs(float(a_info.s[0, 0] - a_info.s[0, 1]))
    assert abs(float(a_info.s[0, 0] - b_info.s[0, -1])) == pytest.approx(neighbour, rel=0.05)
    # And turning by a full circle gives the same image.
    a = r.render(pose)
    b = r.render(pose + torch.tensor([[0.0, 0.0, 2 * math.pi]], dtype=torch.float64))
    assert torch.allclose(a, b, atol=1e-5)


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


def test_nearby_poses_more_similar_than_distant(small_world):
    r = small_world.renderer
    bases = np.array([[2.0, 7.5, 0.0], [10.0, 12.0, 1.0], [17.5, 2.5, -2.0], [14.0, 7.5, math.pi]])
    near = bases + [0.1, 0.05, 0.02]
    far = bases + [3.0, 0.0, 0.0]
    turned = bases + [0.0, 0.0, math.pi / 2]
    imgs = (r.render(torch.as_tensor(np.concatenate([bases, near, far, turned]))).numpy()
            .reshape(4, len(bases), -1))
    for i in range(len(bases)):
        s_near = _ncc(imgs[0, i], imgs[1, i])
        assert s_near > _ncc(imgs[0, i], imgs[2, i])
        assert s_near > _ncc(imgs[0, i], imgs[3, i])
        assert s_near > 0.5


def test_mipmapping_suppresses_aliasing():
    # A fine random texture on a distant wall: with mip levels each pixel averages its texel
    # footprint (close to the texture mean); with a single level, pixels pick isolated texels.
    plan, atlas = _box(size=(40.0, 8.0), pool=("tiles",), levels=6)
    rng = np.random.default_rng(1)
    atlas.levels[0][:] = rng.random(atlas.levels[0].shape).astype(np.float32) > 0.5
    atlas.rebuild_mips()
    single = type(atlas)(
        levels=[atlas.levels[0]], u0=atlas.u0, flip=atlas.flip, length=atlas.length, visible=atlas.visible,
        texels_per_m=atlas.texels_per_m, wall_height=atlas.wall_height,
    )
    pose = torch.tensor([[2.0, 4.0, 0.0]])  # 38 m from the far wall: ~14 texels per pixel
    mip = Renderer(plan, atlas, CameraConfig(), FLAT).render(pose)[0]
    raw = Renderer(plan, single, CameraConfig(), FLAT).render(pose)[0]
    core = (slice(112, 128), slice(135, 185))  # inside the far wall's strip
    assert float(mip[core].std()) < 0.1
    assert float(raw[core].std()) > 0.2
    assert float(mip[core].mean()) == pytest.approx(0.5, abs=0.05)


def test_sift_finds_enough_keypoints_on_rendered_frames(small_world):
    cfg = small_world.config
    route = np.asarray(cfg.route)
    run = follow_route(route, cfg.robot)
    db = run.pose[run.frames][::4]
    q_cond = cfg.queries[0]
    qrun = follow_route(offset_route(route, q_cond.lateral_offset), cfg.robot, speed_scale=q_cond.speed_scale)
    qp = qrun.pose[qrun.frames][::4]
    sift = cv2.SIFT_create()
    g = torch.Generator().manual_seed(0)
    db_imgs = to_uint8(small_world.renderer.render(db))
    q_imgs = to_uint8(apply_condition(small_world.renderer.render(qp), q_cond, generator=g))
    for imgs in (db_imgs, q_imgs):
        assert imgs.shape[1:] == (240, 320)
        counts = [len(sift.detect(im, None)) for im in imgs]
        assert np.mean(counts) >= 100, counts


def test_batched_equals_single_and_chunking(small_world):
    r = small_world.renderer
    poses = torch.tensor([[1.5, 7.5, 0.0], [10.0, 12.0, 1.0], [17.5, 2.5, -2.0]], dtype=torch.float64)
    batch = r.render(poses)
    for i in range(len(poses)):
        assert torch.equal(r.render(poses[i : i + 1])[0], batch[i])
    one = Renderer(small_world.floorplan, small_world.atlas, r.camera, r.shading, chunk=1)
    assert torch.equal(one.render(poses), batch)
    assert batch.dtype == torch.float32 and batch.shape == (3, 240, 320)
    assert float(batch.min()) >= 0 and float(batch.max()) <= 1
    assert r.render(torch.zeros((0, 3))).shape == (0, 240, 320)


def test_camera_intrinsics_and_bad_poses(small_world):
    cam = CameraConfig()
    assert cam.fx == pytest.approx(160.0 / math.tan(math.radians(30.0)))
    assert (cam.cx, cam.cy) == (159.5, 119.5)
    with pytest.raises(ValueError, match=r"poses: expected shape \(B, 3\), got \(3,\)"):
        small_world.renderer.render(torch.zeros(3))
    with pytest.raises(ValueError, match="hfov_deg"):
        CameraConfig(hfov_deg=200.0)


def test_condition_changes():
    img = torch.rand((2, 60, 80), generator=torch.Generator().manual_seed(0))
    assert torch.equal(apply_condition(img, Condition(), generator=torch.Generator()), img)
    dark = apply_condition(img, Condition(gain=0.5), generator=torch.Generator())
    assert torch.allclose(dark, img * 0.5)
    gam = apply_condition(img, Condition(gamma=2.0), generator=torch.Generator())
    assert torch.allclose(gam, img**2)
    blurred = apply_condition(img, Condition(blur_sigma=1.5), generator=torch.Generator())
    ref = np.stack([cv2.GaussianBlur(im, (0, 0), 1.5, borderType=cv2.BORDER_REFLECT_101,
                                     ) for im in img.numpy()])
    # cv2 truncates the kernel at a different radius; the cores agree closely.
    assert np.abs(blurred.numpy() - ref)[:, 5:-5, 5:-5].max() < 5e-3
    n1 = apply_condition(img, Condition(noise_std=0.05), generator=torch.Generator().manual_seed(3))
    n2 = apply_condition(img, Condition(noise_std=0.05), generator=torch.Generator().manual_seed(3))
    assert torch.equal(n1, n2)
    assert 0.03 < float((n1 - img)[:, 10:-10, 10:-10].std()) < 0.06
    with pytest.raises(ValueError, match="gain"):
        Condition(gain=0.0)


def test_render_on_device_matches_cpu(small_world, device):
    # Run with --device cuda to check a GPU: geometry and texture sampling move with the renderer.
    poses = torch.tensor([[1.5, 7.5, 0.0], [10.0, 12.0, 1.0]], dtype=torch.float64)
    r = Renderer(small_world.floorplan, small_world.atlas, small_world.renderer.camera,
                 small_world.renderer.shading, device=device)
    img = r.render(poses.to(device))
    assert img.device.type == torch.device(device).type
    assert torch.allclose(img.cpu(), small_world.renderer.render(poses), atol=2e-3)
