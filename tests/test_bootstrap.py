"""The bootstrap intervals (evaluation/bootstrap.py) against plain loops, and the sweep's interval rows."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ssavlad_torch.evaluation.bootstrap import BootstrapPlan, across_worlds, interval, paired_interval
from ssavlad_torch.evaluation.kind_world_intervals import interval_rows
from ssavlad_torch.evaluation.sweep_config import sweep_config_from_dict
from ssavlad_torch.evaluation.vision import Variant


def test_replicates_equal_a_plain_loop_over_seeds_blocks_and_steps() -> None:
    rng = np.random.default_rng(0)
    x = rng.random((3, 37))
    plan = BootstrapPlan(3, 37, n_boot=20, block=5, seed=1)
    got = plan.replicates(x, "std")
    for b in range(20):
        per_seed = []
        for j in range(3):
            s = plan.seed_idx[b, j]
            steps = []
            for start in plan.starts[b, j]:  # circular blocks of 5, cut to 37 steps
                steps += [(start + o) % 37 for o in range(5)]
            per_seed.append(np.std(x[s, steps[:37]], ddof=1))
        assert got[b] == pytest.approx(np.mean(per_seed), rel=1e-12)


def test_intervals_cover_the_truth_and_pair_the_draws() -> None:
    rng = np.random.default_rng(3)
    # AR(1) errors: correlated over ~10 steps, mean 1.0
    e = np.empty((3, 2000))
    e[:, 0] = 0.0
    for t in range(1, 2000):
        e[:, t] = 0.9 * e[:, t - 1] + rng.normal(0, 0.1, 3)
    e += 1.0
    v, lo, hi = interval(list(e), "mean", block=50)
    assert lo < 1.0 < hi and lo < v < hi
    d, dlo, dhi = paired_interval(list(e + 0.05), list(e), "mean", block=50)
    assert d == pytest.approx(0.05) and dlo == pytest.approx(0.05) and dhi == pytest.approx(0.05)
    m, wlo, whi = across_worlds([0.1, 0.3, 0.2, 0.4])
    assert m == pytest.approx(0.25) and 0.1 <= wlo < m < whi <= 0.4
    assert math.isnan(across_worlds([])[0])


def test_sweep_interval_rows_name_their_group_and_pair_fused_with_each_source() -> None:
    world = {"name": "w", "kind": "world", "config": "x.yaml"}
    cfg = sweep_config_from_dict({"name": "t", "datasets": [world], "methods": ["VLAD"], "ks": [8],
                                  "seeds": [0, 1], "report": {"bootstrap": 200, "bootstrap_block": 10}})
    rng = np.random.default_rng(0)
    wsn = rng.random(300)
    base = {"WSN-only": wsn, "odometry-only": wsn + 0.5, "feat:WSN-only": rng.random(6)}
    units = [{f"VLAD|fused|K8|seed{s}": wsn - 0.1, f"VLAD|vision-only|K8|seed{s}": wsn + 0.2,
              f"feat:VLAD|fused|K8|seed{s}": rng.random(6)} for s in (0, 1)]
    rows = interval_rows("w", cfg, [Variant("VLAD")], 1024, base, units)
    got = {(r.method, r.scenario, r.metric): r.value for r in rows}
    assert all(r.seed == -1 for r in rows) and {r.dim for r in rows if r.scenario == "fused"} == {1024}
    # fused is the WSN errors minus 0.1 m at every step: the paired interval is exactly -0.1
    assert got[("VLAD", "fused", "pos_mean_minus_wsn_ci95_lo")] == pytest.approx(-0.1)
    assert got[("VLAD", "fused", "pos_mean_minus_wsn_ci95_hi")] == pytest.approx(-0.1)
    assert got[("VLAD", "fused", "pos_mean_minus_vision_ci95_hi")] == pytest.approx(-0.3)
    lo, hi = got[("WSN-only", "-", "pos_mean_ci95_lo")], got[("WSN-only", "-", "pos_mean_ci95_hi")]
    assert lo < wsn.mean() < hi
    assert ("VLAD", "fused", "feat_std_ci95_lo") in got and ("WSN-only", "-", "feat_std_ci95_hi") in got
    off = sweep_config_from_dict({**cfg.to_dict(), "report": {"bootstrap": 0}})
    assert interval_rows("w", off, [Variant("VLAD")], 1024, base, units) == []
