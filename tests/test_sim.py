"""Synthetic world: floor plan, routes that never cross walls, the differential-drive model and its
odometry noise (Eq. 19) against plain references, posters and sightings, WSN beacons, configs,
deterministic generation and the make-world CLI."""

from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from ssavlad_torch.cli import main as cli_main
from ssavlad_torch.datasets.format import load_dataset
from ssavlad_torch.datasets.types import Odometry, PoseTrack
from ssavlad_torch.motion import DiffDrive, travels_from_velocity
from ssavlad_torch.sim.floorplan import FloorplanConfig, WallConfig, build_floorplan
from ssavlad_torch.sim.generate import ensure_world, generate_world
from ssavlad_torch.sim.landmarks import SightingConfig, simulate_sightings
from ssavlad_torch.sim.network import WSNConfig, place_anchors, simulate_beacon_logs
from ssavlad_torch.sim.robot import (
    OdometryNoise,
    arc_step,
    check_clearance,
    check_route,
    follow_route,
    integrate_odometry,
    noisy_odometry,
    offset_route,
)
from ssavlad_torch.sim.world import World, load_world_config, world_config_from_dict
from ssavlad_torch.wsn import PathLoss

REPO = Path(__file__).resolve().parents[1]

# A tiny world: two rooms joined by a door, a short route, small images; generated in about a second.
TINY = {
    "name": "tiny",
    "seed": 7,
    "floorplan": {"size": [8.0, 5.0], "walls": [{"start": [4, 0], "end": [4, 5], "doors": [[2.5, 1.2]]}]},
    "textures": {"texels_per_m": 60},
    "posters": {"count": 3},
    "camera": {"width": 160, "height": 120},
    "robot": {"camera_rate_hz": 2.0},
    "route": [[1.0, 2.5], [3.0, 2.5], [5.5, 2.5], [6.5, 3.8], [6.5, 1.2], [5.5, 2.5], [1.5, 2.5]],
    "queries": [{"gain": 0.8, "gamma": 1.1, "noise_std": 0.02, "blur_sigma": 0.8, "lateral_offset": 0.2}],
    "train": {"count": 6},
    "wsn": {"spacing": 3.0},
}


@pytest.fixture(scope="module")
def small_cfg():
    return load_world_config(REPO / "configs" / "world_small.yaml")


@pytest.fixture(scope="module")
def tiny_world(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny") / "world"
    return generate_world(world_config_from_dict(TINY), out, progress=False)


# ---------------------------------------------------------------- floor plan


def test_floorplan_splits_walls_at_doors():
    plan = build_floorplan(FloorplanConfig(size=(8, 5), walls=(WallConfig((4, 0), (4, 5), ((2.5, 1.2),)),)))
    assert len(plan) == 4 + 2  # the outline and the wall's two pieces either side of the door
    pieces = plan.segments[plan.wall == 4]
    np.testing.assert_allclose(pieces, [[[4, 0], [4, 1.9]], [[4, 3.1], [4, 5]]])
    # Through the door: no crossing; through the wall: a crossing.
    assert not plan.crossings([[3, 2.5]], [[5, 2.5]]).any()
    assert plan.crossings([[3, 1.0]], [[5, 1.0]]).sum() == 1
    assert plan.walls_between(np.array([[1.0, 1.0]]), np.array([[7.0, 1.0]]))[0] == 1
    np.testing.assert_allclose(plan.distance(np.array([[3.5, 1.0], [4.0, 2.5]])), [0.5, 0.6])


def test_floorplan_errors_name_the_wall():
    with pytest.raises(ValueError, match=r"walls\[0\]: door .* does not fit"):
        build_floorplan(FloorplanConfig(size=(8, 5), walls=(WallConfig((4, 0), (4, 5), ((4.8, 1.0),)),)))
    with pytest.raises(ValueError, match=r"walls\[1\]: point \[9.0, 1.0\] is outside the outline"):
        build_floorplan(FloorplanConfig(size=(8, 5),
                                        walls=(WallConfig((1, 1), (2, 1)), WallConfig((1, 1), (9, 1)))))


# ---------------------------------------------------------------- motion model and odometry


def test_arc_step_matches_paper_equations():
    """Eqs. 14-18 written out with wheel travels S_L, S_R and the wheel base b."""
    rng = np.random.default_rng(0)
    b = 0.26
    for _ in range(50):
        x, y, th = rng.normal(size=3)
        s_l, s_r = rng.uniform(-0.05, 0.1, 2)
        if rng.random() < 0.2:
            s_r = s_l  # straight: dtheta = 0, the chord limit
        S = (s_l + s_r) / 2
        dth = (s_r - s_l) / b
        D = S if dth == 0 else 2 * (S / dth) * math.sin(dth / 2)
        ref = [x + D * math.cos(th + dth / 2), y + D * math.sin(th + dth / 2), th + dth]
        np.testing.assert_allclose(arc_step(np.array([x, y, th]), np.float64(S), np.float64(dth)), ref,
                                   atol=1e-12)


def test_integrate_odometry_matches_a_loop(small_cfg):
    run = follow_route(np.asarray(small_cfg.route)[:4], small_cfg.robot)
    o = Odometry(run.t, run.v, run.omega)
    got = integrate_odometry(run.pose[0], o)
    pose = run.pose[0].copy()
    ref = [pose.copy()]
    for k in range(len(run.t) - 1):
        dt = run.t[k + 1] - run.t[k]
        pose = arc_step(pose, np.float64(run.v[k] * dt), np.float64(run.omega[k] * dt))
        ref.append(pose.copy())
    ref = np.array(ref)
    np.testing.assert_allclose(got[:, :2], ref[:, :2], atol=1e-9)
    np.testing.assert_allclose(np.angle(np.exp(1j * (got[:, 2] - ref[:, 2]))), 0, atol=1e-9)
    # Noise-free odometry integrates back to the ground truth exactly.
    np.testing.assert_allclose(got[:, :2], run.pose[:, :2], atol=1e-9)
    np.testing.assert_allclose(np.angle(np.exp(1j * (got[:, 2] - run.pose[:, 2]))), 0, atol=1e-9)


def test_odometry_noise_follows_eq19(small_cfg):
    run = follow_route(np.asarray(small_cfg.route), small_cfg.robot)
    noise = OdometryNoise(k_s=4e-4, k_s_theta=1e-4, k_theta_theta=1e-3)
    dt = np.diff(run.t)
    s, dth = run.v[:-1] * dt, run.omega[:-1] * dt
    rng = np.random.default_rng(1)
    # Per step: standardised residuals are N(0, 1) under the configured variances.
    o = noisy_odometry(run, noise, rng)
    es = (o.v[:-1] * dt - s)[s > 0] / np.sqrt(noise.k_s * s[s > 0])
    var_th = noise.k_s_theta * np.abs(s) + noise.k_theta_theta * np.abs(dth)
    eth = (o.omega[:-1] * dt - dth)[var_th > 0] / np.sqrt(var_th[var_th > 0])
    for e in (es, eth):
        assert abs(e.mean()) < 0.1 and 0.9 < e.var() < 1.1, (e.mean(), e.var())
    # Integrated: the final heading error spreads as the sum of the step variances, and the
    # dead-reckoned trajectory stays near the truth within that spread.
    finals = np.array([integrate_odometry(run.pose[0], noisy_odometry(run, noise, rng))[-1]
                       for _ in range(300)])
    err_th = np.angle(np.exp(1j * (finals[:, 2] - run.pose[-1, 2])))
    assert err_th.var() == pytest.approx(var_th.sum(), rel=0.2)
    pos_err = np.linalg.norm(finals[:, :2] - run.pose[-1, :2], axis=1)
    one = np.linalg.norm(integrate_odometry(run.pose[0], o)[-1, :2] - run.pose[-1, :2])
    assert one <= np.quantile(pos_err, 0.999)
    assert OdometryNoise().eq19() == {"k_x": 2e-4, "k_y": 2e-4, "k_s_theta": 5e-5, "k_theta_theta": 5e-4}


def test_generated_odometry_agrees_with_the_motion_model(tiny_world):
    # The project's DiffDrive (Eqs. 14-19) dead-reckons the stored v / omega exactly as the
    # generator's own integration does, and takes the meta.json Eq. 19 constants as they are.
    meta = tiny_world.meta
    model = DiffDrive(meta["wheel_base"], **meta["noise"]["odometry"]["eq19"])
    r = tiny_world.robot("query0")
    o, gt = r.odometry, r.ground_truth
    dt = torch.as_tensor(np.diff(o.t))
    u = travels_from_velocity(torch.as_tensor(o.v[:-1]), torch.as_tensor(o.omega[:-1]), dt,
                              meta["wheel_base"])
    x0 = torch.tensor([[gt.x[0], gt.y[0], gt.theta[0]]], dtype=torch.float64)
    theirs = model.pose_trajectory(x0, u[None])[0].numpy()
    ours = integrate_odometry(np.array([gt.x[0], gt.y[0], gt.theta[0]]), o)
    np.testing.assert_allclose(theirs[:, :2], ours[:, :2], atol=1e-9)
    np.testing.assert_allclose(np.angle(np.exp(1j * (theirs[:, 2] - ours[:, 2]))), 0, atol=1e-9)


def test_generated_odometry_dead_reckons_within_noise(tiny_world):
    meta = tiny_world.meta["noise"]["odometry"]
    for r in tiny_world.robots:
        if r.odometry is None:
            continue
        gt = r.ground_truth
        est = integrate_odometry(np.array([gt.x[0], gt.y[0], gt.theta[0]]), r.odometry)
        dt = np.diff(gt.t)
        s = np.abs(r.odometry.v[:-1] * dt)
        # Position error after dead reckoning: bounded by 5 sigma of travel noise plus the lever
        # arm of 5 sigma of heading noise over the distance travelled.
        sig_s = math.sqrt(meta["k_s"] * s.sum())
        sig_th = math.sqrt(meta["k_s_theta"] * s.sum()
                           + meta["k_theta_theta"] * np.abs(r.odometry.omega[:-1] * dt).sum())
        err = np.linalg.norm(est[:, :2] - gt.xy, axis=1)
        assert err.max() < 5 * sig_s + 5 * sig_th * s.sum()
        assert err.max() > 0  # the noise is there


# ---------------------------------------------------------------- trajectories


def test_trajectories_never_cross_walls(small_cfg):
    world = World.build(small_cfg)
    route = np.asarray(small_cfg.route)
    runs = [follow_route(route, small_cfg.robot)]
    for q in small_cfg.queries:
        runs.append(follow_route(offset_route(route, q.lateral_offset), small_cfg.robot,
                                 speed_scale=q.speed_scale))
    for run in runs:
        xy = run.pose[:, :2]
        assert not world.floorplan.crossings(xy[:-1], xy[1:]).any()
        assert world.floorplan.distance(xy).min() >= small_cfg.robot.radius
        assert world.floorplan.inside(xy).all()
        # It drives the route: ends at the last waypoint, stays near the polyline.
        assert np.linalg.norm(xy[-1] - route[-1]) < 0.3
        assert len(run.frames) > 50


def test_route_checks_raise_clear_errors():
    plan = build_floorplan(FloorplanConfig(size=(8, 5), walls=(WallConfig((4, 0), (4, 5), ((2.5, 1.2),)),)))
    with pytest.raises(ValueError, match=r"leg from waypoint 0 \[1.0, 1.0\] to \[6.0, 1.0\] crosses a wall"):
        check_route(plan, np.array([[1.0, 1.0], [6.0, 1.0]]), 0.18, "db route")
    with pytest.raises(ValueError, match=r"passes 0.100 m from a wall"):
        check_route(plan, np.array([[1.0, 0.1], [3.0, 0.1]]), 0.18, "db route")
    pose = np.array([[3.0, 1.0, 0.0], [5.0, 1.0, 0.0]])
    with pytest.raises(ValueError, match=r"q: trajectory crosses a wall between t=0.00 s and t=1.00 s"):
        check_clearance(plan, pose, np.array([0.0, 1.0]), 0.18, "q")


def test_offset_route_is_parallel():
    route = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 3.0]])
    off = offset_route(route, 0.3)  # to the left of travel
    np.testing.assert_allclose(off, [[0.0, 0.3], [3.7, 0.3], [3.7, 3.0]], atol=1e-12)
    with pytest.raises(ValueError, match="reverses direction"):
        offset_route(np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 0.0]]), 0.2)


# ---------------------------------------------------------------- posters, sightings, WSN


def test_posters_lie_on_walls_facing_free_space(small_cfg):
    world = World.build(small_cfg)
    lm = world.posters.landmarks
    assert len(lm) == small_cfg.posters.count
    assert np.all(world.floorplan.distance(lm.xy) < 1e-9)
    normal = np.stack([np.cos(lm.theta), np.sin(lm.theta)], axis=1)
    assert world.floorplan.inside(lm.xy + 0.3 * normal).all()
    assert (world.floorplan.distance(lm.xy + 0.3 * normal) > 0.29).all()


def test_sightings_only_when_visible_and_noise_free_geometry(small_cfg):
    world = World.build(small_cfg)
    run = follow_route(np.asarray(small_cfg.route), small_cfg.robot)
    cfg = SightingConfig(range_std=0.0, bearing_std=0.0, rel_theta_std=0.0)
    hfov = small_cfg.camera.hfov_deg
    sg = simulate_sightings(world.posters, run.t, run.pose, world.floorplan, hfov, cfg,
                            np.random.default_rng(0))
    assert len(sg) > 100
    assert np.all(np.diff(sg.t) >= 0)
    lm = world.posters.landmarks
    # Plain per-sighting reference.
    for k in range(0, len(sg), 7):
        i = np.searchsorted(run.t, sg.t[k])
        x, y, th = run.pose[i]
        mx, my = lm.xy[sg.landmark[k]]
        r = math.hypot(mx - x, my - y)
        b = math.atan2(my - y, mx - x) - th
        assert sg.range[k] == pytest.approx(r, abs=1e-9)
        assert math.cos(sg.bearing[k] - b) == pytest.approx(1.0, abs=1e-12)
        assert abs(sg.bearing[k]) <= math.radians(hfov) / 2
        assert cfg.min_range <= r <= cfg.max_range
        assert math.cos(sg.rel_theta[k] - (lm.theta[sg.landmark[k]] - th)) == pytest.approx(1.0, abs=1e-12)
        # Eq. 20: the landmark in the robot frame is R(theta)^T (m - p) = range (cos b, sin b).
        c, s = math.cos(th), math.sin(th)
        local = (c * (mx - x) + s * (my - y), -s * (mx - x) + c * (my - y))
        np.testing.assert_allclose(local, [r * math.cos(sg.bearing[k]), r * math.sin(sg.bearing[k])],
                                   atol=1e-9)
    # Never through a wall: every sighting has a clear line of sight.
    i = np.searchsorted(run.t, sg.t)
    normal = np.stack([np.cos(lm.theta), np.sin(lm.theta)], axis=1)
    assert world.floorplan.line_of_sight(run.pose[i, :2],
                                         lm.xy[sg.landmark] + 0.02 * normal[sg.landmark]).all()
    # Looking straight at a poster from 1 m in front sights it; from 1 m behind its wall, never.
    for side, expected in ((1.0, True), (-1.0, False)):
        for i in range(len(lm)):
            pos = lm.xy[i] + side * normal[i]
            heading = math.atan2(lm.xy[i, 1] - pos[1], lm.xy[i, 0] - pos[0])
            one = simulate_sightings(world.posters, np.zeros(1), np.array([[pos[0], pos[1], heading]]),
                                     world.floorplan, hfov, cfg, np.random.default_rng(0))
            assert (i in one.landmark) == expected


def test_anchor_grid_is_centred():
    plan = build_floorplan(FloorplanConfig(size=(20, 15)))
    a = place_anchors(plan, WSNConfig(spacing=5.0, margin=1.0))
    assert len(a) == 12 and a.ids.tolist() == list(range(1, 13))
    np.testing.assert_allclose(sorted(set(a.xy[:, 0])), [2.5, 7.5, 12.5, 17.5])
    np.testing.assert_allclose(sorted(set(a.xy[:, 1])), [2.5, 7.5, 12.5])


def test_anchors_on_walls(small_cfg):
    world = World.build(small_cfg)
    a = place_anchors(world.floorplan, WSNConfig(layout="walls", spacing=4.0), world.atlas.visible)
    assert len(a) > 20
    np.testing.assert_allclose(world.floorplan.distance(a.xy), 0.05, atol=1e-9)  # 5 cm in front of a wall
    assert world.floorplan.inside(a.xy, margin=0.04).all()
    with pytest.raises(ValueError, match="needs visible_faces"):
        place_anchors(world.floorplan, WSNConfig(layout="walls"))
    with pytest.raises(ValueError, match="wsn.layout"):
        WSNConfig(layout="ring")


def test_beacons_follow_path_loss_with_wall_attenuation():
    plan = build_floorplan(FloorplanConfig(size=(8, 5), walls=(WallConfig((4, 0), (4, 5)),)))
    anchors = place_anchors(plan, WSNConfig(spacing=3.0))
    t = np.arange(0, 20, 0.05)
    x = 0.5 + 7.0 * t / t[-1]
    track = PoseTrack(t, x, np.full_like(t, 2.0), np.zeros_like(t))
    pl = PathLoss(shadowing_db=0.0, packet_loss=0.0)
    cfg = WSNConfig(spacing=3.0, wall_loss_db=6.0, path_loss=pl)
    (b,) = simulate_beacon_logs(anchors, [track], plan, cfg, generator=torch.Generator().manual_seed(0))
    slots = np.arange(0, t[-1] + 1e-9, 1 / cfg.beacon_rate_hz)
    pos, _ = track.interp(slots)
    d = np.linalg.norm(pos[:, None, :2] - anchors.xy[None], axis=-1)
    walls = ((pos[:, None, 0] - 4.0) * (anchors.xy[None, :, 0] - 4.0) < 0).astype(float)
    mean = pl.p0_dbm - 10 * pl.exponent * np.log10(np.maximum(d, pl.d0) / pl.d0) - 6.0 * walls
    expect = mean >= pl.sensitivity_dbm
    got = np.zeros_like(expect)
    got[np.searchsorted(slots, b.t), b.anchor] = True
    assert np.array_equal(got, expect)
    np.testing.assert_allclose(b.rssi, mean[np.searchsorted(slots, b.t), b.anchor], atol=1e-9)
    assert walls.any() and (expect & (walls > 0)).any()


# ---------------------------------------------------------------- configs, generation, CLI


def test_config_errors_name_the_key(tmp_path):
    bad = copy.deepcopy(TINY)
    bad["robot"]["sped"] = 1.0
    with pytest.raises(ValueError, match=r"robot\.sped: unknown key"):
        world_config_from_dict(bad)
    bad = copy.deepcopy(TINY)
    bad["camera"]["width"] = "wide"
    with pytest.raises(ValueError, match=r"camera\.width: expected an integer, got 'wide'"):
        world_config_from_dict(bad)
    p = tmp_path / "typo.yaml"
    p.write_text(yaml.safe_dump(bad))
    with pytest.raises(ValueError, match=r"typo\.yaml: camera\.width: expected an integer"):
        load_world_config(p)
    p = tmp_path / "w.yaml"
    p.write_text("name: x\nrobot: {speed: [1\n")
    with pytest.raises(ValueError, match=r"w\.yaml: line \d+, column \d+ invalid YAML"):
        load_world_config(p)
    with pytest.raises(FileNotFoundError, match="config file not found: .*missing.yaml"):
        load_world_config(tmp_path / "missing.yaml")


def test_config_round_trips_through_dict(small_cfg):
    assert world_config_from_dict(small_cfg.to_dict()) == small_cfg
    assert world_config_from_dict(yaml.safe_load(yaml.safe_dump(small_cfg.to_dict()))) == small_cfg


def test_tiny_world_contents(tiny_world):
    names = [r.name for r in tiny_world.robots]
    assert names == ["db", "query0", "train"]
    db, q, tr = tiny_world.robots
    assert set(db.frames.traversal) == {"db"} and set(q.frames.traversal) == {"query"}
    assert set(tr.frames.traversal) == {"train"} and len(tr.frames) == 6
    assert tr.odometry is None and db.odometry is not None and q.beacons is not None
    assert len(tiny_world.landmarks) == 3 and len(tiny_world.anchors) > 0
    cam = tiny_world.meta["camera"]
    assert (cam["width"], cam["height"]) == (160, 120) and cam["fx"] > 0 and cam["camera_height"] == 1.2
    assert tiny_world.meta["wheel_base"] == 0.26 and tiny_world.meta["seed"] == 7
    assert tiny_world.meta["generator"]["config"] == world_config_from_dict(TINY).to_dict()
    # Frames carry the ground-truth pose at their time.
    pose, ok = db.ground_truth.interp(db.frames.t)
    assert ok.all()
    np.testing.assert_allclose(pose[:, :2], np.stack([db.frames.x, db.frames.y], 1), atol=1e-12)
    # The query runs beside the database route (lateral offset 0.2 m).
    d = np.linalg.norm(q.frames.pose[:, None, :2] - db.ground_truth.xy[None], axis=-1).min(axis=1)
    assert np.median(d) == pytest.approx(0.2, abs=0.05)


def _tree_bytes(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_generation_is_deterministic(tiny_world, tmp_path):
    again = generate_world(world_config_from_dict(TINY), tmp_path / "again", progress=False)
    a, b = _tree_bytes(tiny_world.root), _tree_bytes(again.root)
    assert a.keys() == b.keys() and len(a) > 20
    assert a == b
    other = generate_world(world_config_from_dict(TINY), tmp_path / "other", seed=8, progress=False)
    c = _tree_bytes(other.root)
    assert c["odometry.csv"] != a["odometry.csv"]
    assert c["images/db/00000.png"] != a["images/db/00000.png"]


def test_generate_refuses_foreign_folder_and_ensure_reuses(tmp_path):
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="holds no dataset"):
        generate_world(world_config_from_dict(TINY), foreign, progress=False)
    assert (foreign / "notes.txt").read_text() == "keep me"
    out = tmp_path / "w"
    cfg = world_config_from_dict({**TINY, "queries": [], "train": {"count": 2}})
    generate_world(cfg, out, progress=False)
    stamp = (out / "frames.csv").stat().st_mtime_ns
    ensure_world(cfg, out, progress=False)
    assert (out / "frames.csv").stat().st_mtime_ns == stamp  # up to date: not regenerated
    ds = ensure_world(cfg, out, seed=9, progress=False)
    assert ds.meta["seed"] == 9
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary folders left


def test_make_world_cli(tmp_path, capsys):
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump({**TINY, "queries": [], "train": {"count": 2}}))
    rc = cli_main(["make-world", "--config", str(cfg), "--out", str(tmp_path / "out"), "--seed", "3",
                   "--no-progress"])
    assert rc == 0
    ds = load_dataset(tmp_path / "out")
    assert ds.meta["seed"] == 3
    assert "tiny:" in capsys.readouterr().out
