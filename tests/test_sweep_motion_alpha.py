"""The sweep's motion config carries DiffDrive's velocity-model alphas (``filter.motion.alpha``,
set through the one config loader / ``--set``): a sweep filter run with alphas equals a direct
filter run with the same DiffDrive, and zero alphas keep the old (Eq. 19 only) results bit for bit."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from ssavlad_torch.config import ConfigError, apply_overrides
from ssavlad_torch.evaluation.kind_world import prepare_world
from ssavlad_torch.evaluation.kind_world_filter import filter_units
from ssavlad_torch.evaluation.report import BASELINES
from ssavlad_torch.evaluation.sweep_config import sweep_config_from_dict
from ssavlad_torch.fusion import Reacquire, run_filter
from ssavlad_torch.motion import DiffDrive
from ssavlad_torch.sim import ensure_world

WORLD = {  # test_sweep.py's tiny world, with a second query traversal: the filter stage is tested
    "name": "alphas",
    "seed": 3,
    "floorplan": {"size": [8.0, 5.0], "walls": [{"start": [4, 0], "end": [4, 5], "doors": [[2.5, 1.2]]}]},
    "textures": {"texels_per_m": 60},
    "posters": {"count": 3},
    "camera": {"width": 96, "height": 72},
    "robot": {"camera_rate_hz": 0.5,
              "odometry_noise": {"k_s": 5e-4, "k_s_theta": 2e-4, "k_theta_theta": 1e-3}},
    "route": [[1.0, 2.5], [3.0, 2.5], [5.5, 2.5], [6.5, 3.8], [6.5, 1.2], [5.5, 2.5], [1.5, 2.5]],
    "queries": [{"gain": 0.8, "lateral_offset": 0.2}, {"gain": 1.1, "lateral_offset": -0.1}],
    "calibration": [{"gain": 0.9, "lateral_offset": -0.15}],
    "train": {"count": 4},
    "wsn": {"spacing": 3.0},
}
ALPHA = (0.02, 0.001, 0.05, 0.02)


class _Timer:
    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    def add(self, key: str, t0: float) -> None:
        self.seconds[key] = self.seconds.get(key, 0.0) + time.perf_counter() - t0


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    import yaml

    root = tmp_path_factory.mktemp("alphas")
    (root / "world.yaml").write_text(yaml.safe_dump(WORLD))
    return root, ensure_world(root / "world.yaml", root / "world", progress=False)


def _cfg(*overrides: str):
    base = {"name": "alphas", "datasets": [{"name": "alphas", "kind": "world", "config": "world.yaml"}],
            "ks": [8], "seeds": [0], "filter": {"dt": 0.2}}
    return sweep_config_from_dict(apply_overrides(base, list(overrides)))


def _sweep_baselines(world, cfg):
    """The sweep's own filter stage for the baselines: prepare_world, then filter_units."""
    root, ds = world
    ctx = prepare_world(ds, cfg, root / "cache", False, _Timer(), cfg.codebook.train_on)
    _, (rows, samples) = filter_units(ctx, cfg, "alphas", {}, baselines=True)
    return ctx, rows, samples


def _eq19(world, cfg) -> dict[str, float]:
    """The sweep's Eq. 19 noise: the world's constants times ``noise_scale``."""
    noise = world[1].meta["noise"]["odometry"]["eq19"]
    return {k: v * cfg.filter.motion.noise_scale for k, v in noise.items()}


def _direct(ctx, cfg, motion: DiffDrive, method: str) -> np.ndarray:
    """A plain run_filter call with ``motion``: the landmarks (and for WSN-only the WSN fixes)."""
    streams = ([ctx.wsn] if method == "WSN-only" else []) + [ctx.landmarks]
    f = cfg.filter
    res = run_filter(ctx.grid, motion, ctx.x0, ctx.P0, streams, num_landmarks=len(ctx.landmark_xy),
                     reacquire=Reacquire(after=f.reacquire_after) if f.reacquire_after else None,
                     record_cov=False)
    est = res.x[..., :2].cpu()
    return np.concatenate([(est[r] - ctx.truth[r, :, :2]).norm(dim=-1)[ctx.truth_valid[r]].numpy()
                           for r in range(len(ctx.queries))])


def test_sweep_alphas_equal_a_direct_filter_with_the_same_diffdrive(world) -> None:
    cfg = _cfg("filter.motion.alpha=[0.02, 0.001, 0.05, 0.02]")
    assert cfg.filter.motion.alpha == ALPHA
    ctx, _, samples = _sweep_baselines(world, cfg)
    direct = DiffDrive(ctx.motion.wheel_base, **_eq19(world, cfg), alpha=ALPHA)
    _, _, plain = _sweep_baselines(world, _cfg())
    for m in BASELINES:
        want = _direct(ctx, cfg, direct, m)
        np.testing.assert_allclose(samples[m], want, rtol=0, atol=1e-9, err_msg=m)
        assert np.abs(samples[m] - plain[m]).max() > 1e-6, f"{m}: the alphas change nothing"


def test_zero_alphas_keep_the_old_results_exactly(world) -> None:
    """Zero alphas (the default, or set explicitly) give the sweep's filter rows of the model it
    built before alphas existed, ``DiffDrive(wheel_base, **eq19)``, bit for bit."""
    cfg0 = _cfg()
    ctx, rows0, samples0 = _sweep_baselines(world, cfg0)
    _, rows1, samples1 = _sweep_baselines(world, _cfg("filter.motion.alpha=[0, 0, 0, 0]"))
    old = dataclasses.replace(ctx, motion=DiffDrive(ctx.motion.wheel_base, **_eq19(world, cfg0)))
    _, (rows_old, samples_old) = filter_units(old, cfg0, "alphas", {}, baselines=True)
    key = lambda rows: [(r.method, r.metric, r.value) for r in rows]  # noqa: E731
    assert key(rows0) == key(rows1) == key(rows_old)
    for m in BASELINES:
        assert np.array_equal(samples0[m], samples1[m]) and np.array_equal(samples0[m], samples_old[m]), m


@pytest.mark.parametrize("override, match", [
    ("filter.motion.alpha=[0.1, 0.1, 0.1]", "filter.motion.alpha: expected 4 values"),
    ("filter.motion.alpha=[0.1, -0.1, 0.1, 0.1]", "filter.motion: alpha: expected four finite values >= 0"),
    ("filter.motion.noise={alpha: 0.1}", "filter.motion: noise: 'alpha' .* set motion.alpha"),
])
def test_bad_alphas_name_the_key(override: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        _cfg(override)
