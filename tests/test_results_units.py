"""results.csv's ``unit`` column (issue 12, part 5): appended last, derived from the metric, and
files written before it still read."""

from __future__ import annotations

import csv
import math
from pathlib import Path

from ssavlad_torch.evaluation.results import COLUMNS, ROW_COLUMNS, Row, metric_unit, read_rows, write_rows


def test_unit_column_is_appended_last_and_round_trips(tmp_path: Path) -> None:
    rows = [Row("d", "VLAD", "fused", 8, 1024, math.nan, 0, m, 0.5)
            for m in ("pos_mean", "head_rmse", "recall@1_2m", "pos_n", "frame_err_mean", "vision_r_factor")]
    write_rows(tmp_path / "r.csv", rows)
    with open(tmp_path / "r.csv", newline="") as f:
        recs = list(csv.reader(f))
    assert recs[0] == ROW_COLUMNS + ["unit"] == COLUMNS  # the old columns and order, then unit
    assert [r[-1] for r in recs[1:]] == ["m", "rad", "fraction", "count", "frames", "ratio"]
    back = read_rows(tmp_path / "r.csv")
    assert [(r.metric, r.value, r.K) for r in back] == [(r.metric, r.value, r.K) for r in rows]


def test_a_file_without_the_unit_column_still_reads(tmp_path: Path) -> None:
    (tmp_path / "old.csv").write_text(",".join(ROW_COLUMNS) + "\nd,VLAD,fused,8,1024,,0,pos_mean,0.25\n")
    (r,) = read_rows(tmp_path / "old.csv")
    assert r.value == 0.25 and metric_unit(r.metric) == "m"


def test_units_of_the_metric_families() -> None:
    assert metric_unit("feat_std") == "m" and metric_unit("fix_p95") == "m"
    assert metric_unit("heading_mean") == "rad" and metric_unit("recall@5") == "fraction"
    assert metric_unit("filter_s") == "s" and metric_unit("something_else") == ""
