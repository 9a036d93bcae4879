"""``python -m eval.localize_stories --out DIR``: the user's story (``ssavlad build-map``, then
``ssavlad localize``) on Corridor and on a rendered world, with the position errors they print.

Corridor: the reference traversal is the map, ref frame i at x = i (frame-index poses); query frame
i shows ref frame i's place, so its true x is i. The world (``configs/world_small.yaml``): the
``db`` traversal is the map, ``query0`` is localized with vision only, then with its odometry and
radio; the robot's constants are the world's wheel base and its Eq. 19 noise times the sweep's
``filter.motion.noise_scale`` default, nothing fitted on the query run.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ssavlad_torch.cli import main as cli
from ssavlad_torch.evaluation.sweep_config import MotionSpec
from ssavlad_torch.sim import ensure_world

REPO = Path(__file__).resolve().parents[1]


def _csv(path: Path, header: str, rows) -> Path:
    path.write_text(header + "\n" + "".join(",".join(map(str, r)) + "\n" for r in rows))
    return path


def corridor(data: Path, out: Path) -> None:
    c = data / "corridor"
    ref, qry = sorted((c / "ref").glob("*.jpg")), sorted((c / "query").glob("*.jpg"))
    poses = _csv(
        out / "corridor_poses.csv", "image,x,y,theta", [(p.name, i, 0, 0) for i, p in enumerate(ref)]
    )
    frames = _csv(
        out / "corridor_frames.csv", "image,t,x,y,theta", [(p.name, i, i, 0, 0) for i, p in enumerate(qry)]
    )
    print("== Corridor (errors in frames)")
    cli(
        [
            "build-map",
            str(c / "ref"),
            str(poses),
            "--out",
            str(out / "corridor_map.pt"),
            "-k",
            "32",
            "--no-progress",
        ]
    )
    cli(
        [
            "localize",
            str(out / "corridor_map.pt"),
            str(c / "query"),
            "--frames",
            str(frames),
            "--out",
            str(out / "corridor_loc"),
            "--no-progress",
        ]
    )


def world(out: Path) -> None:
    ds = ensure_world(REPO / "configs" / "world_small.yaml", out / "world", progress=False)
    f, q = ds.robot("db").frames, ds.robot("query0")
    g = lambda v: repr(float(v))  # noqa: E731
    poses = _csv(
        out / "world_poses.csv", "image,x,y,theta", zip(f.image, map(g, f.x), map(g, f.y), map(g, f.theta))
    )
    qf, od, b, ids = q.frames, q.odometry, q.beacons, ds.anchors.ids
    frames = _csv(
        out / "world_frames.csv",
        "image,t,x,y,theta",
        zip(qf.image, map(g, qf.t), map(g, qf.x), map(g, qf.y), map(g, qf.theta)),
    )
    odom = _csv(out / "world_odom.csv", "t,v,omega", zip(map(g, od.t), map(g, od.v), map(g, od.omega)))
    radio = _csv(
        out / "world_radio.csv",
        "t,anchor,rssi",
        zip(map(g, b.t), (int(ids[a]) for a in b.anchor), map(g, b.rssi)),
    )
    anchors = _csv(
        out / "world_anchors.csv", "id,x,y", ((int(i), g(x), g(y)) for i, (x, y) in zip(ids, ds.anchors.xy))
    )
    sets = [f"motion.wheel_base={ds.meta['wheel_base']}"]
    scale = MotionSpec().noise_scale
    sets += [f"motion.{k}={scale * v}" for k, v in ds.meta["noise"]["odometry"]["eq19"].items()]
    sets = [a for s in sets for a in ("--set", s)]
    print("== world_small, query0 (errors in m)")
    cli(["build-map", "/", str(poses), "--out", str(out / "world_map.pt"), "--no-progress"])
    base = ["localize", str(out / "world_map.pt"), "/", "--frames", str(frames), "--no-progress", *sets]
    print("-- vision only")
    cli([*base, "--out", str(out / "world_vision")])
    print("-- vision + odometry + WSN (EKF)")
    cli(
        [
            *base,
            "--odometry",
            str(odom),
            "--radio",
            str(radio),
            "--anchors",
            str(anchors),
            "--out",
            str(out / "world_fused"),
        ]
    )


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="working folder (CSVs, maps, outputs)")
    p.add_argument("--data", default=str(REPO.parent / "shared" / "data"), help="the shared real data")
    a = p.parse_args()
    o = Path(a.out)
    o.mkdir(parents=True, exist_ok=True)
    corridor(Path(a.data), o)
    world(o)
