"""table1.md's sections over several worlds: methods compared across worlds, and SSA-VLAD's rank
under each RNN-VLAD reading, recomputed here from hand-made rows."""

from __future__ import annotations

import math

import numpy as np

from ssavlad_torch.evaluation.report_worlds import across_worlds_section, rnn_readings_section
from ssavlad_torch.evaluation.results import Row

# world -> method -> (fused pos_std, fused pos_mean, recall@1_2m), in m
CELLS = {
    "w0": {"VLAD": (0.14, 0.20, 0.86), "RNN-VLAD": (0.13, 0.19, 0.93), "SSA-VLAD": (0.12, 0.21, 0.90),
           "RNN-VLAD r=2 decay=1": (0.11, 0.18, 0.95)},
    "w1": {"VLAD": (0.15, 0.22, 0.84), "RNN-VLAD": (0.16, 0.21, 0.91), "SSA-VLAD": (0.13, 0.23, 0.88),
           "RNN-VLAD r=2 decay=1": (0.12, 0.20, 0.94)},
}


def _rows() -> list[Row]:
    rows = []
    for w, per in CELLS.items():
        for seed in (0, 1):
            for m, (std, mean, rec) in per.items():
                sig = 0.25 if m == "SSA-VLAD" else math.nan
                for sc in ("fused", "vision-only"):
                    rows += [Row(w, m, sc, 8, 1024, sig, seed, "pos_std", std),
                             Row(w, m, sc, 8, 1024, sig, seed, "pos_mean", mean),
                             Row(w, m, sc, 8, 1024, sig, seed, "feat_std", 0.1)]
                rows.append(Row(w, m, "retrieval", 8, 1024, sig, seed, "recall@1_2m", rec))
            rows += [Row(w, "WSN-only", "-", 0, 0, math.nan, seed, k, 0.3) for k in ("pos_std", "pos_mean",
                                                                                     "feat_std")]
    return rows


def test_rank_of_ssa_vlad_under_each_reading() -> None:
    text = "\n".join(rnn_readings_section(_rows(), list(CELLS), ["VLAD", "RNN-VLAD", "SSA-VLAD"], 8, 0.25))
    default = next(ln for ln in text.splitlines() if ln.startswith("| RNN-VLAD (encoder"))
    hard = next(ln for ln in text.splitlines() if ln.startswith("| RNN-VLAD r=2 decay=1"))
    # default reading: std 14.5 vs SSA 12.5 (rank 1), mean 20.0 vs SSA 22.0 and VLAD 21.0 (rank 3),
    # recall 0.92 vs SSA 0.89, VLAD 0.85 (rank 2); SSA better in 2/0/0 worlds
    assert default.split(" | ")[1:] == ["14.5", "1", "20.0", "3", "0.920", "2", "2/0/0 of 2 |"]
    assert hard.split(" | ")[1:] == ["11.5", "2", "19.0", "3", "0.945", "2", "0/0/0 of 2 |"]


def test_methods_across_worlds_are_per_world_differences() -> None:
    lines = across_worlds_section(_rows(), list(CELLS), ["VLAD", "SSA-VLAD"], 8, 0.25)
    row = next(ln for ln in lines if ln.startswith("| VLAD - SSA-VLAD | fused"))
    d_std = np.mean([0.14 - 0.12, 0.15 - 0.13])
    assert row.split(" | ")[2].startswith(f"{100 * d_std:+.2f}")
    assert row.endswith("0/2 of 2 |")  # VLAD is lower by the std in 0 worlds, by the mean in 2
    fused = next(ln for ln in lines if ln.startswith("| SSA-VLAD-R - better single source"))
    assert fused.split(" | ")[2].startswith("+0.00")  # fused = vision only in these rows


def test_pairs_below_both_beyond_the_noise_need_both_paired_intervals_below_zero() -> None:
    rows = _rows()
    for w, his in (("w0", (-0.01, -0.02)), ("w1", (-0.01, 0.003))):  # w1: not below WSN beyond noise
        for src, hi in zip(("vision", "wsn"), his):
            rows.append(Row(w, "VLAD", "fused", 8, 1024, math.nan, -1, f"pos_mean_minus_{src}_ci95_hi", hi))
    line = across_worlds_section(rows, list(CELLS), ["VLAD"], 8, 0.25)[-2]
    assert "1 of 2 (world, method) pairs by the mean position error" in line
    assert "0 of 2 (world, method) pairs by the std of position error" in line
