"""Fusion runner: grid integration, event binning, batched runs, perturbations, re-acquisition, SLAM."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ssavlad_torch.datasets.types import Odometry
from ssavlad_torch.ekf import BatchedEKF
from ssavlad_torch.fusion import (
    GaussMarkov,
    Perturbation,
    Reacquire,
    Stream,
    bin_times,
    dead_reckoning,
    make_grid,
    odometry_offsets,
    run_filter,
)
from ssavlad_torch.motion import DiffDrive
from ssavlad_torch.observation import PositionFix, RangeBearing

WB = 0.26


def _circle_odometry(t0: float, duration: float, v: float, w: float, hz: float = 100.0) -> Odometry:
    t = t0 + np.arange(0.0, duration + 1e-9, 1.0 / hz)
    return Odometry(t=t, v=np.full(len(t), v), omega=np.full(len(t), w))


def _circle_truth(t: np.ndarray, v: float, w: float, x0=(0.0, 0.0, 0.0)) -> np.ndarray:
    th = x0[2] + w * t
    return np.stack([x0[0] + v / w * (np.sin(th) - math.sin(x0[2])),
                     x0[1] - v / w * (np.cos(th) - math.cos(x0[2])), th], 1)


def _range_bearing(xy: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Exact (range, bearing) of points ``xy`` (E, 2) from poses (E, 3)."""
    d = xy - pose[:, :2]
    return np.stack([np.hypot(d[:, 0], d[:, 1]),
                     np.angle(np.exp(1j * (np.arctan2(d[:, 1], d[:, 0]) - pose[:, 2])))], 1)


def test_grid_integrates_odometry_and_dead_reckoning_is_exact_on_a_circle() -> None:
    od = [_circle_odometry(10.0, 20.0, 0.3, 0.2), _circle_odometry(5.0, 12.0, 0.2, -0.4)]
    grid = make_grid(od, dt=0.05, wheel_base=WB)
    assert grid.t.shape == (2, 401) and int(grid.valid[1].sum()) == 241
    assert bool(torch.isnan(grid.t[1, 241:]).all())
    s = 0.5 * grid.u.sum(-1)
    dth = (grid.u[..., 1] - grid.u[..., 0]) / WB
    torch.testing.assert_close(s[0, 1:], torch.full((400,), 0.3 * 0.05, dtype=torch.float64))
    torch.testing.assert_close(dth[1, 1:241], torch.full((240,), -0.4 * 0.05, dtype=torch.float64))
    assert float(grid.u[1, 241:].abs().max()) == 0.0
    x = dead_reckoning(grid, DiffDrive(WB), torch.zeros(2, 3, dtype=torch.float64))
    want = _circle_truth(np.arange(401) * 0.05, 0.3, 0.2)
    np.testing.assert_allclose(x[0, :, :2].numpy(), want[:, :2], atol=1e-9)
    np.testing.assert_allclose(np.angle(np.exp(1j * (x[0, :, 2].numpy() - want[:, 2]))), 0.0, atol=1e-9)


def test_grid_caps_odometry_gaps() -> None:
    od = Odometry(t=np.array([0.0, 1.0, 10.0, 11.0]), v=np.array([0.1, 0.1, 0.1, 0.1]), omega=np.zeros(4))
    grid = make_grid([od], dt=0.5, wheel_base=WB, max_hold=1.0)
    assert grid.stats["capped_gaps"] == 1
    travelled = float(0.5 * grid.u[0].sum())
    assert abs(travelled - 0.1 * (1.0 + 1.0 + 1.0)) < 1e-12  # 1 s, the capped 1 s, the last 1 s


def test_bin_times_first_step_at_or_after_event() -> None:
    grid = make_grid([_circle_odometry(0.0, 1.0, 0.1, 0.1)], dt=0.25, wheel_base=WB)  # 0, .25, .5, .75, 1
    t = torch.tensor([[0.0, 0.1, 0.25, 0.26, 1.0, 1.01, -0.5]], dtype=torch.float64)
    k = bin_times(grid, t, torch.ones_like(t, dtype=torch.bool))
    assert k.tolist() == [[0, 1, 1, 2, 4, -1, -1]]


def _scenario(B: int = 3, seed: int = 0, duration: float = 30.0):
    gen = np.random.default_rng(seed)
    ods, truths, fix_t, fix_z = [], [], [], []
    for b in range(B):
        v, w = 0.2 + 0.05 * b, 0.15 - 0.1 * b
        od = _circle_odometry(100.0, duration + 0.05 * b * 20, v, w)
        # Odometry with a small turn-rate bias: dead reckoning drifts.
        od = Odometry(t=od.t, v=od.v * 1.03, omega=od.omega + 0.02)
        ods.append(od)
        tf = 100.0 + np.sort(gen.uniform(0.0, duration, size=25 + 5 * b))
        truth = _circle_truth(tf - 100.0, v, w)
        fix_t.append(tf)
        fix_z.append(truth[:, :2] + 0.1 * gen.standard_normal((len(tf), 2)))
        truths.append((v, w))
    grid = make_grid(ods, dt=0.05, wheel_base=WB)
    stream = Stream.from_lists("gps", fix_t, fix_z, 0.01 * np.eye(2), PositionFix(), gate=0.999)
    return grid, stream, truths


def _truth_on_grid(grid, truths) -> torch.Tensor:
    out = torch.full((grid.batch_size, grid.num_steps, 3), float("nan"), dtype=torch.float64)
    for b, (v, w) in enumerate(truths):
        n = int(grid.valid[b].sum())
        out[b, :n] = torch.from_numpy(_circle_truth((grid.t[b, :n] - 100.0).numpy(), v, w))
    return out


MOTION = DiffDrive(WB, k_x=1e-3, k_y=1e-3, k_s_theta=1e-2, k_theta_theta=1e-2)
P0 = torch.diag(torch.tensor([1e-4, 1e-4, 1e-4], dtype=torch.float64))


def test_fixes_beat_dead_reckoning_and_batched_equals_single() -> None:
    grid, stream, truths = _scenario()
    x0 = torch.zeros(3, 3, dtype=torch.float64)
    res = run_filter(grid, MOTION, x0, P0, [stream])
    truth = _truth_on_grid(grid, truths)
    err = (res.x[..., :2] - truth[..., :2]).norm(dim=-1)
    dr = (dead_reckoning(grid, MOTION, x0)[..., :2] - truth[..., :2]).norm(dim=-1)
    v = grid.valid
    assert float(err[v].mean()) < 0.5 * float(dr[v].mean())
    assert res.counts["gps"]["accepted"].tolist() == stream.valid.sum(1).tolist()
    assert res.P.shape == (3, grid.num_steps, 3, 3)
    for b in range(3):
        single = Stream(name="gps", t=stream.t[b:b + 1], z=stream.z[b:b + 1], R=stream.R,
                        valid=stream.valid[b:b + 1],
                        model=stream.model, gate=stream.gate)
        g1 = type(grid)(t=grid.t[b:b + 1], u=grid.u[b:b + 1], valid=grid.valid[b:b + 1], dt=grid.dt,
                        wheel_base=grid.wheel_base)
        r1 = run_filter(g1, MOTION, x0[b:b + 1], P0, [single])
        n = int(grid.valid[b].sum())
        torch.testing.assert_close(res.x[b, :n], r1.x[0, :n], rtol=0, atol=1e-12)


def test_slots_equal_sequential_updates() -> None:
    """Two fixes in the same step are applied one after the other, like two manual updates."""
    od = _circle_odometry(0.0, 1.0, 0.2, 0.1)
    grid = make_grid([od], dt=0.5, wheel_base=WB)
    z = np.array([[0.05, 0.0], [0.15, 0.02], [0.3, 0.05]])
    R = np.diag([0.01, 0.02])
    stream = Stream.from_lists("f", [np.array([0.3, 0.4, 0.9])], [z], R, PositionFix())
    res = run_filter(grid, MOTION, torch.zeros(1, 3), P0, [stream])
    ekf = BatchedEKF(torch.zeros(1, 3), P0)
    ekf.predict(MOTION, grid.u[:, 1])
    ekf.update(torch.as_tensor(z[0:1]), PositionFix(), torch.as_tensor(R))
    ekf.update(torch.as_tensor(z[1:2]), PositionFix(), torch.as_tensor(R))
    torch.testing.assert_close(res.x[0, 1], ekf.x[0])
    ekf.predict(MOTION, grid.u[:, 2])
    ekf.update(torch.as_tensor(z[2:3]), PositionFix(), torch.as_tensor(R))
    torch.testing.assert_close(res.x[0, 2], ekf.x[0])
    assert res.accepted["f"].shape == (1, 3, 2)


def test_perturbations_off_drop_outliers_and_seeds() -> None:
    grid, stream, truths = _scenario()
    x0 = torch.zeros(3, 3, dtype=torch.float64)
    off = run_filter(grid, MOTION, x0, P0, [stream], perturb={"gps": Perturbation(enabled=False)})
    torch.testing.assert_close(off.x, dead_reckoning(grid, MOTION, x0), rtol=0, atol=1e-12)
    assert off.counts["gps"]["off"].tolist() == stream.valid.sum(1).tolist()
    # Drops, seeded: the same seed drops the same events; copies of a trajectory drop different ones.
    rep_grid, rep_stream = grid.repeat(4), stream.repeat(4)
    p = {"gps": Perturbation(drop_rate=0.5)}
    a = run_filter(rep_grid, MOTION, x0.repeat_interleave(4, 0), P0, [rep_stream], perturb=p, seed=3)
    b = run_filter(rep_grid, MOTION, x0.repeat_interleave(4, 0), P0, [rep_stream], perturb=p, seed=3)
    assert torch.equal(a.x, b.x)
    dropped = a.counts["gps"]["dropped"]
    assert 0.3 < float(dropped.sum()) / float(rep_stream.valid.sum()) < 0.7
    assert len({tuple(a.accepted["gps"][i].flatten().tolist()) for i in range(4)}) > 1
    # Outliers of 20 m are rejected by the gate; the estimate stays good.
    q = run_filter(grid, MOTION, x0, P0, [stream],
                   perturb={"gps": Perturbation(outlier_rate=0.3, outlier_std=20.0)}, seed=1)
    c = q.counts["gps"]
    assert int(c["corrupted"].sum()) > 0
    assert int(c["rejected"].sum()) >= 0.8 * int(c["corrupted"].sum())
    truth = _truth_on_grid(grid, truths)
    err = (q.x[..., :2] - truth[..., :2]).norm(dim=-1)[grid.valid]
    assert float(err.mean()) < 0.3
    with pytest.raises(ValueError, match="perturb"):
        run_filter(grid, MOTION, x0, P0, [stream], perturb={"vision": Perturbation()})


def test_per_trajectory_perturbations_and_silence() -> None:
    """One batch, a different scenario per trajectory: each row behaves as if run alone."""
    grid, stream, _ = _scenario()
    B = grid.batch_size
    x0 = torch.zeros(B, 3, dtype=torch.float64)
    t_mid = float(torch.nanquantile(stream.t[stream.valid], 0.5))
    rows = [Perturbation(enabled=False), Perturbation(silent_after=t_mid), None][:B]
    mixed = run_filter(grid, MOTION, x0, P0, [stream], perturb={"gps": rows + [None] * (B - len(rows))})
    c = mixed.counts["gps"]
    assert c["off"][0] == stream.valid[0].sum() and c["off"][1:].sum() == 0
    late = (stream.t[1] >= t_mid) & stream.valid[1]
    assert c["silenced"][1] == late.sum() and c["silenced"][0] == 0
    torch.testing.assert_close(mixed.x[0], dead_reckoning(grid, MOTION, x0)[0], rtol=0, atol=1e-12)
    alone = run_filter(grid, MOTION, x0, P0, [stream], perturb={"gps": Perturbation(silent_after=t_mid)})
    torch.testing.assert_close(mixed.x[1], alone.x[1], rtol=0, atol=1e-12)
    plain = run_filter(grid, MOTION, x0, P0, [stream])
    if B > 2:
        torch.testing.assert_close(mixed.x[2], plain.x[2], rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="one per trajectory"):
        run_filter(grid, MOTION, x0, P0, [stream], perturb={"gps": [None] * (B + 1)})


def test_reacquire_after_heading_loss() -> None:
    """A filter started 1.2 rad off in heading with a tight covariance rejects every true fix; with
    re-acquisition it inflates its covariance and recovers."""
    grid, stream, truths = _scenario(B=2, duration=60.0)
    x0 = torch.zeros(2, 3, dtype=torch.float64)
    x0[:, 2] = 1.2
    truth = _truth_on_grid(grid, truths)
    lost = run_filter(grid, MOTION, x0, P0, [stream])
    found = run_filter(grid, MOTION, x0, P0, [stream],
                       reacquire=Reacquire(after=3, var_xy=1.0, var_theta=1.0))
    assert int(lost.counts["gps"]["rejected"].sum()) > 0.8 * int(stream.valid.sum())
    assert int(found.counts["gps"]["accepted"].sum()) > 0.5 * int(stream.valid.sum())
    assert bool((found.reacquisitions >= 1).all()) and int(lost.reacquisitions.sum()) == 0
    late = grid.t - grid.t[:, :1] > 50.0
    err_found = (found.x[..., :2] - truth[..., :2]).norm(dim=-1)[late & grid.valid]
    err_lost = (lost.x[..., :2] - truth[..., :2]).norm(dim=-1)[late & grid.valid]
    assert float(err_found.mean()) < 0.3 < float(err_lost.mean())


def test_slam_through_the_runner() -> None:
    gen = np.random.default_rng(5)
    landmarks = np.array([[2.0, 0.0], [0.0, 3.0], [-1.5, 1.0]])
    od = _circle_odometry(0.0, 40.0, 0.2, 0.2)
    grid = make_grid([od, od], dt=0.1, wheel_base=WB)
    ts, zs, ls = [], [], []
    for b in range(2):
        t = np.sort(gen.uniform(0, 40, 120))
        pose = _circle_truth(t, 0.2, 0.2)
        lm = gen.integers(0, 3, len(t))
        z = _range_bearing(landmarks[lm], pose)
        ts.append(t)
        zs.append(z + gen.standard_normal(z.shape) * [0.02, 0.005])
        ls.append(lm)
    stream = Stream.from_lists("lm", ts, zs, np.diag([0.02**2, 0.005**2]), RangeBearing(), landmark=ls,
                               gate=0.999)
    res = run_filter(grid, DiffDrive(WB, k_x=1e-4, k_y=1e-4, k_s_theta=1e-4, k_theta_theta=1e-4),
                     torch.zeros(2, 3), 1e-6 * torch.eye(3), [stream], num_landmarks=3)
    assert bool(res.landmark_initialized.all())
    err = (res.landmarks - torch.as_tensor(landmarks)).norm(dim=-1)
    assert float(err.max()) < 0.1
    assert int(res.counts["lm"]["missing"].sum()) == 6  # the first sightings initialise, not update
    with pytest.raises(ValueError, match="num_landmarks"):
        run_filter(grid, MOTION, torch.zeros(2, 3), P0, [stream])


def test_per_event_covariance_and_stream_errors() -> None:
    grid, stream, _ = _scenario(B=1)
    E = stream.t.shape[1]
    R = np.tile(np.eye(2), (E, 1, 1)) * np.linspace(0.01, 1.0, E)[:, None, None]
    s2 = Stream.from_lists("gps", [stream.t[0].numpy()], [stream.z[0].numpy()], [R], PositionFix())
    assert s2.per_event_R and s2.R.shape == (1, E, 2, 2)
    res = run_filter(grid, MOTION, torch.zeros(1, 3), P0, [s2])
    assert bool(torch.isfinite(res.x[0, grid.valid[0]]).all())
    with pytest.raises(ValueError, match="gps.z"):
        Stream.from_lists("gps", [np.zeros(3)], [np.zeros((3, 3))], np.eye(2), PositionFix())
    with pytest.raises(ValueError, match="unique"):
        run_filter(grid, MOTION, torch.zeros(1, 3), P0, [s2, s2])


def test_stream_from_sightings_both_models() -> None:
    from ssavlad_torch.datasets.types import Sightings
    from ssavlad_torch.observation import LandmarkPose

    s = Sightings(t=np.array([1.0, 2.0]), landmark=np.array([0, 1]), range=np.array([2.0, 1.0]),
                  bearing=np.array([0.0, math.pi / 2]), rel_theta=np.array([0.3, np.nan]))
    rb = Stream.from_sightings("lm", [s, None], RangeBearing(torch.zeros(2, 2)), np.eye(2))
    assert rb.z.shape == (2, 2, 2) and rb.valid.tolist() == [[True, True], [False, False]]
    torch.testing.assert_close(rb.z[0], torch.tensor([[2.0, 0.0], [1.0, math.pi / 2]], dtype=torch.float64))
    lp = Stream.from_sightings("lm", [s], LandmarkPose(torch.zeros(2, 3)), np.eye(3))
    torch.testing.assert_close(lp.z[0, :, :2], torch.tensor([[2.0, 0.0], [0.0, 1.0]], dtype=torch.float64))
    assert math.isnan(float(lp.z[0, 1, 2])) and lp.landmark[0].tolist() == [0, 1]


def test_seeded_perturbations_do_not_depend_on_the_batch() -> None:
    grid, stream, _ = _scenario()
    B = grid.batch_size
    x0 = torch.zeros(B, 3, dtype=torch.float64)
    p = Perturbation(outlier_rate=0.3, drop_rate=0.2, seed=11)
    alone = run_filter(grid.take([0]), MOTION, x0[:1], P0, [stream.take([0])], perturb={"gps": [p]}, seed=1)
    both = run_filter(grid.take([1, 0]), MOTION, x0[:2], P0, [stream.take([1, 0])],
                      perturb={"gps": [None, p]}, seed=5)
    torch.testing.assert_close(both.x[1], alone.x[0], rtol=0, atol=0)
    assert both.counts["gps"]["corrupted"][1] == alone.counts["gps"]["corrupted"][0] > 0


@pytest.mark.parametrize("bias", [None, GaussMarkov(0.3, 5.0)])
def test_composite_prediction_equals_step_by_step(monkeypatch, bias) -> None:
    """Steps without measurements are predicted together (DiffDrive.propagate); the result equals
    the step-by-step filter (record_cov=True predicts one step at a time), EKF-SLAM state included,
    with trajectories of different lengths; with a bias state, one Gauss-Markov decay over a window
    equals one per step."""
    gen = np.random.default_rng(11)
    landmarks = np.array([[2.0, 0.0], [0.0, 3.0]])
    ods = [_circle_odometry(0.0, 30.0, 0.2, 0.2), _circle_odometry(0.0, 22.0, 0.25, -0.1)]
    grid = make_grid(ods, dt=0.1, wheel_base=WB)
    ts, zs, ls, ft, fz = [], [], [], [], []
    for b, (v, w) in enumerate([(0.2, 0.2), (0.25, -0.1)]):
        t = np.sort(gen.uniform(0, 20, 25))
        pose = _circle_truth(t, v, w)
        lm = gen.integers(0, 2, len(t))
        z = _range_bearing(landmarks[lm], pose)
        ts.append(t)
        zs.append(z + gen.standard_normal(z.shape) * [0.05, 0.02])
        ls.append(lm)
        tf = np.arange(0.5, 20.0, 3.0)
        ft.append(tf)
        fz.append(_circle_truth(tf, v, w)[:, :2] + gen.standard_normal((len(tf), 2)) * 0.3)
    streams = [Stream.from_lists("fix", ft, fz, 0.09 * np.eye(2), PositionFix(), gate=0.999, bias=bias),
               Stream.from_lists("lm", ts, zs, np.diag([0.05**2, 0.02**2]), RangeBearing(), landmark=ls,
                                 gate=0.999)]
    motion = DiffDrive(WB, k_x=1e-3, k_y=1e-3, k_s_theta=1e-3, k_theta_theta=1e-3, input_var_per_m=1e-4)
    args = (grid, motion, torch.zeros(2, 3), 1e-4 * torch.eye(3), streams)
    fast = run_filter(*args, num_landmarks=2, record_cov=False)
    slow = run_filter(*args, num_landmarks=2, record_cov=True)
    from ssavlad_torch.fusion import runner
    monkeypatch.setattr(runner, "_COMPOSITE_ENTRIES", 7)  # long gaps split into windows of 3 steps
    n_slots = [runner._bin(grid, st, None, torch.Generator()).n_slots for st in streams]
    sched = runner._schedule(n_slots, 2, grid.num_steps, record_cov=False)
    assert max(w.stop - w.start for st in sched for w in st.windows) == 3
    assert any(len(st.windows) > 1 for st in sched)  # the patch reaches the schedule
    split = run_filter(*args, num_landmarks=2, record_cov=False)
    for res in (fast, split):
        assert res.x.shape == slow.x.shape == (2, grid.num_steps, 3)
        assert torch.allclose(res.x, slow.x, atol=1e-9)
        assert torch.allclose(res.filter.P, slow.filter.P, atol=1e-12)
        assert torch.allclose(res.landmarks, slow.landmarks, atol=1e-9)
        for name in ("fix", "lm"):
            assert torch.equal(res.accepted[name], slow.accepted[name])


def test_odometry_offsets_on_a_circle_and_a_line() -> None:
    v, w, lag = 0.5, 0.2, 1.0
    od = _circle_odometry(0.0, 20.0, v, w, hz=20.0)
    q = np.array([5.0, 10.0, 12.33])
    r, a = v / w, -w * lag  # the pose lag s ago, seen from the current body frame: a chord back
    want = np.tile([r * math.sin(a), r * (1 - math.cos(a))], (3, 1))
    np.testing.assert_allclose(odometry_offsets(od, q, lag), want, atol=1e-12)
    line = Odometry(t=np.arange(0.0, 10.0, 0.1), v=np.full(100, 0.4), omega=np.zeros(100))
    np.testing.assert_allclose(odometry_offsets(line, np.array([5.0, 0.5]), 2.0), [[-0.8, 0.0], [-0.2, 0.0]],
                               atol=1e-12)
    np.testing.assert_allclose(odometry_offsets(line, np.array([5.0]), 0.0), [[0.0, 0.0]], atol=1e-15)
    with pytest.raises(ValueError, match="lag"):
        odometry_offsets(line, np.array([1.0]), -1.0)


def test_offset_fixes_of_a_lagged_point_are_unbiased() -> None:
    """Fixes of where the robot was 1 s ago (a windowed centroid): as fixes of the current position
    they pull the filter back along the track; with their odometry offsets they do not."""
    v, w = 0.5, 0.05
    od = _circle_odometry(0.0, 60.0, v, w, hz=20.0)
    grid = make_grid([od], dt=0.1, wheel_base=WB)
    gen = np.random.default_rng(2)
    tf = np.arange(1.5, 60.0, 1.0)
    z = _circle_truth(tf - 1.0, v, w)[:, :2] + gen.standard_normal((len(tf), 2)) * 0.05
    off = odometry_offsets(od, tf, 1.0)
    motion = DiffDrive(WB, k_x=1e-3, k_y=1e-3, k_s_theta=1e-3, k_theta_theta=1e-3)
    err = {}
    for name, o in (("plain", None), ("offset", [off])):
        s = Stream.from_lists("wsn", [tf], [z], 0.05**2 * np.eye(2), PositionFix(), offset=o)
        res = run_filter(grid, motion, torch.zeros(1, 3), 1e-4 * torch.eye(3), [s], record_cov=False)
        truth = torch.as_tensor(_circle_truth(grid.t[0].numpy(), v, w)[:, :2])
        err[name] = float((res.x[0, 100:, :2] - truth[100:]).norm(dim=-1).mean())
    assert err["plain"] > 0.3 and err["offset"] < 0.05, err
    with pytest.raises(ValueError, match="PositionFix"):
        Stream.from_lists("lm", [tf], [z], np.eye(2), RangeBearing(), landmark=[np.zeros(len(tf), np.int64)],
                          offset=[off])
    bad = off.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match=r"wsn.offset\[0\]\[3\]: not finite"):
        Stream.from_lists("wsn", [tf], [z], np.eye(2), PositionFix(), offset=[bad])
    with pytest.raises(ValueError, match="differ in length"):
        Stream.from_lists("wsn", [tf], [z], np.eye(2), PositionFix(), offset=[off[:-1]])


def _gauss_markov_path(t: np.ndarray, sigma: float, tau: float, gen: np.random.Generator) -> np.ndarray:
    """A sampled first-order Gauss-Markov process (2 components) at times t."""
    b = np.zeros((len(t), 2))
    b[0] = gen.standard_normal(2) * sigma
    for i in range(1, len(t)):
        phi = math.exp(-(t[i] - t[i - 1]) / tau)
        b[i] = phi * b[i - 1] + gen.standard_normal(2) * sigma * math.sqrt(1 - phi * phi)
    return b


def test_bias_state_absorbs_time_correlated_fix_errors() -> None:
    """Fixes whose error is a slow Gauss-Markov process, next to unbiased noisy fixes: with the bias
    in the state the filter is more accurate than with the whole error as white R, and per-trajectory
    bias models in one batch equal separate runs."""
    v, w, sigma, tau = 0.3, 0.1, 0.6, 20.0
    ods = [_circle_odometry(0.0, 120.0, v, w, hz=20.0) for _ in range(3)]
    grid = make_grid(ods, dt=0.1, wheel_base=WB)
    tf = np.arange(0.5, 120.0, 1.0)
    truth = _circle_truth(tf, v, w)[:, :2]
    gen = np.random.default_rng(5)
    wz = [truth + _gauss_markov_path(tf, sigma, tau,
                                     gen) + gen.standard_normal((len(tf), 2)) * 0.05 for _ in range(3)]
    vz = [truth + gen.standard_normal((len(tf), 2)) * 0.5 for _ in range(3)]
    vision = Stream.from_lists("vision", [tf] * 3, vz, 0.25 * np.eye(2), PositionFix())
    motion = DiffDrive(WB, k_x=1e-3, k_y=1e-3, k_s_theta=1e-3, k_theta_theta=1e-3)
    gt = torch.as_tensor(_circle_truth(grid.t[0].numpy(), v, w)[:, :2])
    err = {}
    for name, R, bias in (("white", (sigma**2 + 0.05**2) * np.eye(2), None),
                          ("bias", 0.05**2 * np.eye(2), GaussMarkov(sigma, tau))):
        wsn = Stream.from_lists("wsn", [tf] * 3, wz, R, PositionFix(), bias=bias)
        res = run_filter(grid, motion, torch.zeros(3, 3), 1e-4 * torch.eye(3), [vision, wsn],
                         record_cov=False)
        err[name] = float((res.x[:, 100:, :2] - gt[100:]).norm(dim=-1).mean())
    assert err["bias"] < 0.75 * err["white"], err
    f32 = run_filter(grid, motion, torch.zeros(3, 3), 1e-4 * torch.eye(3), [vision, wsn], record_cov=False,
                     dtype=torch.float32)  # dtype-agnostic: the bias columns follow the filter's dtype
    assert f32.x.dtype == torch.float32 and f32.filter.P.dtype == torch.float32
    torch.testing.assert_close(f32.x.double(), res.x, rtol=0, atol=1e-3)
    # Per-trajectory models side by side == one run per model.
    sig = torch.tensor([0.3, 0.6, 1.2], dtype=torch.float64)
    taus = torch.tensor([5.0, 20.0, 40.0], dtype=torch.float64)
    wsn = Stream.from_lists("wsn", [tf] * 3, wz, 0.05**2 * np.eye(2), PositionFix(),
                            bias=GaussMarkov(sig, taus))
    both = run_filter(grid, motion, torch.zeros(3, 3), 1e-4 * torch.eye(3), [vision, wsn], record_cov=False)
    for b in range(3):
        one = run_filter(grid.take([b]), motion, torch.zeros(1, 3), 1e-4 * torch.eye(3),
                         [vision.take([b]),
                          Stream.from_lists("wsn", [tf], [wz[b]], 0.05**2 * np.eye(2), PositionFix(),
                                            bias=GaussMarkov(float(sig[b]), float(taus[b])))],
                         record_cov=False)
        torch.testing.assert_close(both.x[b], one.x[0], rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="2 values for 3 trajectories"):
        run_filter(grid, motion, torch.zeros(3, 3), 1e-4 * torch.eye(3),
                   [Stream.from_lists("wsn", [tf] * 3, wz, np.eye(2), PositionFix(),
                                      bias=GaussMarkov(sig[:2], 5.0))])
    with pytest.raises(ValueError, match="tau"):
        GaussMarkov(0.3, 0.0)
    with pytest.raises(ValueError, match="PositionFix"):
        Stream.from_lists("lm", [tf], [truth], np.eye(2), RangeBearing(),
                          landmark=[np.zeros(len(tf), np.int64)],
                          bias=GaussMarkov(0.3, 5.0))
