"""The fleet calibration of MRCLAM's commanded odometry (evaluation/mrclam_odometry.py, the config's
``odometry`` section, ``ssavlad mrclam calibrate-odometry``; issue 13, stage 6)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from ssavlad_torch.cli import main
from ssavlad_torch.config import ConfigError, load_config
from ssavlad_torch.datasets.mrclam import load_mrclam
from ssavlad_torch.datasets.types import Dataset, Odometry, PoseTrack, RobotLog
from ssavlad_torch.evaluation.mrclam import (
    MrclamConfig,
    OdometryConfig,
    filter_robots,
    prepare_mrclam,
    robot_starts,
    run_variant,
)
from ssavlad_torch.evaluation.mrclam_odometry import fit_odometry_calibration
from ssavlad_torch.evaluation.mrclam_tune import subset_dataset
from ssavlad_torch.fusion import make_grid

REPO = Path(__file__).resolve().parents[1]
TRUE = (0.93, 0.96, -0.01)  # the simulated robots' (s_v, s_w, b_w): what they do with a command


def _robot(name: str, seed: int, seconds: float = 900.0, rate: float = 50.0) -> RobotLog:
    """Piecewise-constant commands (a fifth of the segments stand still), the true motion they give
    with :data:`TRUE` (exact arcs per message, the bias only while a motion is commanded), and a
    Vicon track of that motion (1 mm, 1 mrad noise)."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, seconds, 1.0 / rate)
    seg = np.cumsum(rng.uniform(1.0, 3.0, size=len(t)))
    k = np.searchsorted(seg, t)
    still = rng.random(len(seg)) < 0.2
    v = np.where(still[k], 0.0, rng.uniform(0.05, 0.3, len(seg))[k])
    w = np.where(still[k], 0.0, rng.uniform(-0.2, 0.2, len(seg))[k])
    moving = (v != 0) | (w != 0)
    vt, wt = TRUE[0] * v, np.where(moving, TRUE[1] * w + TRUE[2], 0.0)
    dt = np.diff(t, append=t[-1])
    th = np.concatenate([[0.0], np.cumsum(wt * dt)[:-1]])
    dth = wt * dt
    chord = vt * dt * np.sinc(dth / (2 * np.pi))  # np.sinc(x) = sin(pi x) / (pi x)
    x = np.concatenate([[0.0], np.cumsum(chord * np.cos(th + dth / 2))[:-1]])
    y = np.concatenate([[0.0], np.cumsum(chord * np.sin(th + dth / 2))[:-1]])
    gt = PoseTrack(t, x + rng.normal(0, 1e-3, len(t)), y + rng.normal(0, 1e-3, len(t)),
                   np.angle(np.exp(1j * (th + rng.normal(0, 1e-3, len(t))))))
    return RobotLog(name=name, odometry=Odometry(t, v, w), ground_truth=gt)


def test_fit_recovers_known_scale_and_bias_pooled_and_skips_robots_without_truth() -> None:
    no_truth = RobotLog(name="Robot3", odometry=_robot("r", 2).odometry)
    robots = [_robot("Robot1", 0), _robot("Robot2", 1), no_truth]
    cal = fit_odometry_calibration(Dataset(name="sim", root=Path("."), robots=robots))
    assert cal.robots == ["Robot1", "Robot2"] and cal.skipped == ["Robot3"]
    np.testing.assert_allclose([cal.v_scale, cal.omega_scale, cal.omega_bias], TRUE, rtol=0.01)
    assert cal.residual_std_after < 0.3 * cal.residual_std_before  # the fit explains the heading drift
    assert cal.moving_windows < cal.windows
    with pytest.raises(ValueError, match="sim: no robot has odometry and ground truth"):
        fit_odometry_calibration(Dataset(name="sim", root=Path("."), robots=robots[2:]))


def test_bias_only_on_messages_that_command_a_motion() -> None:
    od = Odometry(np.arange(4.0), np.array([0.0, 0.2, 0.0, 0.0]), np.array([0.0, 0.0, 0.1, 0.0]))
    out = OdometryConfig(v_scale=0.9, omega_scale=0.8, omega_bias=-0.01).apply(od)
    np.testing.assert_array_equal(out.v, [0.0, 0.9 * 0.2, 0.0, 0.0])
    np.testing.assert_array_equal(out.omega, [0.0, -0.01, 0.8 * 0.1 - 0.01, 0.0])  # stand-still: untouched
    assert OdometryConfig(1.0, 1.0, 0.0).apply(od) is od


@pytest.fixture(scope="module")
def part6(mrclam_dir: Path) -> Dataset:
    return subset_dataset(load_mrclam(mrclam_dir), ["Robot1", "Robot2"], (0.0, 0.1))


def test_config_equals_hand_scaled_odometry_in_the_filter_inputs(part6: Dataset) -> None:
    c = OdometryConfig(v_scale=0.95, omega_scale=0.9, omega_bias=-0.003)
    plain = dataclasses.replace(MrclamConfig(), odometry=OdometryConfig(1.0, 1.0, 0.0))
    got = prepare_mrclam(part6, dataclasses.replace(MrclamConfig(), odometry=c))
    hand = []
    for r in part6.robots:  # the reference: each message scaled by hand
        v, w = r.odometry.v.copy(), r.odometry.omega.copy()
        for i in range(len(v)):
            if v[i] != 0 or w[i] != 0:
                v[i], w[i] = 0.95 * v[i], 0.9 * w[i] - 0.003
        hand.append(dataclasses.replace(r, odometry=Odometry(r.odometry.t, v, w)))
    ref = prepare_mrclam(dataclasses.replace(part6, robots=hand), plain)
    torch.testing.assert_close(got.grid.u, ref.grid.u, rtol=0, atol=1e-15)
    dr_got, dr_ref = (run_variant(s, "dead_reckoning")[0] for s in (got, ref))
    torch.testing.assert_close(dr_got, dr_ref, rtol=0, atol=1e-12)
    assert not torch.equal(got.grid.u, prepare_mrclam(part6, plain).grid.u)


def test_uncalibrated_config_gives_the_grid_of_before_bit_for_bit(part6: Dataset) -> None:
    cfg = load_config(MrclamConfig, REPO / "configs" / "mrclam_odometry_uncalibrated.yaml")
    assert cfg.odometry.is_identity() and not MrclamConfig().odometry.is_identity()
    assert dataclasses.replace(cfg, odometry=MrclamConfig().odometry) == MrclamConfig()
    got = prepare_mrclam(part6, cfg).grid
    robots = filter_robots(part6)
    g = cfg.grid
    before = make_grid([r.odometry for r in robots], dt=g.dt, wheel_base=0.26, t_start=robot_starts(robots),
                       max_hold=g.max_hold, stamp=g.odometry_stamp)  # the grid as built before the section
    assert torch.equal(got.u, before.u) and torch.equal(got.valid, before.valid)
    torch.testing.assert_close(got.t, before.t, rtol=0, atol=0, equal_nan=True)


@pytest.mark.parametrize("key,value,why", [("v_scale", 0, "> 0"), ("omega_scale", -1.0, "> 0"),
                                           ("omega_bias", float("nan"), "finite"),
                                           ("v_scale", "x", "a number")])
def test_bad_values_name_the_key(key: str, value, why: str) -> None:
    with pytest.raises(ConfigError, match=rf"odometry\.{key}: expected .*{why}"):
        load_config(MrclamConfig, data={"odometry": {key: value}})


def test_cli_yaml_round_trips_through_config(part6: Dataset, mrclam_dir: Path, tmp_path: Path,
                                             capsys) -> None:
    out = tmp_path / "odometry.yaml"
    assert main(["mrclam", "calibrate-odometry", str(mrclam_dir), "--robots", "Robot1,Robot2",
                 "--time-fraction", "0,0.1", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    want = fit_odometry_calibration(part6).config(digits=4)
    assert f"v_scale {want.v_scale:.4g}  omega_scale {want.omega_scale:.4g}" in printed
    assert "heading residual std per window" in printed
    cfg = load_config(MrclamConfig, out)
    assert cfg.odometry == want and not want.is_identity()
    assert dataclasses.replace(cfg, odometry=OdometryConfig()) == MrclamConfig()
