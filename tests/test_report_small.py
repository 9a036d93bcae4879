"""Small things a user sees in the report (issue 12, part 5): table1.md of a retrieval-only run,
legends off the curves, CDF curves named by scenario and K."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import ssavlad_torch.evaluation.report as report
from ssavlad_torch.evaluation.kind_world import cdf_curves
from ssavlad_torch.evaluation.results import Row


def _retrieval_rows(dataset: str = "corridor") -> list[Row]:
    rows = []
    for seed in (0, 1):
        for m, sig in (("VLAD", math.nan), ("SSA-VLAD", 0.25), ("SSA-VLAD", 1.0)):
            for metric, v in (("recall@1", 0.5 + 0.1 * seed), ("recall@5", 0.8), ("frame_err_mean", 3.0)):
                rows.append(Row(dataset, m, "retrieval", 16, 2048, sig, seed, metric, v))
    return rows


def test_table1_of_a_retrieval_only_run_does_not_open_with_the_ekf(tmp_path: Path) -> None:
    report.write_report(_retrieval_rows(), tmp_path, kinds={"corridor": "corridor"},
                        methods=["VLAD", "SSA-VLAD"], table_k=16, table_sigma=0.25, cdf_samples={})
    text = (tmp_path / "table1.md").read_text()
    first = text.split("\n\n")[:2]
    assert first[0] == "# Retrieval results per method", first
    assert "EKF" not in first[1] and "landmark" not in first[1] and "no filter ran" in first[1]
    assert "corridor: retrieval" in text


@pytest.fixture
def captured(monkeypatch) -> list:
    figs: list = []

    def keep(fig, path) -> None:
        figs.append(fig)

    monkeypatch.setattr(report, "_savefig", keep)
    return figs


def _legend_clear_of_axes(fig) -> None:
    fig.canvas.draw()
    ax = fig.axes[0]
    leg = ax.get_legend().get_window_extent()
    box = ax.get_window_extent()
    assert leg.x0 >= box.x1, "the legend overlaps the axes (and so may cover a curve)"
    assert leg.x1 <= fig.bbox.x1 + 1, "the legend is cut off"


def test_legends_do_not_cover_curves(captured, tmp_path: Path) -> None:
    assert report._plot_sigma(_retrieval_rows(), "corridor", "recall@1", "recall@1 (%)", tmp_path / "s.png")
    e = np.linspace(0.05, 2.0, 50)
    report._plot_cdf({"WSN-only": e, "SSA-VLAD fused, K=64": e / 2, "SSA-VLAD vision-only, K=64": e * 2},
                     "w", tmp_path / "c.png")
    assert len(captured) == 2
    for fig in captured:
        _legend_clear_of_axes(fig)


def test_cdf_curves_name_the_scenario_and_K() -> None:
    e = np.array([0.1, 0.2])
    units = [{f"SSA-VLAD|{sc}|K{K}|seed{s}": e for sc in ("fused", "vision-only", "outliers")
              for K in (8, 64)} for s in (0, 1)]
    cdf = cdf_curves({"odometry-only": e}, units, 64)
    assert sorted(cdf) == ["SSA-VLAD fused, K=64", "SSA-VLAD vision-only, K=64", "odometry-only"]
    assert cdf["SSA-VLAD fused, K=64"].size == 4  # pooled over the two seeds


def test_report_stage_shows_progress_when_asked(tmp_path: Path, capsys) -> None:
    kw = dict(kinds={"corridor": "corridor"}, methods=["VLAD", "SSA-VLAD"], table_k=16, table_sigma=0.25,
              cdf_samples={})
    report.write_report(_retrieval_rows(), tmp_path, progress=True, **kw)
    err = capsys.readouterr().err
    assert "report: 1file" in err.replace(" ", "").replace(":", ": "), err  # a bar that counted a file
    report.write_report(_retrieval_rows(), tmp_path, progress=False, **kw)
    assert capsys.readouterr().err == ""
