"""MRCLAM noise tuning (evaluation/mrclam_tune.py, ``ssavlad mrclam tune``) on simulated runs of
known noise."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from ssavlad_torch.cli import main
from ssavlad_torch.config import load_config
from ssavlad_torch.datasets.mrclam import load_mrclam
from ssavlad_torch.evaluation.mrclam import MrclamConfig, OdometryConfig, prepare_mrclam
from ssavlad_torch.evaluation.mrclam_tune import (
    PARAMETERS,
    RowwiseDiffDrive,
    _design,
    _model_steps,
    _quadratic_terms,
    _trust_region_step,
    apply_values,
    default_params,
    evaluate_settings,
    subset_dataset,
    tune_mrclam,
)
from ssavlad_torch.motion import DiffDrive
from ssavlad_torch.sim.mrclam_like import simulate_mrclam, write_mrclam

TRUTH = {"k_xy": 1e-3, "k_s_theta": 5e-3, "k_theta_theta": 1e-3, "sigma_range": 0.05,
         "sigma_range_per_m": 0.03, "sigma_bearing": 0.02}


# Motion noise large enough to show between sightings (every 0.5 s), as the recovery runs need.
RECOVER = {"k_xy": 1e-2, "k_s_theta": 1e-2, "k_theta_theta": 5e-3, "sigma_range": 0.02,
           "sigma_range_per_m": 0.01, "sigma_bearing": 0.01}


def _cfg_recover(values: dict[str, float]) -> MrclamConfig:
    cfg = _cfg(values)
    return dataclasses.replace(cfg, reacquire=dataclasses.replace(cfg.reacquire, enabled=False))


def _cfg(values: dict[str, float]) -> MrclamConfig:
    """The filter with the simulation's own noise model: Eq. 19 and these values, no alphas, and the
    commands as given (the simulated robots follow them; Dataset6's calibration is not theirs)."""
    cfg = apply_values(MrclamConfig(), {**{f"alpha{i}": 0.0 for i in range(1, 5)}, **values})
    return dataclasses.replace(cfg, grid=dataclasses.replace(cfg.grid, dt=0.1),
                               odometry=OdometryConfig(1.0, 1.0, 0.0))


def test_rowwise_diffdrive_equals_one_model_per_row() -> None:
    gen = torch.Generator().manual_seed(0)
    ks = torch.tensor([[1e-3, 2e-3], [3e-3, 1e-4], [5e-3, 0.0], [1e-3, 4e-3]], dtype=torch.float64)
    rows = RowwiseDiffDrive(0.3, *ks)
    x = torch.randn(2, 3, generator=gen, dtype=torch.float64)
    u = 0.1 * torch.rand(2, 4, 2, generator=gen, dtype=torch.float64)
    _, _, Qc = rows.propagate(x, u)  # (B W) rows inside, trajectory-major
    for b in range(2):
        one = DiffDrive(0.3, k_x=float(ks[0, b]), k_y=float(ks[1, b]), k_s_theta=float(ks[2, b]),
                        k_theta_theta=float(ks[3, b]))
        torch.testing.assert_close(rows.noise(x, u[:, 0])[b], one.noise(x[b:b + 1], u[b:b + 1, 0])[0],
                                   rtol=1e-14, atol=0)
        torch.testing.assert_close(Qc[b], one.propagate(x[b:b + 1], u[b:b + 1])[2][0], rtol=1e-13, atol=0)


def test_settings_batched_equal_one_by_one_and_truth_scores_best() -> None:
    """C settings in one batched run score as each alone; the true noise has a lower NLL than
    settings with one parameter off by a factor 2 either way."""
    ds = simulate_mrclam(TRUTH, robots=2, steps=300, seed=1)
    setup = prepare_mrclam(ds, _cfg(TRUTH))
    off = [{**TRUTH, "sigma_bearing": TRUTH["sigma_bearing"] * 2},
           {**TRUTH, "k_s_theta": TRUTH["k_s_theta"] / 2}, {**TRUTH, "sigma_range": TRUTH["sigma_range"] * 2}]
    batched = evaluate_settings(setup, [TRUTH, *off])
    alone = evaluate_settings(setup, [off[0]])
    for k in ("nll", "rmse"):
        torch.testing.assert_close(batched[k][1:2], alone[k], rtol=1e-10, atol=0)
    nll = batched["nll"]
    assert bool((nll[0] < nll[1:]).all()), nll.tolist()
    assert 0 < float(batched["rmse"][0]) < 0.5


def test_design_centre_axial_then_sobol_down_to_the_smallest_allowed_size() -> None:
    """The design of a round: the centre, the 2 p axial points, then Sobol points in [-1, 1]^p; with
    ``candidates = 1 + 2 p`` (the smallest ``tune_mrclam`` accepts) no Sobol points at all."""
    from ssavlad_torch.evaluation.mrclam_tune import _design

    d = _design(2, 9, seed=0)
    assert d.shape == (9, 2) and np.array_equal(d[:5], [[0, 0], [1, 0], [0, 1], [-1, 0], [0, -1]])
    assert np.abs(d[5:]).max() <= 1 and len(np.unique(d[5:], axis=0)) == 4
    assert np.array_equal(_design(2, 5, seed=0), d[:5])


def test_subset_dataset_by_robot_and_time() -> None:
    ds = simulate_mrclam(TRUTH, robots=3, steps=100, seed=2)
    sub = subset_dataset(ds, ["Robot3", "Robot1"], (0.5, 1.0))
    assert [r.name for r in sub.robots] == ["Robot3", "Robot1"]
    r = sub.robots[1]
    t0, t1 = ds.robots[0].odometry.t[[0, -1]]
    assert r.odometry.t[0] >= t0 + 0.5 * (t1 - t0) and r.odometry.t[-1] == t1
    assert (r.sightings.t >= r.odometry.t[0]).all() and len(r.sightings) < len(ds.robots[0].sightings)
    with pytest.raises(KeyError, match="Robot9"):
        subset_dataset(ds, ["Robot9"])
    with pytest.raises(ValueError, match="time_fraction"):
        subset_dataset(ds, None, (0.6, 0.2))


def test_write_mrclam_more_robots_than_mrclam_round_trips(tmp_path: Path) -> None:
    """8 robots: robot subjects skip the landmarks' numbers (6-14), so barcodes stay unique and
    load_mrclam reads back every robot's sightings of the right landmarks."""
    ds = simulate_mrclam(TRUTH, robots=8, steps=60, seed=4)
    back = load_mrclam(write_mrclam(ds, tmp_path / "sim"))
    assert [r.name for r in back.robots] == [r.name for r in ds.robots]
    np.testing.assert_array_equal(back.landmarks.ids, ds.landmarks.ids)
    for a, b in zip(ds.robots, back.robots):
        np.testing.assert_array_equal(b.sightings.landmark, a.sightings.landmark)
        np.testing.assert_allclose(b.sightings.range, a.sightings.range, atol=1e-9)


def test_tune_cli_errors_are_one_line(tmp_path: Path, capsys) -> None:
    folder = write_mrclam(simulate_mrclam(TRUTH, robots=1, steps=50), tmp_path / "sim")
    assert main(["mrclam", "tune", str(folder)]) == 2
    assert "tune: give --out" in capsys.readouterr().err
    assert main(["mrclam", "tune", str(folder), "--out", str(tmp_path / "t.yaml"), "--params", "k_z"]) == 2
    assert "--params: unknown ['k_z']" in capsys.readouterr().err


def test_trust_region_step_against_sampling_the_ball() -> None:
    """The ball-constrained minimum of a quadratic model: no point of a dense sample of the ball is
    lower, for a convex model (interior and boundary minimum) and an indefinite one."""
    rng = np.random.default_rng(0)
    ang = np.linspace(0, 2 * np.pi, 20001)
    circle = np.stack([np.cos(ang), np.sin(ang)], 1)
    for A, g, radius in [(np.array([[2.0, 0.9], [0.9, 0.5]]), np.array([1.0, -0.3]), 5.0),
                         (np.array([[2.0, 0.9], [0.9, 0.5]]), np.array([1.0, -0.3]), 0.2),
                         (np.array([[1.0, 0.0], [0.0, -0.5]]), np.array([0.2, 0.1]), 0.7),
                         (np.diag([1e-6, 1.0]), np.array([1e-3, 1.0]), 0.3)]:  # ill-conditioned
        x = _trust_region_step(g, A, radius)
        pts = np.concatenate([circle * radius * rng.uniform(0, 1, (len(circle), 1)) ** 0.5, circle * radius])
        model = pts @ g + 0.5 * np.einsum("ni,ij,nj->n", pts, A, pts)
        assert np.linalg.norm(x) <= radius * (1 + 1e-9)
        assert x @ g + 0.5 * x @ A @ x <= model.min() + 1e-9, (A, g, radius)


def test_model_steps_find_the_minimum_of_a_quadratic() -> None:
    """On scores that are a quadratic in log space, the fitted model's proposals walk the
    trust-region path toward its minimum, the widest one reaching it."""
    rng = np.random.default_rng(1)
    M = rng.normal(size=(4, 4))
    A, x_min = M @ M.T + 0.5 * np.eye(4), np.array([0.3, -0.2, 0.1, 0.25])
    centre = np.zeros(4)
    logs = centre + 0.15 * _design(4, 40, seed=0)
    scores = 0.5 * np.einsum("ni,ij,nj->n", logs - x_min, A, logs - x_min) + 2.0
    steps = _model_steps(logs, scores, centre, radius=0.15)
    assert steps.shape == (6, 4) and _quadratic_terms(logs).shape == (40, 15)
    np.testing.assert_allclose(steps[-1], x_min, atol=1e-9)
    f = 0.5 * np.einsum("ni,ij,nj->n", steps - x_min, A, steps - x_min)
    assert (np.diff(f) <= 1e-12).all() and np.linalg.norm(steps[0]) == pytest.approx(0.075)
    assert _model_steps(logs, scores, centre, 0.15, most=2).shape == (2, 4)
    scores[5:] = np.nan  # too few finite scores for a quadratic: no proposals
    assert _model_steps(logs, scores, centre, 0.15).shape == (0, 4)


def test_search_reaches_a_setting_at_least_as_likely_as_the_truth() -> None:
    """From a start 2x off, the tuned noise is at least as likely as the true one, as the maximum
    of the likelihood must be (the search before the trust region stopped short of it on every
    simulated run tried: here 0.26 in log-likelihood below the truth after 8 rounds; now about 2
    above it after 6, of 952 sightings)."""
    ds = simulate_mrclam(RECOVER, robots=4, steps=600, every=5, seed=3)
    start = {k: v * (2.0 if i % 2 else 0.5) for i, (k, v) in enumerate(RECOVER.items())}
    res = tune_mrclam(ds, _cfg_recover(start), rounds=6)
    truth = float(evaluate_settings(prepare_mrclam(ds, _cfg_recover(start)), [RECOVER])["nll"][0])
    assert res.score <= truth < res.start_score, (res.score, truth, res.start_score)
    best = [h["best_score"] for h in res.history]
    assert best == sorted(best, reverse=True)


@pytest.mark.slow
def test_tune_command_recovers_simulated_noise_within_20_percent(tmp_path: Path) -> None:
    """``ssavlad mrclam tune`` on MRCLAM-format files of a simulated run (32 robots x 120 s) whose
    noise is known, starting from values off by 2x: every fitted parameter within 20%.

    The run is built so that every parameter is identified: ranges spread over 0-5 m (10-90 %:
    1.3-4.6 m; the constant and the per-metre range noise trade off when ranges span a narrow
    interval), straight stretches and turns alike (k_theta_theta is seen only in turns), and 32
    robots, because the likelihood's own maximum scatters by seed: on 16 robots seeds 0-3 put it
    up to 14 % off the truth (``eval/mrclam_tune_consistency.py``, docs/results.md), on 64 robots
    within 3.5 %. The search's 12 rounds reach that maximum.
    """
    ds = simulate_mrclam(RECOVER, robots=32, steps=1200, every=5, seed=0)
    folder = write_mrclam(ds, tmp_path / "sim")
    start = {k: v * (2.0 if i % 2 else 0.5) for i, (k, v) in enumerate(RECOVER.items())}
    args = ["mrclam", "tune", str(folder), "--out", str(tmp_path / "tuned.yaml"), "--rounds", "12",
            "--set", "grid.dt=0.1", "--set", "reacquire.enabled=false", "--set", "range_bearing.gate=0.99999"]
    args += [a for i in range(1, 5) for a in ("--set", f"motion.alpha{i}=0")]  # the simulation's Eq. 19
    args += ["--set", "odometry={v_scale: 1, omega_scale: 1, omega_bias: 0}"]  # its robots obey the commands
    for k, v in start.items():
        section, keys = PARAMETERS[k]
        args += [a for key in keys for a in ("--set", f"{section}.{key}={v}")]
    assert main(args) == 0
    cfg = load_config(MrclamConfig, tmp_path / "tuned.yaml")
    got = {k: getattr(getattr(cfg, section), keys[0]) for k, (section, keys) in PARAMETERS.items()}
    ratio = {k: got[k] / RECOVER[k] for k in RECOVER}
    assert cfg.motion.k_y == cfg.motion.k_x and cfg.grid.dt == 0.1
    assert all(abs(np.log(r)) < np.log(1.2) for r in ratio.values()), ratio


def test_default_params_are_the_terms_that_are_on() -> None:
    """Unless told, the tuner fits every noise term > 0 in the config: the velocity model's alphas
    and the constant range and bearing noise with the defaults, Eq. 19's terms with the old ones."""
    assert default_params(MrclamConfig()) == ["sigma_range", "sigma_bearing", "alpha1", "alpha2", "alpha3",
                                              "alpha4"]
    assert default_params(_cfg(TRUTH)) == list(TRUTH)
