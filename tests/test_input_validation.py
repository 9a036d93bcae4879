"""Inputs that would poison the filter, retrieval or the WSN are refused at the public boundary,
naming the culprit (issue 12, part 1); NaN measurement components stay a counted skip."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ssavlad_torch.ekf import BatchedEKF
from ssavlad_torch.ekf.inputs import check_covariance, check_finite_at
from ssavlad_torch.motion import DiffDrive
from ssavlad_torch.observation import PositionFix
from ssavlad_torch.retrieval import KeyframeDatabase
from ssavlad_torch.wsn import CentroidLocalizer, centroid_localize

INF, NAN = float("inf"), float("nan")
MOTION = DiffDrive(0.3, k_x=1e-3, k_y=1e-3, k_s_theta=1e-3, k_theta_theta=1e-3)
R = 0.04 * torch.eye(2, dtype=torch.float64)


def _ekf(B: int = 4, layout: str = "auto", **kw) -> BatchedEKF:
    return BatchedEKF(torch.zeros(B, 3), 0.01 * torch.eye(3), layout=layout, **kw)


@pytest.mark.parametrize("layout", ["batch_first", "batch_last"])
def test_inf_measurement_is_an_error_naming_trajectory_and_step(layout: str) -> None:
    ekf = _ekf(layout=layout)
    ekf.update(torch.zeros(4, 2), PositionFix(), R)
    z = torch.zeros(4, 2)
    z[2, 1] = INF
    with pytest.raises(ValueError, match=r"z: non-finite measurement inf in trajectory 2, component 1 "
                                         r"at update step 1"):
        ekf.update(z, PositionFix(), R)  # gating off: before, the state became NaN
    assert bool(torch.isfinite(ekf.x).all())
    mask = torch.tensor([True, True, False, True])  # masked out: never used, so accepted
    ekf.update(z, PositionFix(), R, mask)
    assert bool(torch.isfinite(ekf.x).all())


@pytest.mark.parametrize("layout", ["batch_first", "batch_last"])
def test_nan_measurement_stays_a_counted_skip(layout: str) -> None:
    ekf = _ekf(layout=layout)
    z = torch.zeros(4, 2)
    z[1] = NAN
    ekf.update(z, PositionFix(), R)
    assert ekf.nan_components.tolist() == [0, 2, 0, 0]


def test_finite_check_sum_fast_path_falls_back_to_the_exact_test() -> None:
    """A valid call is proved finite by one sum; a non-finite sum of finite values (overflow), or
    one from a NaN where NaN is allowed, runs the entrywise test, which does not raise; a real inf
    still does, named."""
    big = torch.full((4, 2), 1e308, dtype=torch.float64)
    assert not torch.isfinite(big.sum())
    check_finite_at(big, "u", "non-finite odometry", "predict", 0)
    big[0, 1] = NAN
    check_finite_at(big, "z", "non-finite measurement", "update", 0, allow_nan=True)
    big[2, 0] = -INF
    with pytest.raises(ValueError, match=r"z: non-finite measurement -inf in trajectory 2, component 0 "
                                         r"at update step 5 \(1 such values\)"):
        check_finite_at(big, "z", "non-finite measurement", "update", 5, allow_nan=True)
    check_finite_at(big, "z", "non-finite measurement", "update", 5,
                    torch.tensor([True, True, False, True])[:, None], allow_nan=True)  # not used


@pytest.mark.parametrize("bad", [NAN, INF, -INF])
@pytest.mark.parametrize("layout", ["batch_first", "batch_last"])
def test_non_finite_odometry_is_an_error(bad: float, layout: str) -> None:
    ekf = _ekf(layout=layout)
    u = torch.full((4, 2), 0.1)
    ekf.predict(MOTION, u)
    u[3, 0] = bad
    with pytest.raises(ValueError, match=r"u: non-finite odometry .* in trajectory 3, component 0 "
                                         r"at predict step 1"):
        ekf.predict(MOTION, u)
    ekf.predict(MOTION, u, torch.tensor([True, True, True, False]))  # padding of a shorter run
    assert bool(torch.isfinite(ekf.x).all()) and bool(torch.isfinite(ekf.P).all())


def test_non_finite_odometry_in_predict_steps_names_the_step() -> None:
    ekf = _ekf()
    u = torch.full((4, 5, 2), 0.1)
    u[1, 3, 1] = NAN
    with pytest.raises(ValueError, match=r"trajectory 1, component 1 at predict step 3"):
        ekf.predict_steps(MOTION, u)
    mask = torch.ones(4, 5, dtype=torch.bool)
    mask[1, 3:] = False
    ekf.predict_steps(MOTION, u, mask)
    assert ekf.predict_count == 5 and bool(torch.isfinite(ekf.P).all())


@pytest.mark.parametrize("R_bad, what", [
    (-0.05 * torch.eye(2), "not positive definite"),
    (torch.tensor([[0.04, NAN], [NAN, 0.04]]), "holds NaN or inf"),
    (torch.tensor([[0.04, 0.01], [0.0, 0.04]]), "not symmetric"),
    (torch.tensor([[0.04, 0.0], [0.0, 0.0]]), "not positive definite"),
])
@pytest.mark.parametrize("layout", ["batch_first", "batch_last"])
def test_bad_R_is_refused_not_silently_ignored(R_bad: torch.Tensor, what: str, layout: str) -> None:
    ekf = _ekf(layout=layout)
    with pytest.raises(ValueError, match=f"R: {what}"):
        ekf.update(torch.zeros(4, 2), PositionFix(), R_bad)


def test_per_trajectory_R_names_the_trajectory() -> None:
    Rb = R.expand(4, 2, 2).clone()
    Rb[2, 0, 0] = -1.0
    with pytest.raises(ValueError, match=r"R: not positive definite .*trajectory 2; 1 of 4"):
        _ekf().update(torch.zeros(4, 2), PositionFix(), Rb)


@pytest.mark.parametrize("x0, P0, what", [
    (torch.full((2, 3), NAN), torch.eye(3), "x0: 6 of 6 values are NaN or inf"),
    (torch.zeros(2, 3), torch.full((3, 3), NAN), "P0: holds NaN or inf"),
    (torch.zeros(2, 3), -torch.eye(3), "P0: not positive definite"),
])
def test_bad_initial_state_is_refused(x0, P0, what: str) -> None:
    with pytest.raises(ValueError, match=what):
        BatchedEKF(x0, P0)


def test_bad_process_noise_is_refused() -> None:
    ekf = _ekf()
    with pytest.raises(ValueError, match="Q_add: not positive semi-definite"):
        ekf.predict(MOTION, torch.full((4, 2), 0.1), Q_add=-1e-3 * torch.eye(3))
    with pytest.raises(ValueError, match="Q: not symmetric"):
        ekf.add_pose_noise(torch.tensor([[1.0, 0.1, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]))
    ekf.add_pose_noise(torch.zeros(3, 3))  # semi-definite: no inflation is allowed


def test_validate_false_skips_the_checks() -> None:
    """The flag for loops that have already validated: the same call now goes through (and poisons
    the state, which is why the checks are on by default)."""
    ekf = _ekf(validate=False)
    z = torch.zeros(4, 2)
    z[0, 0] = INF
    ekf.update(z, PositionFix(), R)
    assert not bool(torch.isfinite(ekf.x[0]).all())
    BatchedEKF(torch.zeros(1, 3), -torch.eye(3), validate=False)


def test_check_covariance_matches_an_eigenvalue_reference_batched_and_per_item() -> None:
    gen = torch.Generator().manual_seed(0)
    for m in (1, 2, 3, 5):
        A = torch.randn(400, m, m, generator=gen, dtype=torch.float64)
        M = A @ A.mT - torch.rand(400, 1, 1, generator=gen, dtype=torch.float64) * m * torch.eye(m)
        want = np.linalg.eigvalsh(M.numpy()).min(-1) > 1e-9  # the NumPy reference
        got = []
        for b in range(400):
            try:
                check_covariance(M[b], "M")
                got.append(True)
            except ValueError:
                got.append(False)
        clear = np.abs(np.linalg.eigvalsh(M.numpy()).min(-1)) > 1e-6  # away from the boundary
        assert (np.array(got) == want)[clear].all(), m
        assert 0 < want.sum() < 400
        bad = int(np.nonzero(~np.array(got))[0][0])
        with pytest.raises(ValueError, match=f"trajectory {bad};"):
            check_covariance(M, "M")  # batched: names the first bad one of the per-item loop


def test_retrieval_refuses_non_finite_queries_naming_the_index() -> None:
    db = KeyframeDatabase(torch.eye(3), torch.zeros(3, 3))
    q = torch.tensor([[1.0, 0.0, 0.0], [0.0, NAN, 0.0]])
    with pytest.raises(ValueError, match="queries: query 1 holds NaN or inf"):
        db.search(q, 1)  # before: index 0 with similarity NaN
    with pytest.raises(ValueError, match="queries: query 1"):
        db.localize(q, k=1)


def test_wsn_refuses_non_finite_anchors_and_rssi_naming_the_index() -> None:
    anchors = torch.tensor([[0.0, 0.0], [NAN, 0.0], [1.0, 1.0]])
    with pytest.raises(ValueError, match=r"anchors_xy: anchor 1 has a non-finite position"):
        CentroidLocalizer(anchors)
    with pytest.raises(ValueError, match=r"anchors_xy: anchor 1"):
        centroid_localize(anchors, torch.tensor([[0.5]]), torch.tensor([[1]]), torch.tensor([[1.0]]),
                          window=1.0, threshold=1, min_anchors=1)
    loc = CentroidLocalizer(torch.tensor([[0.0, 0.0], [4.0, 0.0]]), window=1.0, threshold=1, weighting="rssi")
    t, a = torch.tensor([[0.5, 0.6]]), torch.tensor([[0, 1]])
    with pytest.raises(ValueError, match=r"rssi: non-finite value inf at robot 0, event 1"):
        loc.localize(t, a, torch.tensor([[1.0]]), rssi=torch.tensor([[-60.0, INF]]))
    fix = loc.localize(t, a, torch.tensor([[1.0]]), rssi=torch.tensor([[-60.0, NAN]]),
                       valid=torch.tensor([[True, False]]))  # an unreceived event, marked
    assert fix.xy[0, 0].tolist() == [0.0, 0.0]


def test_a_constant_R_is_checked_once_but_an_in_place_change_is_seen() -> None:
    ekf = _ekf()
    Rc = R.clone()
    ekf.update(torch.zeros(4, 2), PositionFix(), Rc)
    Rc[0, 0] = -1.0  # in place: the version counter moves, so the cached check is void
    with pytest.raises(ValueError, match="R: not positive definite"):
        ekf.update(torch.zeros(4, 2), PositionFix(), Rc)
