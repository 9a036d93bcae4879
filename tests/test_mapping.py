"""The map file (one file, weights_only, versioned, checksummed) and build-map's input checks."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from ssavlad_torch import mapping
from ssavlad_torch.cli import main as cli_main
from ssavlad_torch.codebook import Codebook
from ssavlad_torch.encoders import build_encoder
from ssavlad_torch.encoders.modules import encoder_options
from ssavlad_torch.features import SIFTConfig
from ssavlad_torch.mapping import LocalizationMap, MapFileError, encode_images


def _map() -> LocalizationMap:
    g = torch.Generator().manual_seed(0)
    x = torch.rand(400, 128, generator=g)
    cb = Codebook(x[torch.randperm(400, generator=g)[:8]].clone())
    cb.fit_stats(x)
    opts = encoder_options("SSA-VLAD", sigma_scale=0.25)
    enc = build_encoder("SSA-VLAD", cb, **opts)
    descs = [x[i * 20 : (i + 1) * 20].numpy() for i in range(6)]
    poses = torch.tensor([[float(i), 0.5 * i, 0.1 * i] for i in range(6)], dtype=torch.float64)
    return LocalizationMap(
        SIFTConfig(max_keypoints=50),
        cb,
        "SSA-VLAD",
        opts,
        enc,
        encode_images(enc, descs),
        poses,
        [f"im{i}.png" for i in range(6)],
    )


def test_map_round_trip(tmp_path) -> None:
    m = _map()
    m.save(tmp_path / "map.pt")
    obj = torch.load(tmp_path / "map.pt", weights_only=True)  # loads with no code allowed
    assert obj["format"] == "ssavlad_torch.map" and obj["format_version"] == mapping.MAP_FORMAT_VERSION
    m2 = LocalizationMap.load(tmp_path / "map.pt")
    assert torch.equal(m2.descriptors, m.descriptors) and torch.equal(m2.poses, m.poses)
    assert m2.images == m.images and m2.sift == m.sift and m2.method == "SSA-VLAD"
    x = torch.rand(2, 30, 128, generator=torch.Generator().manual_seed(1))
    assert torch.equal(m2.encoder(x), m.encoder(x))  # the rebuilt encoder encodes bit for bit alike


def test_encode_images_chunks_equal_one_batch() -> None:
    m = _map()
    rng = np.random.default_rng(0)
    descs = [rng.random((n, 128)).astype(np.float32) for n in (5, 0, 17, 3, 9)]
    assert torch.allclose(
        encode_images(m.encoder, descs, chunk=2), encode_images(m.encoder, descs), atol=1e-6
    )


def test_damaged_or_foreign_files_are_refused(tmp_path) -> None:
    m = _map()
    p = tmp_path / "map.pt"
    m.save(p)
    obj = torch.load(p, weights_only=True)
    obj["tensors"]["poses"][0, 0] += 1.0  # a changed keyframe pose
    torch.save(obj, tmp_path / "edited.pt")
    with pytest.raises(MapFileError, match="checksum mismatch"):
        LocalizationMap.load(tmp_path / "edited.pt")
    obj = torch.load(p, weights_only=True)
    obj["format_version"] = 99
    torch.save(obj, tmp_path / "v99.pt")
    with pytest.raises(MapFileError, match="version 99"):
        LocalizationMap.load(tmp_path / "v99.pt")
    data = bytearray(p.read_bytes())
    (tmp_path / "cut.pt").write_bytes(bytes(data[: len(data) // 2]))
    with pytest.raises(MapFileError, match="truncated or corrupt"):
        LocalizationMap.load(tmp_path / "cut.pt")
    torch.save({"centers": torch.zeros(2, 2)}, tmp_path / "other.pt")
    with pytest.raises(MapFileError, match="not an ssavlad_torch map"):
        LocalizationMap.load(tmp_path / "other.pt")
    with pytest.raises(MapFileError, match="not found"):
        LocalizationMap.load(tmp_path / "nope.pt")


class _Evil:
    def __reduce__(self):
        return (os.system, ("touch " + str(Path(os.environ["EVIL_MARK"])),))


def test_a_malicious_pickle_runs_no_code(tmp_path, monkeypatch) -> None:
    mark = tmp_path / "pwned"
    monkeypatch.setenv("EVIL_MARK", str(mark))
    with open(tmp_path / "evil.pt", "wb") as f:
        torch.save({"format": "ssavlad_torch.map", "x": _Evil()}, f, pickle_module=pickle)
    with pytest.raises(MapFileError, match="not a map file .a weights-only load refuses it") as e:
        LocalizationMap.load(tmp_path / "evil.pt")
    assert "\n" not in str(e.value)
    assert not mark.exists()


@pytest.fixture
def no_sift(monkeypatch):
    """Any SIFT extraction fails the test: the checks must come first."""

    def boom(*a, **k):
        raise AssertionError("SIFT ran before the inputs were checked")

    monkeypatch.setattr(mapping, "extract_folder", boom)


@pytest.mark.parametrize(
    "csv, expect",
    [
        ("image,x,y\na.png,0.0,abc\n", "line 2, column 3 ('y'): expected a number"),
        ("image,x,y\na.png,0.0,inf\n", "line 2, column 3 ('y'): expected a finite number"),
        ("image,x,z\na.png,0.0,1.0\n", "line 1, column 3: unknown column 'z'"),
        ("image,x,y\nb.png,0.0,1.0\n", "line 2, column 1 ('image'): image file not found"),
        ("image,x,y\n", "no rows"),
    ],
)
def test_bad_poses_csv_is_one_line_exit_2(tmp_path, capsys, no_sift, csv, expect) -> None:
    (tmp_path / "a.png").write_bytes(b"")
    (tmp_path / "poses.csv").write_text(csv)
    rc = cli_main(["build-map", str(tmp_path), str(tmp_path / "poses.csv"), "--out", str(tmp_path / "m.pt")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and expect in err and "poses.csv" in err, err
    assert not (tmp_path / "m.pt").exists()


def test_bad_config_names_the_key_before_sift(tmp_path, capsys, no_sift) -> None:
    (tmp_path / "a.png").write_bytes(b"")
    (tmp_path / "poses.csv").write_text("image,x,y\na.png,0,0\n")
    for extra, key in (
        (["-k", "0"], "codebook.k"),
        (["--set", "encoder.sigma_scale=-1"], "encoder.sigma_scale"),
        (["--set", "codebook.k=sixteen"], "codebook.k"),
        (["--set", "encoder.foo=1"], "foo"),
    ):
        rc = cli_main(
            ["build-map", str(tmp_path), str(tmp_path / "poses.csv"), "--out", str(tmp_path / "m.pt"), *extra]
        )
        err = capsys.readouterr().err.strip()
        assert rc == 2 and len(err.splitlines()) == 1 and key in err, err


def test_unreadable_image_is_one_line_exit_2(tmp_path, capsys) -> None:
    (tmp_path / "a.png").write_bytes(b"not an image")
    (tmp_path / "poses.csv").write_text("image,x,y\na.png,0,0\n")
    rc = cli_main(["build-map", str(tmp_path), str(tmp_path / "poses.csv"), "--out", str(tmp_path / "m.pt"),
                   "--workers", "0", "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "a.png" in err, err


def test_too_few_descriptors_for_k_is_a_config_error(tmp_path) -> None:
    import cv2

    img = np.zeros((64, 64, 3), np.uint8)
    cv2.rectangle(img, (10, 10), (40, 40), (255, 255, 255), -1)
    cv2.imwrite(str(tmp_path / "a.png"), img)
    (tmp_path / "poses.csv").write_text("image,x,y\na.png,0,0\n")
    cfg = mapping.MapConfig()
    cfg.codebook.k = 500
    with pytest.raises(
        mapping.ConfigError, match=r"codebook.k: 500 centers need at least as many descriptors"
    ):
        mapping.build_map(tmp_path, tmp_path / "poses.csv", cfg, workers=0)
