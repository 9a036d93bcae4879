"""The user's story end to end: build-map, then localize, then evo reads the trajectory. On the
Corridor images (vision only) and on a rendered world with odometry and radio (the EKF)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from evo.core import metrics
from evo.tools import file_interface
from test_sweep import TINY_WORLD

from ssavlad_torch import mapping
from ssavlad_torch.cli import main as cli_main
from ssavlad_torch.config import load_config
from ssavlad_torch.evaluation.metrics import error_stats
from ssavlad_torch.evaluation.sweep_config import MotionSpec
from ssavlad_torch.localization import LocalizeConfig, localize
from ssavlad_torch.mapping import LocalizationMap
from ssavlad_torch.sim import generate_world


def _evo_ape(ref_path: Path, est_path: Path, kind: str = "tum") -> dict[str, float]:
    read = file_interface.read_tum_trajectory_file if kind == "tum" else file_interface.read_kitti_poses_file
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((read(str(ref_path)), read(str(est_path))))
    return ape.get_all_statistics()


def _assert_evo_matches(res, out: Path) -> None:
    """evo's APE on the written files equals the library's own error of the same poses."""
    e = torch.from_numpy(res.errors)
    ours = error_stats(e, torch.isfinite(e), dim=None, ddof=0)
    for kind in ("tum", "kitti"):
        evo = _evo_ape(out / f"ground_truth.{kind}", out / f"trajectory.{kind}", kind)
        for k in ("rmse", "mean", "max"):
            assert abs(evo[k] - float(ours[k])) < 1e-9, (kind, k, evo[k], float(ours[k]))


# -- Corridor: the reference traversal is the map, with frame-index poses ---------------------------
@pytest.fixture(scope="module")
def corridor_story(corridor_dir, tmp_path_factory):
    d = tmp_path_factory.mktemp("corridor")
    ref, qry = sorted((corridor_dir / "ref").glob("*.jpg")), sorted((corridor_dir / "query").glob("*.jpg"))
    assert len(ref) == len(qry) == 111
    # poses: ref frame i at x = i (one "metre" per frame); query i shows ref i's place
    (d / "poses.csv").write_text(
        "image,x,y,theta\n" + "".join(f"{p.name},{i},0,0\n" for i, p in enumerate(ref))
    )
    (d / "frames.csv").write_text(
        "image,t,x,y,theta\n" + "".join(f"{p.name},{i},{i},0,0\n" for i, p in enumerate(qry))
    )
    rc = cli_main(
        [
            "build-map",
            str(corridor_dir / "ref"),
            str(d / "poses.csv"),
            "--out",
            str(d / "map.pt"),
            "-k",
            "32",
            "--workers",
            "0",
            "--no-progress",
        ]
    )
    assert rc == 0
    rc = cli_main(
        [
            "localize",
            str(d / "map.pt"),
            str(corridor_dir / "query"),
            "--frames",
            str(d / "frames.csv"),
            "--out",
            str(d / "out"),
            "--workers",
            "0",
            "--no-progress",
        ]
    )
    assert rc == 0
    return d, corridor_dir


def test_corridor_story_writes_every_output(corridor_story) -> None:
    d, _ = corridor_story
    for name in (
        "trajectory.tum",
        "trajectory.kitti",
        "ground_truth.tum",
        "ground_truth.kitti",
        "fixes.csv",
        "localization.png",
    ):
        assert (d / "out" / name).stat().st_size > 0, name
    assert (d / "out" / "localization.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    m = LocalizationMap.load(d / "map.pt")
    assert len(m.images) == 111 and m.codebook.K == 32 and m.descriptors.shape == (111, 32 * 128)
    lines = (d / "out" / "fixes.csv").read_text().splitlines()
    assert lines[0].startswith("# units: t s; x, y m; cov_xx")
    assert lines[1] == "source,t,x,y,cov_xx,cov_xy,cov_yy,valid" and len(lines) == 2 + 111


def test_corridor_story_localizes_and_evo_agrees(corridor_story) -> None:
    d, corridor = corridor_story
    res = localize(d / "map.pt", corridor / "query", frames=d / "frames.csv", workers=0)
    assert res.vision_valid.all() and len(res.path) == 0  # no odometry: no EKF
    # chance level: a random keyframe is ~37 frames off on average; retrieval must do far better
    assert np.median(res.errors) < 15, np.median(res.errors)
    # the written trajectory is the one returned, and evo's APE on it is the library's error
    tum = np.loadtxt(d / "out" / "trajectory.tum")
    assert np.array_equal(tum[:, 1:3], res.poses[:, :2])
    _assert_evo_matches(res, d / "out")
    # the fixes' covariances are the retrieval's (SPD, at least sigma0^2 = 0.25 m^2)
    assert (np.linalg.eigvalsh(res.vision_cov) >= 0.25 - 1e-12).all()


# -- a rendered world with odometry and radio: the EKF ----------------------------------------------
@pytest.fixture(scope="module")
def world_inputs(tmp_path_factory):
    d = tmp_path_factory.mktemp("world")
    (d / "world.yaml").write_text(yaml.safe_dump(TINY_WORLD))
    ds = generate_world(d / "world.yaml", d / "world", progress=False)
    f, q = ds.robot("db").frames, ds.robot("query0")
    g = lambda v: repr(float(v))  # noqa: E731
    rows = zip(f.image, f.x, f.y, f.theta)
    (d / "poses.csv").write_text(
        "image,x,y,theta\n" + "".join(f"{i},{g(x)},{g(y)},{g(t)}\n" for i, x, y, t in rows)
    )
    qf, od, b = q.frames, q.odometry, q.beacons
    (d / "frames.csv").write_text(
        "image,t,x,y,theta\n"
        + "".join(
            f"{i},{g(t)},{g(x)},{g(y)},{g(th)}\n"
            for i, t, x, y, th in zip(qf.image, qf.t, qf.x, qf.y, qf.theta)
        )
    )
    (d / "odom.csv").write_text(
        "t,v,omega\n" + "".join(f"{g(t)},{g(v)},{g(w)}\n" for t, v, w in zip(od.t, od.v, od.omega))
    )
    ids = ds.anchors.ids
    (d / "radio.csv").write_text(
        "t,anchor,rssi\n"
        + "".join(f"{g(t)},{int(ids[a])},{g(r)}\n" for t, a, r in zip(b.t, b.anchor, b.rssi))
    )
    (d / "anchors.csv").write_text(
        "id,x,y\n" + "".join(f"{int(i)},{g(x)},{g(y)}\n" for i, (x, y) in zip(ids, ds.anchors.xy))
    )
    rc = cli_main(
        [
            "build-map",
            "/",
            str(d / "poses.csv"),
            "--out",
            str(d / "map.pt"),
            "-k",
            "16",
            "--workers",
            "0",
            "--no-progress",
        ]
    )
    assert rc == 0
    # the robot's constants: its wheel base, and Eq. 19's noise as the sweep sets it (the
    # generator's times filter.motion.noise_scale's default), not fitted to this run
    scale = MotionSpec().noise_scale
    sets = [f"motion.wheel_base={ds.meta['wheel_base']}"]
    sets += [f"motion.{k}={scale * v}" for k, v in ds.meta["noise"]["odometry"]["eq19"].items()]
    return d, sets, len(qf)


def test_world_story_the_ekf_beats_vision_alone(world_inputs) -> None:
    d, sets, n = world_inputs
    lc = load_config(LocalizeConfig, None, overrides=sets)
    vis = localize(d / "map.pt", Path("/"), frames=d / "frames.csv", config=lc, workers=0)
    fused = localize(
        d / "map.pt",
        Path("/"),
        frames=d / "frames.csv",
        odometry=d / "odom.csv",
        radio=d / "radio.csv",
        anchors=d / "anchors.csv",
        config=lc,
        workers=0,
    )
    assert len(fused.wsn_t) > 10 and len(fused.path) > n and np.isfinite(fused.poses).all()
    assert np.isfinite(fused.errors).all() and np.isfinite(vis.errors).all()
    assert fused.errors.mean() < vis.errors.mean(), (fused.errors.mean(), vis.errors.mean())
    assert fused.errors.max() < 0.6 and vis.errors.max() > fused.errors.max()


def test_world_story_cli_and_evo(world_inputs, capsys) -> None:
    d, sets, n = world_inputs
    out = d / "out"
    args = [
        "localize",
        str(d / "map.pt"),
        "/",
        "--frames",
        str(d / "frames.csv"),
        "--odometry",
        str(d / "odom.csv"),
        "--radio",
        str(d / "radio.csv"),
        "--anchors",
        str(d / "anchors.csv"),
        "--out",
        str(out),
        "--workers",
        "0",
        "--no-progress",
    ] + [a for s in sets for a in ("--set", s)]
    assert cli_main(args) == 0
    assert "EKF on" in capsys.readouterr().out
    lc = load_config(LocalizeConfig, None, overrides=sets)
    res = localize(
        d / "map.pt",
        Path("/"),
        frames=d / "frames.csv",
        odometry=d / "odom.csv",
        radio=d / "radio.csv",
        anchors=d / "anchors.csv",
        config=lc,
        workers=0,
    )
    assert len(np.loadtxt(out / "trajectory.tum")) == n
    _assert_evo_matches(res, out)
    src = [line.split(",")[0] for line in (out / "fixes.csv").read_text().splitlines()[2:]]
    assert src.count("vision") == n and src.count("wsn") == len(res.wsn_t)


def test_evo_command_line_reads_the_files(world_inputs, tmp_path) -> None:
    """``evo_ape`` and ``evo_traj`` (the commands a user runs) on localize's files."""
    d, sets, n = world_inputs
    lc = load_config(LocalizeConfig, None, overrides=sets)
    res = localize(d / "map.pt", Path("/"), frames=d / "frames.csv", odometry=d / "odom.csv", config=lc,
                   out=tmp_path / "loc", workers=0)
    bin_ = Path(sys.executable).parent
    env = {"HOME": str(tmp_path), "PATH": str(bin_), "MPLBACKEND": "Agg"}  # evo keeps settings in $HOME
    for kind in ("tum", "kitti"):
        p = subprocess.run([str(bin_ / "evo_ape"), kind, str(tmp_path / "loc" / f"ground_truth.{kind}"),
                            str(tmp_path / "loc" / f"trajectory.{kind}")], capture_output=True, text=True,
                           env=env, timeout=120)
        assert p.returncode == 0, p.stderr
        rmse = float(next(ln.split()[1] for ln in p.stdout.splitlines() if ln.strip().startswith("rmse")))
        assert abs(rmse - float(np.sqrt(np.mean(res.errors**2)))) < 1e-5  # evo prints 6 decimals
    p = subprocess.run([str(bin_ / "evo_traj"), "tum", str(tmp_path / "loc" / "trajectory.tum")],
                       capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 0 and f"{n} poses" in p.stdout, p.stdout + p.stderr


# -- inputs the user gets wrong: one line, exit 2, before any SIFT -----------------------------------
@pytest.fixture
def bad_inputs(world_inputs, monkeypatch):
    def boom(*a, **k):
        raise AssertionError("SIFT ran before the inputs were checked")

    monkeypatch.setattr(mapping, "extract_folder", boom)
    return world_inputs


@pytest.mark.parametrize(
    "edit, expect",
    [
        (
            {"odom.csv": "t,v,omega\n0.0,0.1,0.0\n1.0,inf,0.0\n"},
            "odom.csv: line 3, column 2 ('v'): expected a finite",
        ),
        (
            {"odom.csv": "t,v,omega\n1.0,0.1,0.0\n0.5,0.1,0.0\n"},
            "odom.csv: line 3, column 1 ('t'): time 0.5 is before",
        ),
        (
            {"radio.csv": "t,anchor,rssi\n0.5,12345,-60\n"},
            "radio.csv: line 2, column 2 ('anchor'): unknown anchor id 12345",
        ),
        (
            {"anchors.csv": "id,x,y\n1,0,0\n1,2,2\n"},
            "anchors.csv: line 3, column 1 ('id'): anchor id 1 appears twice",
        ),
        (
            {"frames.csv": "image,t\nnope.png,0\n"},
            "frames.csv: line 2, column 1 ('image'): image file not found",
        ),
        ({"map.pt": "not a map"}, "map.pt: not a map file"),
        ({"map.pt": b"\x80\x04\x95" + b"\x00" * 40}, "map.pt: not a map file"),
    ],
)
def test_bad_input_files(bad_inputs, tmp_path, capsys, edit, expect) -> None:
    d, sets, _ = bad_inputs
    files = {n: d / n for n in ("map.pt", "frames.csv", "odom.csv", "radio.csv", "anchors.csv")}
    for name, text in edit.items():
        files[name] = tmp_path / name
        files[name].write_bytes(text if isinstance(text, bytes) else text.encode())
    args = [
        "localize",
        str(files["map.pt"]),
        "/",
        "--frames",
        str(files["frames.csv"]),
        "--odometry",
        str(files["odom.csv"]),
        "--radio",
        str(files["radio.csv"]),
        "--anchors",
        str(files["anchors.csv"]),
        "--out",
        str(tmp_path / "out"),
    ] + [a for s in sets for a in ("--set", s)]
    rc = cli_main(args)
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and expect in err, err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "args, expect",
    [
        (["--odometry", "{d}/odom.csv"], "--odometry needs --frames"),
        (["--radio", "{d}/radio.csv"], "--radio and --anchors: give both"),
        (["--frames", "{d}/frames.csv", "--odometry", "{d}/odom.csv"], "motion.wheel_base: odometry needs"),
        (["--set", "retrieval.k=0"], "retrieval.k: out of range"),
        (["--set", "wsn.sigma=-1"], "wsn.sigma: out of range"),
        (["--set", "retrieval.k=five"], "retrieval.k"),
        (["--set", "init.pose=[1, 2]"], "init.pose: expected [x, y, theta]"),
    ],
)
def test_bad_arguments(bad_inputs, tmp_path, capsys, args, expect) -> None:
    d, _, _ = bad_inputs
    rc = cli_main(
        ["localize", str(d / "map.pt"), "/", "--out", str(tmp_path / "out"), *[a.format(d=d) for a in args]]
    )
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and expect in err, err


def test_public_localize_is_the_function_whatever_was_imported_first() -> None:
    import ssavlad_torch
    import ssavlad_torch.cli.localize  # noqa: F401  (imports the module that holds the function)
    from ssavlad_torch import localize as f

    assert callable(f) and f.__module__ == "ssavlad_torch.localization" and ssavlad_torch.localize is f
    assert ssavlad_torch.build_map.__module__ == "ssavlad_torch.mapping"
