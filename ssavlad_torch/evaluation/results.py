"""The sweep's tidy results: one row per dataset x method x scenario x K x dimension x sigma x seed x
metric, read and written as CSV (atomically), and selected with a small query helper."""

from __future__ import annotations

import csv
import io
import math
import operator
import os
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from .._io import atomic_write_text

__all__ = ["Row", "COLUMNS", "ROW_COLUMNS", "metric_unit", "write_rows", "read_rows", "select", "seed_stats"]


@dataclass(frozen=True)
class Row:
    """One measured number.

    dataset: the dataset's name. method: an encoder (``VLAD``, ``RNN-VLAD``, ``SSA-VLAD``) or a
    baseline (``odometry-only``, ``WSN-only``, ``dead-reckoning``, MRCLAM's EKF variants).
    scenario: ``fused`` (vision + WSN), ``vision-only`` (also the "WSN off" row), the robustness
    scenarios ``vision-silent``, ``wsn-silent``, ``outliers``, ``retrieval`` for recall rows, or
    ``-`` for baselines ("vision off" is the ``WSN-only`` baseline). K: codebook size (0 for
    baselines). dim: descriptor dimension (K x D, D from the codebook, or the PCA dimension; 0 for
    baselines). sigma: SSA-VLAD sigma scale (NaN otherwise). seed: the codebook
    and perturbation seed. metric: e.g. ``pos_mean`` (m), ``feat_std`` (m), ``recall@1_2m``.
    """

    dataset: str
    method: str
    scenario: str
    K: int
    dim: int
    sigma: float
    seed: int
    metric: str
    value: float


ROW_COLUMNS = [f.name for f in fields(Row)]
"""The columns of a :class:`Row`, and of a ``results.csv`` written before the ``unit`` column."""
COLUMNS = ROW_COLUMNS + ["unit"]
"""The columns of ``results.csv``: a row's fields, then the unit of its value (:func:`metric_unit`)."""


def metric_unit(metric: str) -> str:
    """The unit of a metric's value, from its name: ``m`` (position and feature errors: ``pos_*``,
    ``feat_*``, ``wsn_*``, ``fix_*``), ``rad`` (heading: ``head_*``, ``heading_*``), ``fraction``
    (``recall@*``, ``*_rate``, ``*_frac``, ``*_accepted``), ``count`` (``*_n``, ``n_*``, ``*_count``), ``s``
    (``*_s``, ``*_seconds``), ``frames`` (``frame_err_*``, Corridor's frame error), ``ratio``
    (``*_factor``); ``""`` for a name none of these rules covers.

    >>> [metric_unit(m) for m in ("pos_mean", "head_rmse", "recall@1_2m", "pos_n", "filter_s")]
    ['m', 'rad', 'fraction', 'count', 's']
    """
    if metric.startswith("recall@") or metric.endswith(("_rate", "_frac", "_fraction", "_accepted")):
        return "fraction"
    if metric.endswith(("_n", "_count")) or metric.startswith("n_"):
        return "count"
    if metric.endswith(("_s", "_seconds")):
        return "s"
    if metric.startswith("frame_err_"):
        return "frames"
    if metric.endswith("_factor"):
        return "ratio"
    if metric.startswith(("head_", "heading_")):
        return "rad"
    if metric.startswith(("pos_", "feat_", "wsn_", "fix_")):
        return "m"
    return ""


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    return str(v)


def write_rows(path: str | os.PathLike, rows: Iterable[Row]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for r in rows:
        w.writerow([_fmt(getattr(r, c)) for c in ROW_COLUMNS] + [metric_unit(r.metric)])
    atomic_write_text(path, buf.getvalue())


def read_rows(path: str | os.PathLike) -> list[Row]:
    """The rows of a ``results.csv``, with the ``unit`` column (:data:`COLUMNS`) or from before it
    (:data:`ROW_COLUMNS`); the unit is derived from the metric, so it is not read back."""
    p = Path(path)
    with open(p, newline="", encoding="utf-8") as f:
        rd = csv.reader(f)
        header = next(rd, None)
        if header not in (COLUMNS, ROW_COLUMNS):
            raise ValueError(f"{p}: line 1: expected columns {COLUMNS}, got {header}")
        out = []
        for i, rec in enumerate(rd, start=2):
            if len(rec) != len(header):
                raise ValueError(f"{p}: line {i}: expected {len(header)} fields, got {len(rec)}")
            try:
                out.append(Row(rec[0], rec[1], rec[2], int(rec[3]), int(rec[4]),
                               float(rec[5]) if rec[5] else math.nan, int(rec[6]), rec[7],
                               float(rec[8]) if rec[8] else math.nan))
            except ValueError as e:
                raise ValueError(f"{p}: line {i}: {e}") from None
        return out


def select(rows: Sequence[Row], **where: object) -> list[Row]:
    """Rows whose fields equal the given values (floats compare with a relative tolerance of 1e-9;
    ``sigma=None`` matches NaN sigma)."""
    exact = {k: v for k, v in where.items() if not isinstance(v, float) and not (k == "sigma" and v is None)}
    out = list(rows)
    if exact:  # one C-level attribute fetch per row: the report calls this ~100 times over every row
        get, want = operator.attrgetter(*exact), tuple(exact.values())
        out = [r for r in out if (get(r) if len(exact) > 1 else (get(r),)) == want]
    for k, v in where.items():
        if k in exact:
            continue
        if v is None:
            out = [r for r in out if math.isnan(getattr(r, k))]
        else:
            out = [r for r in out if math.isclose(getattr(r, k), v, rel_tol=1e-9, abs_tol=1e-12)]
    return out


def seed_stats(rows: Sequence[Row]) -> tuple[float, float, int]:
    """Mean and (sample) standard deviation over the seeds of matching rows, and their count."""
    v = np.array([r.value for r in rows if not math.isnan(r.value)], dtype=np.float64)
    if v.size == 0:
        return math.nan, math.nan, 0
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0, int(v.size)
