"""The iterated extended Kalman smoother for EKF-SLAM (fusion/ieks.py) and the RTS smoother over a
SLAM state (ekf/smoother.py): the smoother against FilterPy and a plain numpy loop, the IEKS's
fixed point against the batch normal equations (autograd over the whole run), batched against
per-trajectory, and a run with a heading excursion where the online map is rotated and the
IEKS's is not."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from filterpy.kalman import KalmanFilter

from ssavlad_torch.ekf.smoother import rts_smooth
from ssavlad_torch.evaluation.mrclam_slam import rigid_align_2d
from ssavlad_torch.fusion import Stream, TimeGrid, run_filter
from ssavlad_torch.fusion.ieks import ieks_slam
from ssavlad_torch.geometry import wrap_angle
from ssavlad_torch.motion import DiffDrive
from ssavlad_torch.observation import RangeBearing

f64 = torch.float64
MOTION = DiffDrive(0.26, alpha=(0.5, 0.02, 0.8, 0.5))
R_Z = np.diag([0.05**2, 0.02**2])
P0 = torch.diag(torch.tensor([1e-4, 1e-4, 1e-4], dtype=f64))


@pytest.fixture(autouse=True)
def _one_thread():
    """Small matrices in a loop over steps: one thread is several times faster (and the CI is shared)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# -- the RTS smoother over a SLAM state ------------------------------------------------------------
def _linear_slam_run(T: int, L: int, seed: int):
    """A linear filter on a SLAM-like state (3 pose columns moved by a random F with noise Q, 2 L
    static columns), observed through random H from step 0 on (every column known)."""
    rng = np.random.default_rng(seed)
    n = 3 + 2 * L
    F3 = np.eye(3) + 0.1 * rng.normal(size=(3, 3))
    Q3 = np.diag([0.01, 0.02, 0.005])
    F, Q = np.eye(n), np.zeros((n, n))
    F[:3, :3], Q[:3, :3] = F3, Q3
    H, R = rng.normal(size=(4, n)), 0.1 * np.eye(4)
    kf = KalmanFilter(dim_x=n, dim_z=4)
    kf.x, kf.P, kf.F, kf.Q, kf.H, kf.R = rng.normal(size=n), np.eye(n), F, Q, H, R
    xs, Ps, xp, Pp = [], [], [], []
    for k in range(T):
        if k:
            kf.predict()
        xp.append(kf.x.copy())
        Pp.append(kf.P.copy())
        kf.update(rng.normal(size=4))
        xs.append(kf.x.copy())
        Ps.append(kf.P.copy())
    xs, Ps = np.array(xs), np.array(Ps)
    sx, sP, _, _ = kf.rts_smoother(xs, Ps, np.repeat(F[None], T, 0), np.repeat(Q[None], T, 0))
    return xs, Ps, np.array(xp), np.array(Pp), F3, Q3, sx, sP


def _numpy_rts(x, P, F, Q):
    """The RTS recursion of the module docstring, one trajectory, dense (n, n) matrices."""
    xs, Ps = x.copy(), P.copy()
    for k in range(len(x) - 2, -1, -1):
        Pp = F @ P[k] @ F.T + Q
        C = P[k] @ F.T @ np.linalg.inv(Pp)
        xs[k] = x[k] + C @ (xs[k + 1] - F @ x[k])
        Ps[k] = P[k] + C @ (Ps[k + 1] - Pp) @ C.T
    return xs, Ps


@pytest.mark.parametrize("L", [0, 2])
def test_rts_over_a_slam_state_matches_filterpy_and_a_numpy_loop(L: int) -> None:
    """Pose-block F and Q with the priors recomputed (P_prior=None) == FilterPy's rts_smoother
    and a plain numpy loop over the full (3 + 2 L) state (L = 0: the pose-only case); batched
    (B = 2) == per trajectory."""
    T = 25
    runs = [_linear_slam_run(T, L, seed) for seed in (0, 1)]
    x = torch.as_tensor(np.stack([r[0] for r in runs]))
    P = torch.as_tensor(np.stack([r[1] for r in runs]))
    xp = torch.as_tensor(np.stack([r[2] for r in runs]))
    F3 = torch.as_tensor(np.stack([np.repeat(r[4][None], T, 0) for r in runs]))
    Q3 = torch.as_tensor(np.stack([np.repeat(r[5][None], T, 0) for r in runs]))
    xs, Ps = rts_smooth(x, P, xp, None, F3, angle_dims=(), Q=Q3)
    dense_F = torch.eye(3 + 2 * L, dtype=f64).repeat(2, T, 1, 1)
    dense_F[..., :3, :3] = F3
    xd, Pd = rts_smooth(x, P, xp, torch.as_tensor(np.stack([r[3] for r in runs])), dense_F, angle_dims=())
    for b, r in enumerate(runs):
        np.testing.assert_allclose(xs[b].numpy(), r[6], rtol=0, atol=1e-9)
        np.testing.assert_allclose(Ps[b].numpy(), r[7], rtol=0, atol=1e-9)
        F = dense_F[b, 0].numpy()
        Q = np.zeros_like(F)
        Q[:3, :3] = r[5]
        nx, nP = _numpy_rts(r[0], r[1], F, Q)
        np.testing.assert_allclose(xs[b].numpy(), nx, rtol=0, atol=1e-9)
        np.testing.assert_allclose(Ps[b].numpy(), nP, rtol=0, atol=1e-9)
    np.testing.assert_allclose(xs.numpy(), xd.numpy(), rtol=0, atol=1e-9)
    np.testing.assert_allclose(Ps.numpy(), Pd.numpy(), rtol=0, atol=1e-9)


def test_rts_with_an_uninitialised_landmark_equals_the_reduced_state() -> None:
    """A static column pair with zero covariance until a step (a landmark not yet initialised)
    leaves the other columns' smoothing as that of the state without it."""
    T, L = 12, 1
    xs_, Ps_, xp_, _, F3, Q3, _, _ = _linear_slam_run(T, L, 2)
    x, P, xp = xs_.copy(), Ps_.copy(), xp_.copy()
    x[:6, 3:], P[:6, 3:, :], P[:6, :, 3:], xp[:7, 3:] = 0.0, 0.0, 0.0, 0.0  # unknown before step 6
    t = lambda a: torch.as_tensor(a)[None]  # noqa: E731
    F = t(np.repeat(F3[None], T, 0))
    Q = t(np.repeat(Q3[None], T, 0))
    full, Pf = rts_smooth(t(x), t(P), t(xp), None, F, angle_dims=(), Q=Q)
    pose, Pp = rts_smooth(t(x[:6, :3]), t(P[:6, :3, :3]), t(xp[:6, :3]), None, F[:, :6], angle_dims=(),
                          Q=Q[:, :6])
    # before the landmark exists, the pose's smoothed estimate is that of the pose-only chain
    # ending at step 5 with step 5's smoothed value from the full run as its end
    assert torch.isfinite(Pf).all()
    np.testing.assert_allclose(Pf[0, :6, 3:].numpy(), 0.0, atol=0)
    chain_x, chain_P = _numpy_rts(x[:6, :3], P[:6, :3, :3], F3, Q3)
    assert chain_x.shape == (6, 3) and pose.shape == (1, 6, 3)
    np.testing.assert_allclose(pose[0].numpy(), chain_x, rtol=0, atol=1e-9)
    ref_x, ref_P = x[:6, :3].copy(), P[:6, :3, :3].copy()
    ref_xs, ref_Ps = ref_x.copy(), ref_P.copy()
    ref_xs[5], ref_Ps[5] = full[0, 5, :3].numpy(), Pf[0, 5, :3, :3].numpy()
    for k in range(4, -1, -1):
        Ppk = F3 @ ref_P[k] @ F3.T + Q3
        C = ref_P[k] @ F3.T @ np.linalg.inv(Ppk)
        ref_xs[k] = ref_x[k] + C @ (ref_xs[k + 1] - F3 @ ref_x[k])
        ref_Ps[k] = ref_P[k] + C @ (ref_Ps[k + 1] - Ppk) @ C.T
    np.testing.assert_allclose(full[0, :6, :3].numpy(), ref_xs, rtol=0, atol=1e-9)
    np.testing.assert_allclose(Pf[0, :6, :3, :3].numpy(), ref_Ps, rtol=0, atol=1e-9)


# -- a simulated SLAM run --------------------------------------------------------------------------
def _simulate(B: int, T: int, seed: int, landmarks: np.ndarray, sees, turn_bias: float = 0.0):
    """A robot driving an arc (``T`` steps of 0.1 s); the odometry it reports has ``turn_bias`` rad
    per step less turn than it makes. ``sees(k)`` lists the landmarks it sights at step k (from
    the true pose, with noise ``R_Z``). Returns the grid, the stream, the true poses (B, T, 3)."""
    gen = np.random.default_rng(seed)
    u_true = np.stack([np.full(T, 0.05), np.full(T, 0.058)], -1)[None].repeat(B, 0)
    u_true = u_true + gen.normal(0, 0.002, (B, T, 2))
    u_true[:, 0] = 0.0
    true = MOTION.pose_trajectory(torch.zeros(B, 3, dtype=f64), torch.as_tensor(u_true[:, 1:])).numpy()
    u_odo = u_true.copy()
    u_odo[:, 1:, 0] += 0.5 * turn_bias * MOTION.wheel_base
    u_odo[:, 1:, 1] -= 0.5 * turn_bias * MOTION.wheel_base
    t = np.arange(T) * 0.1
    ts, zs, ls = [[] for _ in range(B)], [[] for _ in range(B)], [[] for _ in range(B)]
    for k in range(1, T):
        for i in sees(k):
            d = landmarks[i] - true[:, k, :2]
            r = np.hypot(d[:, 0], d[:, 1]) + gen.normal(0, np.sqrt(R_Z[0, 0]), B)
            a = np.arctan2(d[:, 1], d[:, 0]) - true[:, k, 2] + gen.normal(0, np.sqrt(R_Z[1, 1]), B)
            for b in range(B):
                ts[b].append(t[k])
                zs[b].append([r[b], float(wrap_angle(torch.tensor(a[b])))])
                ls[b].append(i)
    E = max(len(v) for v in ts)
    st = torch.full((B, E), float("nan"), dtype=f64)
    z = torch.full((B, E, 2), float("nan"), dtype=f64)
    lm = torch.zeros(B, E, dtype=torch.long)
    for b in range(B):
        st[b, :len(ts[b])] = torch.tensor(ts[b], dtype=f64)
        z[b, :len(ts[b])] = torch.tensor(zs[b], dtype=f64)
        lm[b, :len(ts[b])] = torch.tensor(ls[b])
    grid = TimeGrid(t=torch.as_tensor(t, dtype=f64).expand(B, T).clone(), u=torch.as_tensor(u_odo),
                    valid=torch.ones(B, T, dtype=torch.bool), dt=0.1, wheel_base=MOTION.wheel_base)
    stream = Stream(name="landmarks", t=st, z=z, R=torch.as_tensor(R_Z), valid=~torch.isnan(st),
                    model=RangeBearing(), landmark=lm, gate=0.999)
    return grid, stream, torch.as_tensor(true)


LM4 = np.array([[2.0, 1.5], [0.5, 3.0], [-1.0, 2.0], [1.5, -0.5]])


def _run(grid, stream, L, **kw):
    x0 = torch.zeros(grid.batch_size, 3, dtype=f64)
    fej = run_filter(grid, MOTION, x0, P0, [stream], num_landmarks=L, record_cov=False, first_estimates=True)
    return fej, ieks_slam(grid, MOTION, x0, P0, stream, L, fej, **kw)


def _negative_log_posterior(grid, stream, res, poses, lm):
    """The batch problem at visited-step poses (B, K, 3) and landmarks (B, L, 2): prior, composite
    motion factors (their Qc at the fixed point, held), every sighting the last pass used or that
    placed a landmark; written from the module docstring, independently of the filter."""
    from ssavlad_torch.fusion.runner import _schedule
    from ssavlad_torch.fusion.streams import _bin
    bs = _bin(grid, stream, None, torch.Generator())
    sched = _schedule([bs.n_slots], grid.batch_size, grid.num_steps, record_cov=False)
    x0 = torch.zeros(grid.batch_size, 3, dtype=f64)
    wrap = lambda d: torch.cat([d[..., :2], wrap_angle(d[..., 2:])], -1)  # noqa: E731
    d0 = wrap(poses[:, 0] - x0)
    nll = 0.5 * (d0 @ torch.linalg.inv(P0) * d0).sum()
    rb, Rinv = RangeBearing(), torch.linalg.inv(torch.as_tensor(R_Z))
    used = res.used
    for j, st in enumerate(sched):
        if j:
            sl = slice(st.prev + 1, st.k + 1)
            with torch.no_grad():
                _, _, Qc = MOTION.propagate(res.poses[:, j - 1], grid.u[:, sl])
            end = MOTION.propagate(poses[:, j - 1], grid.u[:, sl])[0][:, -1]
            r = wrap(poses[:, j] - end)
            nll = nll + 0.5 * (r[:, None, :] @ torch.linalg.solve(Qc, r[:, :, None])).sum()
        for _, s in st.updates:
            k = st.k
            take = (used[:, k, s] | _first(bs, k, s)) & bs.has[:, k, s]
            x = torch.cat([poses[:, j], lm.reshape(grid.batch_size, -1)], 1)
            y = rb.residual(bs.z[:, k, s], rb.h(x, bs.landmark[:, k, s]))
            y = torch.where(take[:, None], torch.nan_to_num(y), 0.0)
            nll = nll + 0.5 * (y @ Rinv * y).sum()
    return nll


def _one(grid, stream, res, b: int):
    """Trajectory b of a run: its grid, stream and (a view of) the result's used sightings."""
    g = TimeGrid(t=grid.t[b:b + 1], u=grid.u[b:b + 1], valid=grid.valid[b:b + 1], dt=grid.dt,
                 wheel_base=grid.wheel_base)
    one = type("One", (), {"used": res.used[b:b + 1], "poses": res.poses[b:b + 1]})
    return g, stream.take([b]), one


def _first(bs, k, s):
    """Whether slot (k, s) holds each trajectory's first sighting of its landmark."""
    lm = bs.landmark
    b = torch.arange(lm.shape[0])
    flat_has = bs.has.reshape(lm.shape[0], -1)
    flat_lm = lm.reshape(lm.shape[0], -1)
    idx = k * lm.shape[2] + s
    earlier = flat_has[:, :idx] & (flat_lm[:, :idx] == flat_lm[b, idx][:, None])
    return ~earlier.any(1)


def _sees_ring(k: int) -> list[int]:
    return [(k // 5) % 4] if k % 2 == 0 else []


def test_ieks_fixed_point_satisfies_the_batch_normal_equations() -> None:
    """At convergence the gradient of the whole run's negative log posterior (autograd over every
    visited pose and landmark) is ~0, while at the FEJ filter's answer it is not: the IEKS is
    Gauss-Newton's answer (the line search's too where it takes full steps: see the bit-for-bit
    test below)."""
    grid, stream, _ = _simulate(2, 60, 0, LM4, _sees_ring, turn_bias=0.004)
    fej, res = _run(grid, stream, 4, tolerance=1e-11, max_iterations=40)
    assert res.converged and res.iterations > 1, res.steps
    poses = res.poses.clone().requires_grad_(True)
    lm = res.landmarks.clone().requires_grad_(True)
    g = torch.autograd.grad(_negative_log_posterior(grid, stream, res, poses, lm), (poses, lm))
    start_p = fej.x[:, res.visited].clone().requires_grad_(True)
    start_l = fej.landmarks.clone().requires_grad_(True)
    g0 = torch.autograd.grad(_negative_log_posterior(grid, stream, res, start_p, start_l), (start_p, start_l))
    # the library's batch cost at the fixed point is this independent one (float64 rounding apart)
    nll = [float(_negative_log_posterior(*_one(grid, stream, res, b), res.poses[b:b + 1],
                                         res.landmarks[b:b + 1])) for b in range(2)]
    np.testing.assert_allclose(res.costs[-1], nll, rtol=1e-8)
    gnorm = max(float(v.abs().max()) for v in g)
    g0norm = max(float(v.abs().max()) for v in g0)
    assert gnorm < 1e-6 * g0norm and g0norm > 1.0, (gnorm, g0norm)


def test_ieks_batched_equals_per_trajectory() -> None:
    """B = 3 in one call == each trajectory alone (the iterations stop for the batch as a whole,
    so the runs alone use the batch's iteration count)."""
    grid, stream, _ = _simulate(3, 40, 3, LM4, _sees_ring, turn_bias=0.003)
    _, res = _run(grid, stream, 4, tolerance=1e-9, max_iterations=8)
    for b in range(3):
        g = TimeGrid(t=grid.t[b:b + 1], u=grid.u[b:b + 1], valid=grid.valid[b:b + 1], dt=grid.dt,
                     wheel_base=grid.wheel_base)
        _, one = _run(g, stream.take([b]), 4, tolerance=1e-300, max_iterations=res.iterations)
        np.testing.assert_allclose(one.x[0].numpy(), res.x[b].numpy(), rtol=0, atol=1e-9)
        np.testing.assert_allclose(one.landmarks[0].numpy(), res.landmarks[b].numpy(), rtol=0, atol=1e-9)
        assert torch.equal(one.used[0], res.used[b, :, :one.used.shape[2]])


def test_ieks_unrotates_a_map_after_a_heading_excursion() -> None:
    """Landmarks 0-1 mapped at the start; a stretch without sightings while the odometry under-
    reports the turn; landmarks 2-3 placed in the drifted frame; then all four re-sighted. The
    online FEJ map stays rotated; the IEKS's is within a fraction of it."""
    T = 160
    lms = np.array([[2.0, 0.5], [1.5, 2.0], [-2.0, 3.0], [-2.5, 0.5], ])

    def sees(k: int) -> list[int]:
        if k < 20:
            return [k % 2]
        if k < 90:
            return []
        if k < 110:
            return [2 + k % 2]
        return [k % 4]

    grid, stream, true = _simulate(1, T, 5, lms, sees, turn_bias=0.006)
    fej, res = _run(grid, stream, 4, tolerance=1e-6, max_iterations=10)

    def rotation(xy):
        Rot, _ = rigid_align_2d(xy[0], torch.as_tensor(lms))
        return abs(float(torch.atan2(Rot[1, 0], Rot[0, 0])))

    err = lambda xy: float((xy[0] - torch.as_tensor(lms)).norm(dim=-1).mean())  # noqa: E731
    assert rotation(fej.landmarks) > 0.05, rotation(fej.landmarks)
    assert rotation(res.landmarks) < 0.1 * rotation(fej.landmarks), (rotation(res.landmarks), res.steps)
    assert err(res.landmarks) < 0.5 * err(fej.landmarks)
    # the online filter gated out re-sightings; the IEKS, gating at its smoothed estimate, uses them
    rejected = int(fej.counts["landmarks"]["rejected"].sum())
    assert rejected > 5 and int(res.counts["landmarks"]["rejected"].sum()) < rejected


def _excursion(B: int = 1, seed: int = 5):
    """Landmarks 0-1 mapped, 10 s without sightings while the odometry under-reports the turn
    (0.01 rad per step), landmarks 2-3 placed in the drifted frame, then all four re-sighted; no
    gate (the sightings used, and so the batch cost, are the same in every pass)."""
    lms = np.array([[2.0, 0.5], [1.5, 2.0], [-2.0, 3.0], [-2.5, 0.5]])

    def sees(k: int) -> list[int]:
        return [k % 2] if k < 20 else [] if k < 120 else [2 + k % 2] if k < 140 else [k % 4]

    grid, stream, _ = _simulate(B, 170, seed, lms, sees, turn_bias=0.01)
    return grid, dataclasses.replace(stream, gate=None)


def test_line_search_step_lengths_against_a_plain_loop() -> None:
    """ieks_step.line_search on a cost with a known answer per trajectory == a loop over the
    trajectories and the halvings; frozen trajectories and ones whose cost never falls keep x_ref."""
    from ssavlad_torch.fusion.ieks_step import line_search

    gen = torch.Generator().manual_seed(0)
    B, K, L = 5, 4, 2
    rand = lambda *shape: 0.5 * torch.randn(*shape, generator=gen, dtype=f64)  # noqa: E731 (headings: no wrap)
    pose_ref, pose_gn, lm_ref, lm_gn = rand(B, K, 3), rand(B, K, 3), rand(B, L, 2), rand(B, L, 2)
    lm_ok = torch.ones(B, L, dtype=torch.bool)
    frac = torch.tensor([1.0, 0.3, 0.01, 1e-9, 0.6], dtype=f64)[:, None, None]
    target = pose_ref + frac * (pose_gn - pose_ref)

    def cost(p, m):  # minimised at a fraction of the step (trajectory 3: practically at x_ref)
        return ((p - target) ** 2).sum((1, 2)) + 0.0 * m.sum((1, 2))

    frozen = torch.tensor([False, False, False, False, True])
    pose, lm, alpha, best = line_search(cost, pose_ref, lm_ref, lm_ok, pose_gn, lm_gn, frozen, 8)
    for b in range(B):
        c0, want = float(cost(pose_ref, lm_ref)[b]), 0.0
        for h in range(9):
            a = 0.5**h
            p = pose_ref[b:b + 1] + a * (pose_gn[b:b + 1] - pose_ref[b:b + 1])
            p = torch.cat([p[..., :2], wrap_angle(p[..., 2:])], -1)
            if not frozen[b] and float(((p - target[b:b + 1]) ** 2).sum()) < c0:
                want = a
                break
        assert float(alpha[b]) == want, (b, alpha)
        expect = pose_gn[b] if want == 1 else pose_ref[b] + want * (pose_gn[b] - pose_ref[b])
        assert torch.equal(pose[b], expect) if want in (0.0, 1.0) else torch.allclose(pose[b], expect)
        assert float(best[b]) == float(cost(pose, lm)[b])
    assert alpha.tolist()[3:] == [0.0, 0.0] and torch.equal(lm[4], lm_ref[4])


def test_line_search_cost_never_increases_where_gauss_newton_overshoots() -> None:
    """After a large heading excursion a plain Gauss-Newton step raises the batch cost; with the
    line search the cost never rises, a step is halved, and the iteration converges."""
    grid, stream = _excursion()
    _, gn = _run(grid, stream, 4, tolerance=1e-6, max_iterations=10)
    _, ls = _run(grid, stream, 4, tolerance=1e-6, max_iterations=10, step="line_search")
    c_gn, c_ls = np.array(gn.costs)[:, 0], np.array(ls.costs)[:, 0]
    assert (np.diff(c_gn) > 0).any(), c_gn  # plain GN overshoots
    assert (np.diff(c_ls) <= 0).all(), c_ls
    a = np.array(ls.alphas)[:, 0]
    assert ((a > 0) & (a < 1)).any() and ls.converged and ls.robot_converged == [True], (a, ls.steps)
    assert set(a.tolist()) <= {0.0} | {0.5**h for h in range(9)}


def test_line_search_with_full_steps_is_the_plain_ieks_bit_for_bit() -> None:
    """Where every step length is 1 the line search is the plain IEKS exactly (its fixed point too)."""
    grid, stream, _ = _simulate(1, 60, 2, LM4, _sees_ring, turn_bias=0.004)
    _, gn = _run(grid, stream, 4, tolerance=1e-4, max_iterations=20)
    _, ls = _run(grid, stream, 4, tolerance=1e-4, max_iterations=20, step="line_search")
    assert ls.alphas == [[1.0]] * ls.iterations and ls.iterations == gn.iterations > 1
    for name in ("x", "poses", "landmarks", "landmark_cov", "used"):
        assert torch.equal(getattr(ls, name), getattr(gn, name)), name
    assert ls.costs == gn.costs and ls.steps == gn.steps and ls.converged and gn.converged


def test_line_search_batched_equals_per_trajectory() -> None:
    """B = 3 in one call == each trajectory alone: each stops on its own (alone, the same count)."""
    grid, stream = _excursion(3, 7)
    _, res = _run(grid, stream, 4, tolerance=1e-6, max_iterations=8, step="line_search")
    alphas = np.array(res.alphas)
    for b in range(3):
        g, st, _ = _one(grid, stream, res, b)
        _, one = _run(g, st, 4, tolerance=1e-6, max_iterations=8, step="line_search")
        np.testing.assert_allclose(one.x[0].numpy(), res.x[b].numpy(), rtol=0, atol=1e-9)
        np.testing.assert_allclose(one.landmarks[0].numpy(), res.landmarks[b].numpy(), rtol=0, atol=1e-9)
        np.testing.assert_allclose(np.array(one.alphas)[:, 0], alphas[:one.iterations, b])
        assert (alphas[one.iterations:, b] == 0).all() and one.robot_converged[0] == res.robot_converged[b]


def test_line_search_stopped_robot_keeps_its_estimate_and_gate(monkeypatch) -> None:
    """A robot that stopped keeps its estimate and its gate decisions while the others go on, so
    its cost stays; with a gate that changes its mind every pass (a random 80 % of the sightings)."""
    import ssavlad_torch.fusion.ieks as ieks

    gen = torch.Generator().manual_seed(0)

    def random_gate(bs, visited, xs, Ps, gate):
        return bs.has.to(xs.device) & (torch.rand(bs.has.shape, generator=gen) < 0.8)

    monkeypatch.setattr(ieks, "_reference_gate", random_gate)
    grid, stream = _excursion(3, 7)
    _, res = _run(grid, stream, 4, tolerance=0.05, max_iterations=8, step="line_search")
    a, c = np.array(res.alphas), np.array(res.costs)
    # here robot 0 stops by the tolerance at iteration 6 (it takes that step), the others go on
    assert a[:, 0].tolist() == [1.0] * 6 + [0.0] * 2 and (a[:, 1:] > 0).all(), a
    np.testing.assert_allclose(c[5:, 0], c[5, 0], rtol=1e-12)
    st = np.array(res.robot_steps)
    assert st[5, 0] <= 0.05 < st[4, 0] and (st[6:, 0] == 0).all() and (st[:, 1:] > 0.05).all()
    assert res.robot_converged == [True, False, False] and not res.converged


def test_ieks_rejects_bad_settings() -> None:
    grid, stream, _ = _simulate(1, 10, 0, LM4, _sees_ring)
    fej = run_filter(grid, MOTION, torch.zeros(1, 3, dtype=f64), P0, [stream], num_landmarks=4,
                     record_cov=False, first_estimates=True)
    with pytest.raises(ValueError, match="max_iterations"):
        ieks_slam(grid, MOTION, torch.zeros(1, 3, dtype=f64), P0, stream, 4, fej, max_iterations=0)
    with pytest.raises(ValueError, match="step"):
        ieks_slam(grid, MOTION, torch.zeros(1, 3, dtype=f64), P0, stream, 4, fej, step="newton")


# -- the MRCLAM variant ----------------------------------------------------------------------------
def test_real_data_ekf_slam_smoothed_entry_on_a_dataset6_slice(mrclam_dir) -> None:
    """``ekf_slam_smoothed`` is opt-in; its JSON entry has ekf_slam's layout plus the iterations;
    iteration 0 is ekf_slam's run, and on the first 20 s of Dataset6 the smoother changes it (the
    map included), within the iteration budget (3 here, for CI time)."""
    from test_mrclam_slam import _first_seconds

    from ssavlad_torch.datasets.mrclam import load_mrclam
    from ssavlad_torch.evaluation.mrclam import (
        OPT_IN_VARIANTS,
        VARIANTS,
        MrclamConfig,
        SlamConfig,
        evaluate_mrclam,
    )

    assert "ekf_slam_smoothed" in OPT_IN_VARIANTS and "ekf_slam_smoothed" not in VARIANTS
    ds = _first_seconds(load_mrclam(mrclam_dir), 20.0)
    cfg = MrclamConfig(slam=SlamConfig(smoother_max_iterations=3, smoother_step="gauss_newton"))  # CI time
    out = evaluate_mrclam(ds, cfg, variants=["ekf_slam", "ekf_slam_smoothed"])
    a, b = out["variants"]["ekf_slam"], out["variants"]["ekf_slam_smoothed"]
    assert set(a["overall"]) == set(b["overall"]) and set(a["landmarks"]) <= set(b["landmarks"])
    sm = b["smoother"]
    assert 1 <= sm["iterations"] <= 3 and len(sm["steps"]) == len(sm["costs"]) == sm["iterations"]
    assert sm["converged"] == (sm["steps"][-1] <= cfg.slam.smoother_tolerance)
    assert b["landmarks"]["initialized"] == a["landmarks"]["initialized"]  # the same first sightings
    assert b["landmarks"]["mean"] != a["landmarks"]["mean"] and b["overall"]["rmse"] != a["overall"]["rmse"]


def test_real_data_line_search_entry_on_a_dataset6_slice(mrclam_dir) -> None:
    """``slam.smoother_step=line_search`` through the MRCLAM variant: per iteration each robot's step
    length (halvings of 1, or 0 where it kept its estimate) and whether each robot stopped; a robot
    that stopped keeps alpha 0 to the end."""
    from test_mrclam_slam import _first_seconds

    from ssavlad_torch.datasets.mrclam import load_mrclam
    from ssavlad_torch.evaluation.mrclam import MrclamConfig, SlamConfig, evaluate_mrclam

    ds = _first_seconds(load_mrclam(mrclam_dir), 20.0)
    cfg = MrclamConfig(slam=SlamConfig(smoother_max_iterations=3, smoother_step="line_search"))
    sm = evaluate_mrclam(ds, cfg, variants=["ekf_slam_smoothed"])["variants"]["ekf_slam_smoothed"]["smoother"]
    a = np.array(sm["alphas"])
    assert a.shape == (sm["iterations"], 5) and len(sm["robot_converged"]) == 5
    assert set(a.ravel().tolist()) <= {0.0} | {0.5**h for h in range(9)} and (a[0] > 0).all()
    stopped = np.cumsum(a == 0, 0) > 0
    assert (a[stopped] == 0).all() and sm["converged"] == all(sm["robot_converged"])


def test_smoother_settings_are_checked() -> None:
    from ssavlad_torch.evaluation.mrclam import SlamConfig

    with pytest.raises(ValueError, match="slam.smoother_tolerance"):
        SlamConfig(smoother_tolerance=0.0)
    with pytest.raises(ValueError, match="slam.smoother_max_iterations"):
        SlamConfig(smoother_max_iterations=0)
    with pytest.raises(ValueError, match="slam.smoother_step"):
        SlamConfig(smoother_step="newton")
    with pytest.raises(ValueError, match="slam.smoother_max_halvings"):
        SlamConfig(smoother_max_halvings=-1)
