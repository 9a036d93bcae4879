"""The batched EKF split over 1-3 gloo processes by trajectory (7 trajectories: uneven blocks,
seeded random drops) gathers to one process's run_filter."""

from __future__ import annotations

import pytest
import torch
from distributed_jobs import filter_inputs, inputs, launch, motion

from ssavlad_torch.distributed.ekf import run_filter_sharded
from ssavlad_torch.fusion import Perturbation, run_filter


@pytest.fixture(scope="module")
def runs(corridor_dir):
    return launch(*inputs(str(corridor_dir)))


@pytest.mark.parametrize("world", [1, 2, 3])
def test_distributed_ekf_equals_one_process(runs, world) -> None:
    grid, streams, x0, perturb = filter_inputs()
    P0 = torch.diag(torch.tensor([1e-4, 1e-4, 1e-4], dtype=torch.float64))
    ref = run_filter(grid, motion(), x0, P0, streams, perturb=perturb, record_cov=True)
    assert 0 < int(ref.counts["fix"]["dropped"].sum()) < int(ref.counts["fix"]["events"].sum())
    for out in runs[world]:
        e = out["ekf"]
        torch.testing.assert_close(e["x"], ref.x, rtol=1e-12, atol=1e-12, equal_nan=True)
        torch.testing.assert_close(e["P"], ref.P, rtol=1e-12, atol=1e-12, equal_nan=True)
        torch.testing.assert_close(e["nis"], ref.nis["fix"], rtol=1e-12, atol=1e-12, equal_nan=True)
        assert torch.equal(e["accepted"], ref.accepted["fix"])
        got, want = ({k: v.tolist() for k, v in c.items()} for c in (e["counts"], ref.counts["fix"]))
        assert got == want


def test_distributed_ekf_refuses_unseeded_random_perturbations() -> None:
    grid, streams, x0, _ = filter_inputs()
    with pytest.raises(ValueError, match=r"perturb\['fix'\].*seed"):
        run_filter_sharded(grid, motion(), x0, torch.eye(3) * 1e-4, streams,
                           perturb={"fix": Perturbation(drop_rate=0.2)})
