"""Radio recordings unlike the shared ones (fewer anchors, a silent anchor, slots with nothing heard,
a UWB file without odometry): the documented ``ssavlad eval --config configs/<radio>.yaml`` runs with
the misses counted, or stops with one line naming the file (built from the shared data in tmp_path)."""

from __future__ import annotations

import math
from pathlib import Path

import torch

from ssavlad_torch.cli import main
from ssavlad_torch.evaluation.results import read_rows
from ssavlad_torch.wsn.multilateration import multilaterate

REPO = Path(__file__).resolve().parents[1]


def _eval(config: str, cal: Path, tmp_path: Path, capsys) -> tuple[int, str]:
    rc = main(["--threads", "1", "eval", "--config", str(REPO / "configs" / config), "--out",
               str(cal.parent / "run"), "--set", f"datasets.0.calibrate=[{cal}]", "--set",
               f"datasets.0.evaluate=[{cal}]", "--no-progress"])
    return rc, capsys.readouterr().err


def test_multilateration_singular_normal_equations_are_no_fix_not_an_error() -> None:
    # From a real BLE-flat calibration fold: a 0 m range with a 6e-9 m sd pins the fix on one anchor;
    # J^T W J is then singular to LAPACK although its det is > 0 in rounding (torch.linalg.inv raised).
    axy = torch.tensor([[5.48, 2.41], [0.79, 6.75], [3.03, 0.14], [3.79, 7.06], [5.99, 0.43], [8.66, 6.59]],
                       dtype=torch.float64)
    r = torch.tensor([[13.05740536140645, 0.0, 5.425830645204858, 5.7230208763219625, 9.233872197532042,
                       5.1427712883330585], [5.0, 3.0, 4.0, 3.5, 4.5, 5.0]], dtype=torch.float64)
    sd = torch.tensor([[45.83576115203202, 6.339912557992114e-09, 2.6276989948328393, 5.017230076000868,
                        3.959180128296175, 0.6617794863075388], [1.0] * 6], dtype=torch.float64)
    x0 = torch.tensor([[4.088161953016432, 4.371206751559662], [4.0, 4.0]], dtype=torch.float64)
    xy, cov, ok = multilaterate(axy, r, sd, x0)
    assert ok.tolist() == [False, True] and bool(torch.isnan(xy[0]).all())
    xy1, cov1, ok1 = multilaterate(axy, r[1:], sd[1:], x0[1:])  # the other fix: as solved alone
    assert torch.equal(xy1[0], xy[1]) and torch.equal(cov1[0], cov[1])


def _uwb_copy(shared_data: Path, dst: Path, keep) -> Path:
    dst.mkdir()
    src = shared_data / "uwb_labyrinth"
    (dst / "Indoor_UWB_GT.txt").write_text((src / "Indoor_UWB_GT.txt").read_text())
    lines = (src / "Indoor_UWB_Input.txt").read_text().splitlines(keepends=True)
    (dst / "Indoor_UWB_Input.txt").write_text("".join(ln for ln in lines if keep(ln.split())))
    return dst / "Indoor_UWB_Input.txt"


def test_uwb_without_odometry_or_with_one_anchor_is_one_line(shared_data: Path, tmp_path: Path,
                                                             capsys) -> None:
    f = _uwb_copy(shared_data, tmp_path / "no_odom", lambda t: t[0] != "odom2diff")
    rc, err = _eval("uwb_labyrinth.yaml", f, tmp_path, capsys)
    assert rc == 2 and err.count("\n") == 1 and "no odometry (odom2diff lines)" in err
    f = _uwb_copy(shared_data, tmp_path / "one", lambda t: t[0] != "range2" or t[6] == "109")
    rc, err = _eval("uwb_labyrinth.yaml", f, tmp_path, capsys)
    assert rc == 2 and err.count("\n") == 1 and str(f) in err and "multilateration fix" in err


def _flat_copy(shared_data: Path, dst: Path, rows: int, silent: set[int], empty_every: int) -> Path:
    """The first ``rows`` slots of BLE flat; anchors ``silent`` never heard; every ``empty_every``-th
    slot with no anchor heard."""
    dst.mkdir()
    src = shared_data / "ble_flat"
    for name in ("anchors.csv", "layout.csv"):
        (dst / name).write_text((src / name).read_text())
    lines = (src / "calibration_df.csv").read_text().splitlines()
    head = lines[0].split(",")
    out = [lines[0]]
    for i, ln in enumerate(lines[1 : rows + 1]):
        f = ln.split(",")
        for j, h in enumerate(head):
            if h.startswith("rssi_") and (int(h[5:]) in silent or i % empty_every == 0):
                f[j] = ""
        out.append(",".join(f))
    (dst / "run.csv").write_text("\n".join(out) + "\n")
    return dst / "run.csv"


def test_ble_flat_silent_anchor_and_empty_slots_run(shared_data: Path, tmp_path: Path, capsys) -> None:
    f = _flat_copy(shared_data, tmp_path / "flat", rows=150, silent={4}, empty_every=5)
    rc, err = _eval("ble_flat.yaml", f, tmp_path, capsys)
    assert rc == 0, err
    rows = read_rows(f.parent / "run" / "results.csv")
    no_fix = {r.method: r.value for r in rows if r.metric == "no_fix"}
    n = {r.method: r.value for r in rows if r.metric == "pos_n"}
    assert set(no_fix) == set(n) and len(n) == 10  # every method reports its misses
    total = {n[m] + no_fix[m] for m in n}  # each evaluated slot (with ground truth) is a fix or a miss
    assert len(total) == 1 and 60 <= total.pop() <= 75  # the evaluated half: 75 slots
    assert all(math.isfinite(r.value) for r in rows if r.metric == "pos_rmse")
