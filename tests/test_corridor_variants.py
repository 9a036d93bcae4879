"""Corridor-style sequences unlike the shared one (other frame counts, image sizes, grayscale PNG,
unpadded file names, an unreadable image): the documented ``ssavlad eval --config
configs/corridor.yaml`` runs, or stops with one line naming the file (built in tmp_path)."""

from __future__ import annotations

from pathlib import Path

import cv2
from corridor_subset import small_corridor

from ssavlad_torch.cli import main
from ssavlad_torch.datasets.corridor import load_corridor
from ssavlad_torch.evaluation.results import read_rows

REPO = Path(__file__).resolve().parents[1]


def _eval(root: Path, tmp_path: Path, capsys) -> tuple[int, str]:
    rc = main(["--threads", "1", "eval", "--config", str(REPO / "configs" / "corridor.yaml"),
               "--out", str(tmp_path / "run"), "--set", f"datasets.0.path={root}", "--set", "ks=[4]",
               "--set", "seeds=[0]", "--set", "sigma_scales=[0.25]", "--set",
               f"cache_dir={tmp_path / 'cache'}", "--no-progress"])
    return rc, capsys.readouterr().err


def _rename_unpadded(root: Path, convert=None, ext: str = ".jpg") -> None:
    for sub in ("ref", "query"):
        for i, p in enumerate(sorted((root / sub).iterdir())):
            img = cv2.imread(str(p))
            p.unlink()
            cv2.imwrite(str(root / sub / f"{i}{ext}"), img if convert is None else convert(img))


def test_frames_are_in_numeric_name_order(corridor_dir: Path, tmp_path: Path) -> None:
    root = small_corridor(corridor_dir, tmp_path / "c", n=12)
    padded = load_corridor(root).robots[1].frames.image
    _rename_unpadded(root)  # 0.jpg .. 11.jpg: by text, 10.jpg would come before 2.jpg
    names = [Path(p).name for p in load_corridor(root).robots[1].frames.image]
    assert names == [f"{i}.jpg" for i in range(12)]
    assert [Path(p).name for p in padded] == sorted(Path(p).name for p in padded)


def test_gray_png_other_size_few_frames_runs(corridor_dir: Path, tmp_path: Path, capsys) -> None:
    # 6 frames: fewer than the config's SeqSLAM window (10) and re-ranking depth (10)
    root = small_corridor(corridor_dir, tmp_path / "c", n=6)
    _rename_unpadded(root, lambda im: cv2.cvtColor(cv2.resize(im, (200, 150)), cv2.COLOR_BGR2GRAY), ".png")
    rc, err = _eval(root, tmp_path, capsys)
    assert rc == 0, err
    m = {(r.method, r.metric): r.value for r in read_rows(tmp_path / "run" / "results.csv")}
    assert 0.0 <= m[("VLAD", "recall@1")] <= 1.0 and ("SSA-VLAD", "recall@1_rerank") in m


def test_unreadable_image_is_one_line_naming_it(corridor_dir: Path, tmp_path: Path, capsys) -> None:
    root = small_corridor(corridor_dir, tmp_path / "c", n=6)
    bad = sorted((root / "query").iterdir())[3]
    bad.unlink()
    bad.write_bytes(b"not a JPEG")
    rc, err = _eval(root, tmp_path, capsys)
    assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert str(bad) in err and "not a decodable image" in err
