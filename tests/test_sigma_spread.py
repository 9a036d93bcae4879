"""The "spread" sigma rule (encoders/sigma_spread.py) against a loop, and in the Corridor sweep: its sigma
comes from the map's descriptors alone (changing every query image leaves it unchanged)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from corridor_subset import small_corridor

from ssavlad_torch.cli import main as cli_main
from ssavlad_torch.codebook import Codebook
from ssavlad_torch.encoders import mean_perplexity, spread_sigma_scale, weight_perplexity
from ssavlad_torch.evaluation.results import read_rows


def ref_mean_perplexity(x: np.ndarray, C: np.ndarray, radii: np.ndarray, sigma: float) -> float:
    """Eqs. 2-4 and exp(entropy), one descriptor and one center at a time."""
    pps = []
    for xn in x:
        d = np.array([np.sqrt(((xn - c) ** 2).sum()) for c in C])
        # the point that set a radius (Eq. 1) lies on its sphere: a relative slack keeps it inside
        w = np.where(d <= radii * (1 + 1e-9), np.exp(-(d**2 - d.min() ** 2) / (2 * sigma**2)), 0.0)
        if w.sum() == 0:
            continue  # inside no hypersphere: left out
        w = w / w.sum()
        pps.append(np.exp(-sum(v * np.log(v) for v in w if v > 0)))
    return float(np.mean(pps))


@pytest.fixture(scope="module")
def toy() -> tuple[torch.Tensor, Codebook]:
    g = torch.Generator().manual_seed(5)
    C = torch.randn(10, 6, generator=g, dtype=torch.float64) * 1.5
    x = C[torch.randint(0, 10, (600,), generator=g)] + torch.randn(600, 6, generator=g, dtype=torch.float64)
    return x, Codebook(C).fit_stats(x[:400])  # the last 200 may lie outside every sphere


def test_perplexity_matches_the_loop(toy) -> None:
    x, cb = toy
    sig = [0.3, 1.0, 3.0]
    got = mean_perplexity(x, cb, sig)
    ref = [ref_mean_perplexity(x.numpy(), cb.centers.numpy(), cb.radii.numpy(), s) for s in sig]
    torch.testing.assert_close(got, torch.tensor(ref, dtype=torch.float64), rtol=1e-10, atol=0)
    assert got[0] < got[1] < got[2]  # grows with sigma
    w = torch.tensor([[[0.25, 0.25, 0.25, 0.25], [0.7, 0.3, 0.0, 0.0]]], dtype=torch.float64)
    torch.testing.assert_close(weight_perplexity(w)[0, 0], torch.tensor(4.0, dtype=torch.float64))


def test_spread_rule_hits_its_target_and_names_bad_targets(toy) -> None:
    x, cb = toy
    med = cb.stats["nn_dist_median"]
    s2, pp2 = spread_sigma_scale(cb, x, 1.5)
    s3, pp3 = spread_sigma_scale(cb, x, 2.0)
    assert pp2 == pytest.approx(1.5, abs=1e-6) and pp3 == pytest.approx(2.0, abs=1e-6) and s2 < s3
    ref = ref_mean_perplexity(x.numpy(), cb.centers.numpy(), cb.radii.numpy(), s3 * med)
    assert ref == pytest.approx(2.0, abs=1e-6)
    s_sub, _ = spread_sigma_scale(cb, x, 2.0, sample=300, seed=1)  # a subsample: close, not equal
    assert s_sub != s3 and s_sub == pytest.approx(s3, rel=0.2)
    with pytest.raises(ValueError, match=r"target 50 is outside the mean perplexity \[1"):
        spread_sigma_scale(cb, x, 50.0)
    with pytest.raises(ValueError, match="expected a number of centers >= 1, got 0.5"):
        spread_sigma_scale(cb, x, 0.5)
    with pytest.raises(ValueError, match=r"descriptors: expected shape \(N, D=6\)"):
        spread_sigma_scale(cb, x[:, :5], 2.0)



def test_corridor_spread_rule_reads_the_map_only(corridor_dir: Path, tmp_path: Path) -> None:
    picks, heads = [], []
    for flip in (False, True):
        root = small_corridor(corridor_dir, tmp_path / f"c{flip}", flip_queries=flip)
        cfg = {"name": "c", "datasets": [{"name": "corridor", "kind": "corridor", "path": str(root)}],
               "ks": [4], "methods": ["VLAD", "SSA-VLAD"], "sigma_scales": [0.25], "seeds": [0],
               "cache_dir": str(tmp_path / f"cache{flip}"),
               "encoder": {"sigma_rule": "spread", "sigma_spread": 2.0}}
        p = tmp_path / f"c{flip}.yaml"
        p.write_text(yaml.safe_dump(cfg))
        out = tmp_path / f"run{flip}"
        assert cli_main(["eval", "--config", str(p), "--out", str(out), "--no-progress"]) == 0
        rows = read_rows(out / "results.csv")
        (pick,) = [r.value for r in rows if r.metric == "sigma_spread_factor"]
        (pp,) = [r.value for r in rows if r.metric == "sigma_spread_centers_count"]
        assert pp == pytest.approx(2.0, abs=1e-6)
        head = {r.metric: r.value for r in rows if r.scenario == "retrieval-sigma-spread"}
        assert {r.sigma for r in rows if r.scenario == "retrieval-sigma-spread"} == {pick}
        assert "recall@1" in head and 0.0 <= head["recall@1"] <= 1.0
        assert "| SSA-VLAD (sigma by the spread rule: " in (out / "table1.md").read_text()
        picks.append(pick)
        heads.append(head["recall@1"])
    assert picks[0] == picks[1]  # the queries changed, the rule's sigma did not


def test_corridor_spread_target_out_of_reach_is_one_line(corridor_dir: Path, tmp_path: Path, capsys) -> None:
    root = small_corridor(corridor_dir, tmp_path / "c")
    cfg = {"name": "c", "datasets": [{"name": "corridor", "kind": "corridor", "path": str(root)}],
           "ks": [4], "methods": ["SSA-VLAD"], "seeds": [0], "cache_dir": str(tmp_path / "cache"),
           "encoder": {"sigma_rule": "spread", "sigma_spread": 50.0}}   # 4 centers: at most 4
    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump(cfg))
    assert cli_main(["eval", "--config", str(p), "--out", str(tmp_path / "run"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "encoder.sigma_spread (K = 4, seed 0): " in err[0] and "target 50" in err[0], err
