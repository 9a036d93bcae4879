"""Cooperative sightings (issue 13): the loader keeps MRCLAM's robot sightings (real file and
garbled rows), the relative range-bearing model against autograd, the joint filter's robot-sighting
and known-map updates against dense hand-built EKF updates at 1e-9, and on real Dataset6 data the
common clock, the known-map joint filter against the per-robot filter, and the variants' JSON."""

from __future__ import annotations

import dataclasses
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.autograd.functional import jacobian

from ssavlad_torch.datasets import DatasetFormatError
from ssavlad_torch.datasets.mrclam import load_mrclam
from ssavlad_torch.datasets.types import Odometry, PoseTrack, RobotSightings, Sightings
from ssavlad_torch.ekf.slam_joint import JointSLAM
from ssavlad_torch.evaluation.mrclam import (
    COOP_VARIANTS,
    OPT_IN_VARIANTS,
    VARIANTS,
    MrclamConfig,
    evaluate_mrclam,
    prepare_mrclam,
    run_variant,
)
from ssavlad_torch.evaluation.mrclam_coop import common_clock, coop_stream, robot_sighting_stream
from ssavlad_torch.evaluation.mrclam_tune import subset_dataset
from ssavlad_torch.fusion import Reacquire
from ssavlad_torch.fusion.joint_slam import run_joint_slam
from ssavlad_torch.observation import RangeBearing, RelativeRangeBearing

f64 = torch.float64
TIGHT = {"atol": 1e-9, "rtol": 0.0}


@pytest.fixture(autouse=True)
def one_thread():
    """The joint filter is a sequence of small updates: one torch thread, as ``ssavlad``'s thread
    policy gives on 2 cores (many threads spin at every op on a shared machine: 10x slower)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def dataset6(mrclam_dir: Path):
    return load_mrclam(mrclam_dir)


def _raw_rows(path: Path) -> np.ndarray:
    lines = path.read_text().splitlines()
    return np.array([[float(v) for v in ln.split()] for ln in lines if ln.strip() and not ln.startswith("#")])


def test_loader_keeps_robot_sightings_of_the_real_files(dataset6) -> None:
    """Every row whose barcode is a robot's (subjects 1-5) is in robot_sightings, as in the file,
    and still counted as dropped from the landmark sightings; nothing else changed."""
    bc = {int(b): int(s) for s, b in _raw_rows(Path(dataset6.root) / "Barcodes.dat")}
    assert dataset6.meta["robot_subjects"] == {k: f"Robot{k}" for k in range(1, 6)}
    total = 0
    for i, r in enumerate(dataset6.robots, start=1):
        raw = _raw_rows(Path(dataset6.root) / f"Robot{i}_Measurement.dat")
        subj = np.array([bc.get(int(c), -1) for c in raw[:, 1]])
        rows = raw[(subj >= 1) & (subj <= 5)]
        rs = r.robot_sightings
        assert len(rs) == len(rows) > 300
        np.testing.assert_array_equal(rs.t, rows[:, 0])
        np.testing.assert_array_equal(rs.range, rows[:, 2])
        np.testing.assert_array_equal(rs.bearing, rows[:, 3])
        np.testing.assert_array_equal(rs.subject, subj[(subj >= 1) & (subj <= 5)])
        assert i not in set(rs.subject.tolist())
        total += len(rs)
    assert total == dataset6.stats["dropped_robot_sightings"] == 3988
    assert dataset6.stats["dropped_self_sightings"] == 0


def test_loader_garbled_robot_sighting_rows(mrclam_dir: Path, tmp_path: Path) -> None:
    """A robot sighting itself is dropped and counted; a malformed robot-sighting row names the file
    and line; a sighting of a robot without files is kept (the evaluation counts it)."""
    d = tmp_path / "small"
    d.mkdir()
    for name in ("Barcodes.dat", "Landmark_Groundtruth.dat"):
        shutil.copy(mrclam_dir / name, d / name)
    for kind in ("Odometry", "Measurement", "Groundtruth"):
        lines = (mrclam_dir / f"Robot2_{kind}.dat").read_bytes().split(b"\n")[:300]
        (d / f"Robot2_{kind}.dat").write_bytes(b"\n".join(lines) + b"\n")
    p = d / "Robot2_Measurement.dat"
    lines = p.read_bytes().split(b"\r\n")
    before = load_mrclam(d)
    was_robot = before.meta["barcodes"].get(int(lines[10].split()[1]), 0) <= 5  # the row replaced
    lines[10] = b"1248444190.1 \t 14 \t 2.5 \t 0.1"  # barcode 14 is subject 2: Robot2 itself
    p.write_bytes(b"\r\n".join(lines))
    ds = load_mrclam(d)
    assert ds.stats["dropped_self_sightings"] == 1
    assert len(ds.robots[0].robot_sightings) == len(before.robots[0].robot_sightings) - was_robot
    assert ds.stats["dropped_robot_sightings"] == before.stats["dropped_robot_sightings"] + (not was_robot)
    lines[10] = b"1248444190.1 \t 41 \t 2.5x \t 0.1"  # subject 3 (Robot3, no files here), garbled
    p.write_bytes(b"\r\n".join(lines))
    with pytest.raises(DatasetFormatError, match=r"Robot2_Measurement\.dat: line 11, column 3: not a number"):
        load_mrclam(d)
    lines[10] = b"1248444190.1 \t 41 \t 2.5 \t 0.1"
    p.write_bytes(b"\r\n".join(lines))
    rs = load_mrclam(d).robots[0].robot_sightings
    assert 3 in rs.subject.tolist() and 2.5 in rs.range.tolist()


def test_relative_range_bearing_jacobian_against_autograd() -> None:
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(6, 6, generator=gen, dtype=f64) * 3
    model = RelativeRangeBearing()
    H = model.jacobian(x)
    for b in range(6):
        J = jacobian(lambda v: model.h(v[None])[0], x[b])
        torch.testing.assert_close(H[b], J, **TIGHT)
    # The same as a known-map range-bearing sighting of robot j's position.
    np.testing.assert_allclose(model.h(x), RangeBearing(x[:, 3:5]).h(x[:, :3], torch.arange(6)), atol=1e-12)
    assert bool((H[:, :, 5] == 0).all())
    with pytest.raises(ValueError, match=r"x: expected \(B, 6\)"):
        model.h(x[:, :5])


def _filled(G: int, R: int, L: int, seed: int) -> JointSLAM:
    gen = torch.Generator().manual_seed(seed)
    s = JointSLAM(torch.zeros(G, R, 3, dtype=f64), 0.01 * torch.eye(3, dtype=f64), L)
    s.x = torch.randn(G, s.n, generator=gen, dtype=f64) * 2
    s.x[:, 2:3 * R:3] = torch.rand(G, R, generator=gen, dtype=f64) * 6 - 3
    A = torch.randn(G, s.n, s.n, generator=gen, dtype=f64) * 0.05
    s.P = A @ A.transpose(1, 2) + 1e-3 * torch.eye(s.n, dtype=f64)
    s.initialized[:] = True
    return s


def _dense_update(x0, P0, h, z, Rz):
    """The textbook EKF update with H from autograd (Joseph form), the bearing residual wrapped."""
    H = jacobian(h, x0)
    y = z - h(x0)
    y[1] = (y[1] + math.pi) % (2 * math.pi) - math.pi
    S = H @ P0 @ H.T + Rz
    K = P0 @ H.T @ torch.linalg.inv(S)
    IKH = torch.eye(len(x0), dtype=f64) - K @ H
    return x0 + K @ y, IKH @ P0 @ IKH.T + K @ Rz @ K.T, y @ torch.linalg.inv(S) @ y


def test_robot_sighting_update_equals_a_dense_ekf_update() -> None:
    """Batched over groups, robot targets (index L + j) mixed with a landmark target: each group's
    update equals the dense EKF update with h = RelativeRangeBearing on (pose_i, pose_j), at 1e-9."""
    G, R, L = 4, 3, 2
    s = _filled(G, R, L, seed=1)
    robot = torch.tensor([0, 2, 1, 1])
    target = torch.tensor([L + 1, L + 0, 1, L + 2])
    z = torch.tensor([[2.0, 0.3], [1.5, -2.9], [1.0, 0.2], [3.0, 3.1]], dtype=f64)
    Rz = torch.diag(torch.tensor([0.3, 0.1], dtype=f64)).expand(G, 2, 2)
    x0, P0 = s.x.clone(), s.P.clone()
    d = s.sight(robot, target, z, Rz, torch.ones(G, dtype=torch.bool))
    model = RelativeRangeBearing()
    for g in range(G):
        i, t = int(robot[g]), int(target[g])
        tc = list(range(3 * (t - L), 3 * (t - L) + 3)) if t >= L else [3 * R + 2 * t, 3 * R + 2 * t + 1, 0]

        def h(v: torch.Tensor, i: int = i, tc: list = tc, lm: bool = t < L) -> torch.Tensor:
            pair = torch.cat([v[3 * i:3 * i + 3], v[tc]])
            if lm:  # a landmark has no heading: the stand-in column is unused by h
                pair = torch.cat([pair[:5], pair[5:].detach() * 0])
            return model.h(pair[None])[0]

        x, P, nis = _dense_update(x0[g], P0[g], h, z[g], Rz[g])
        x[2:3 * R:3] = (x[2:3 * R:3] + math.pi) % (2 * math.pi) - math.pi
        torch.testing.assert_close(s.x[g], x, **TIGHT)
        torch.testing.assert_close(s.P[g], P, **TIGHT)
        torch.testing.assert_close(d["nis"][g], nis, **TIGHT)
    assert d["accepted"].all() and not d["initialized"].any()
    # A robot cannot sight itself (ignored); a gate the NIS exceeds rejects.
    x1, P1 = s.x.clone(), s.P.clone()
    d = s.sight(torch.tensor([1, 0, 0, 0]), torch.tensor([L + 1, L + 1, L + 1, L + 1]),
                torch.tensor([[2.0, 0.1], [60.0, 3.0], [60.0, 3.0], [60.0, 3.0]], dtype=f64), Rz,
                torch.ones(G, dtype=torch.bool), gate=0.99999)
    assert d["active"].tolist() == [False, True, True, True] and not d["accepted"].any()
    torch.testing.assert_close(s.x, x1, **TIGHT)
    torch.testing.assert_close(s.P, P1, **TIGHT)


def test_known_map_joint_filter_updates_the_poses_only() -> None:
    """With known landmarks the landmark rows of P are and stay exactly zero, and a sighting is the
    known-map EKF update of the pose-only state (H on the pose from RangeBearing(table))."""
    G, R, L = 2, 3, 4
    gen = torch.Generator().manual_seed(2)
    lm = torch.randn(L, 2, generator=gen, dtype=f64) * 3
    x0 = torch.randn(G, R, 3, generator=gen, dtype=f64)
    s = JointSLAM(x0, torch.diag(torch.tensor([0.04, 0.04, 0.01], dtype=f64)), L, known_landmarks=lm)
    A = torch.randn(G, 3 * R, 3 * R, generator=gen, dtype=f64) * 0.1
    s.P[:, :3 * R, :3 * R] = A @ A.transpose(1, 2) + 1e-3 * torch.eye(3 * R, dtype=f64)
    xp, Pp = s.x[:, :3 * R].clone(), s.P[:, :3 * R, :3 * R].clone()
    robot, target = torch.tensor([1, 2]), torch.tensor([3, 0])
    z = torch.tensor([[2.0, 0.3], [1.0, -0.2]], dtype=f64)
    Rz = torch.diag(torch.tensor([0.09, 0.01], dtype=f64)).expand(G, 2, 2)
    d = s.sight(robot, target, z, Rz, torch.ones(G, dtype=torch.bool))
    assert d["active"].all() and not d["initialized"].any()
    assert bool((s.P[:, 3 * R:, :] == 0).all()) and bool((s.P[:, :, 3 * R:] == 0).all())
    torch.testing.assert_close(s.landmarks()[0], lm.expand(G, L, 2), **TIGHT)
    known = RangeBearing(lm)
    for g in range(G):
        i = int(robot[g])

        def h(v: torch.Tensor, i: int = i, g: int = g) -> torch.Tensor:
            return known.h(v[None, 3 * i:3 * i + 3], target[g:g + 1])[0]

        x, P, _ = _dense_update(xp[g], Pp[g], h, z[g], Rz[g])
        torch.testing.assert_close(s.x[g, :3 * R], x, **TIGHT)
        torch.testing.assert_close(s.P[g, :3 * R, :3 * R], P, **TIGHT)
    with pytest.raises(ValueError, match="known_landmarks"):
        JointSLAM(x0, 0.01 * torch.eye(3, dtype=f64), L, known_landmarks=lm[:2])


def _first_seconds(ds, seconds: float):
    t0 = min(r.odometry.t[0] for r in ds.robots)
    robots = []
    for r in ds.robots:
        od, gt, s, rs = r.odometry, r.ground_truth, r.sightings, r.robot_sightings
        a, b, c, e = (x.t < t0 + seconds for x in (od, gt, s, rs))
        robots.append(dataclasses.replace(
            r, odometry=Odometry(od.t[a], od.v[a], od.omega[a]),
            ground_truth=PoseTrack(gt.t[b], gt.x[b], gt.y[b], gt.theta[b]),
            sightings=Sightings(s.t[c], s.landmark[c], s.range[c], s.bearing[c]),
            robot_sightings=RobotSightings(rs.t[e], rs.subject[e], rs.range[e], rs.bearing[e])))
    return dataclasses.replace(ds, robots=robots)


@pytest.fixture(scope="module")
def slice6(dataset6):
    return _first_seconds(dataset6, 15.0)


def test_common_clock_and_known_map_joint_filter_equals_the_per_robot_filter(slice6) -> None:
    """On the common clock, step k is one time for every robot; the known-map joint filter with the
    landmark sightings alone is ekf_range_bearing (run_filter, per robot) on that grid, at 1e-9."""
    setup = prepare_mrclam(slice6, MrclamConfig())
    cs = common_clock(setup)
    t = torch.where(cs.grid.valid, cs.grid.t, torch.nan)
    both = cs.grid.valid.all(0)
    assert bool((t[:, both] == t[:1, both]).all())
    start = [max(r.odometry.t[0], r.ground_truth.t[0]) for r in slice6.robots]
    first = cs.truth_valid.float().argmax(1)
    for b in range(len(start)):  # each robot begins at its own start, rounded up to the grid
        assert 0 <= float(cs.grid.t[b, first[b]]) - start[b] < cs.grid.dt + 1e-9
        assert bool((cs.grid.u[b, :first[b] + 1] == 0).all())
        torch.testing.assert_close(cs.x0[b], cs.truth[b, first[b]])
    xy, _, _, res, _ = run_variant(cs, "ekf_range_bearing")
    lm = coop_stream(cs)[0]
    only = dataclasses.replace(lm, valid=lm.valid & (lm.landmark < len(slice6.landmarks)))
    only = dataclasses.replace(only, t=torch.where(only.valid, only.t, torch.nan))
    rc = cs.cfg.reacquire
    joint = run_joint_slam(cs.grid, cs.motion, cs.x0, cs.P0, only, num_landmarks=len(slice6.landmarks),
                           reacquire=Reacquire(after=rc.after, var_xy=rc.var_xy, var_theta=rc.var_theta),
                           known_landmarks=torch.as_tensor(slice6.landmarks.xy))
    torch.testing.assert_close(joint.x[..., :2], xy, **TIGHT)
    assert joint.counts["landmarks"]["accepted"].tolist() == res.counts["landmarks"]["accepted"].tolist()
    assert "robots" not in joint.counts


def test_robot_sighting_stream_noise_targets_and_counts(dataset6) -> None:
    """Landmark noise for robot sightings; targets L + j; sightings of robots not in the setup
    (--robots) counted, not used."""
    ds = subset_dataset(_first_seconds(dataset6, 15.0), ["Robot3", "Robot5"])
    cs = common_clock(prepare_mrclam(ds, MrclamConfig()))
    st, dropped = robot_sighting_stream(cs)
    c, L = MrclamConfig().range_bearing, len(ds.landmarks)
    for b, r in enumerate(ds.robots):
        n = int(st.valid[b].sum())
        other = 5 if r.name == "Robot3" else 3
        assert n + int(dropped["unknown_robot"][b]) + int(dropped["not_running"][b]) == len(r.robot_sightings)
        assert int(dropped["unknown_robot"][b]) == int((r.robot_sightings.subject != other).sum())
        assert set(st.landmark[b, :n].tolist()) <= {L + (1 - b)}
        rng = st.z[b, :n, 0]
        torch.testing.assert_close(st.R[b, :n, 0, 0], (c.sigma_range + c.sigma_range_per_m * rng) ** 2)
        torch.testing.assert_close(st.R[b, :n, 1, 1], torch.full((n,), c.sigma_bearing ** 2, dtype=f64))
    assert st.gate == c.gate


def test_coop_variants_json_and_not_in_the_defaults(slice6) -> None:
    # A default where it lowers the held-out error (docs/results.md), opt-in where it does not.
    assert "ekf_range_bearing_coop" in VARIANTS and "ekf_slam_shared_coop" in OPT_IN_VARIANTS
    assert "ekf_slam_shared_coop" not in VARIANTS
    out = evaluate_mrclam(slice6, MrclamConfig(), variants=COOP_VARIANTS)
    for v in COOP_VARIANTS:
        e = out["variants"][v]
        assert {"rmse", "mean", "median", "std", "max", "n"} <= set(e["overall"])
        assert e["overall"]["rmse"] < 0.5 and e["overall"]["n"] > 1000
        assert sum(e["filter"]["robots"]["accepted"]) > 20
        keys = {"accepted", "rejected", "dropped", "unknown_robot", "not_running"}
        assert set(e["filter"]["robots"]) == keys
    assert "landmarks" in out["variants"]["ekf_slam_shared_coop"]
    assert "landmarks" not in out["variants"]["ekf_range_bearing_coop"]


@pytest.mark.slow
def test_real_data_robot_sightings_lower_the_held_out_error(dataset6) -> None:
    """The second half of Dataset6 in time (minutes; docs/results.md, "Cooperative sightings"):
    with the robot sightings the known-map RMSE is at most 0.85x the filter's without them on the
    same clock (measured 0.130 against 0.159 m with stage 6's odometry calibration, 0.136 against
    0.173 m with the commands as given), and below the issue's held-out bar of 0.16 m."""
    setup = prepare_mrclam(subset_dataset(dataset6, None, (0.5, 1.0)), MrclamConfig())
    rmse = {}
    for name, s, v in (("coop", setup, "ekf_range_bearing_coop"),
                       ("control", common_clock(setup), "ekf_range_bearing")):
        xy, truth, valid, _, _ = run_variant(s, v)
        ok = valid & ~torch.isnan(truth[..., 0])
        rmse[name] = float(((xy - truth)[ok] ** 2).sum(-1).mean().sqrt())
    assert rmse["coop"] <= 0.85 * rmse["control"] and rmse["coop"] <= 0.16, rmse
