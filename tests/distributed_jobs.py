"""Shared by the ``test_distributed_*`` tests: the data, the jobs each rank runs, and one launch of
W gloo processes per world size (cached: every test file reuses it, process start-up dominates).

Every rank runs every job on its shard and saves its outputs; the tests compare them with the
single-process results of the same functions from the same initialisation.
"""

from __future__ import annotations

import datetime
import functools
import os
import socket
import tempfile
from pathlib import Path

import numpy as np
import torch

# Uneven shards of the N = 203 k-means rows: with 3 ranks, the middle one holds nothing.
N, D = 203, 5
SPLITS = {1: [N], 2: [77, N - 77], 3: [120, 0, N - 120]}
N_TRAJ = 7  # 7 trajectories over 2 or 3 ranks: uneven blocks


def kmeans_data() -> tuple[torch.Tensor, torch.Tensor]:
    """(N, D) float64 points in 4 blobs, and 5 initial centers, one far away: an empty cluster."""
    g = torch.Generator().manual_seed(7)
    x = torch.randn(N, D, generator=g, dtype=torch.float64) + 6 * torch.randint(0, 4, (N, 1), generator=g)
    init = torch.cat([x[[0, 50, 100, 150]], torch.full((1, D), 100.0, dtype=torch.float64)])
    return x, init


def shard(x: torch.Tensor, world: int, rank: int) -> torch.Tensor:
    sizes = SPLITS[world]
    lo = sum(sizes[:rank])
    return x[lo : lo + sizes[rank]]


def filter_inputs():
    """A small batch of N_TRAJ circular trajectories with noisy position fixes, seeded drops."""
    from ssavlad_torch.datasets.types import Odometry
    from ssavlad_torch.fusion import Perturbation, Stream, make_grid
    from ssavlad_torch.observation import PositionFix

    gen = np.random.default_rng(3)
    ods, ft, fz = [], [], []
    for b in range(N_TRAJ):
        t = np.arange(0.0, 6.0 + 0.3 * b, 0.01)
        ods.append(Odometry(t=t, v=np.full(len(t), 0.2 + 0.02 * b), omega=np.full(len(t), 0.1)))
        ft.append(np.sort(gen.uniform(0, t[-1], 12 + b)))
        fz.append(gen.normal(0, 0.3, (len(ft[-1]), 2)))
    grid = make_grid(ods, dt=0.1, wheel_base=0.26)
    stream = Stream.from_lists("fix", ft, fz, 0.09 * np.eye(2), PositionFix(), gate=0.999)
    perturb = {"fix": [Perturbation(drop_rate=0.3, seed=100 + b) for b in range(N_TRAJ)]}
    return grid, [stream], torch.zeros(N_TRAJ, 3, dtype=torch.float64), perturb


def motion():
    from ssavlad_torch.motion import DiffDrive

    return DiffDrive(0.26, k_x=1e-3, k_y=1e-3, k_s_theta=1e-2, k_theta_theta=1e-2)


def run_jobs(comm, world: int, rank: int, image_paths: list[str], codebook_file: str) -> dict:
    """Every distributed job on this rank's shard: a dict of outputs."""
    from ssavlad_torch.codebook import Codebook
    from ssavlad_torch.distributed.ekf import run_filter_sharded
    from ssavlad_torch.distributed.encode import build_database_sharded
    from ssavlad_torch.distributed.kmeans import train_codebook_sharded
    from ssavlad_torch.encoders import build_encoder
    from ssavlad_torch.kmeans import lloyd
    from ssavlad_torch.kmeans_seeding import kmeans_parallel

    x, init = kmeans_data()
    xs = shard(x, world, rank)
    out: dict = {}
    out["lloyd"], out["lloyd_info"] = lloyd(xs, init, n_iter=20, tol=0, comm=comm)
    out["seed_all"] = kmeans_parallel(xs, 6, seed=4, comm=comm)
    out["seed_pool"] = kmeans_parallel(xs, 6, seed=4, max_points=80, comm=comm)
    cb = train_codebook_sharded(xs.float(), 6, seed=5, comm=comm, init_max_points=90)
    out["codebook"] = {"centers": cb.centers, "radii": cb.radii, "counts": cb.counts,
                       "quantiles": cb.radius_quantiles, "stats": cb.stats}
    grid, streams, x0, perturb = filter_inputs()
    P0 = torch.diag(torch.tensor([1e-4, 1e-4, 1e-4], dtype=torch.float64))
    res = run_filter_sharded(grid, motion(), x0, P0, streams, perturb=perturb, comm=comm, record_cov=True)
    out["ekf"] = {"x": res.x, "P": res.P, "nis": res.nis["fix"], "accepted": res.accepted["fix"],
                  "counts": res.counts["fix"]}
    enc = build_encoder("VLAD", Codebook.load(codebook_file))
    poses = np.arange(len(image_paths) * 3, dtype=np.float64).reshape(-1, 3)
    db, num = build_database_sharded(image_paths, poses, enc, comm=comm, num_workers=0, progress=False)
    out["db"] = {"descriptors": db.descriptors, "poses": db.poses, "numbers": num}
    return out


def _worker(rank: int, port: int, folder: str, image_paths: list[str], codebook_file: str) -> None:
    """Rank ``rank`` of 3: runs the jobs on the groups {0}, {0, 1} and {0, 1, 2} (world sizes 1-3)."""
    import torch.distributed as dist

    from ssavlad_torch.distributed.comm import TorchComm

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=3,
                            timeout=datetime.timedelta(seconds=120))
    try:
        groups = {w: dist.new_group(list(range(w))) for w in (1, 2, 3)}  # every rank creates every group
        for w, g in groups.items():
            if rank < w:
                out = run_jobs(TorchComm(g), w, rank, image_paths, codebook_file)
                torch.save(out, Path(folder) / f"world{w}_rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@functools.lru_cache(maxsize=None)
def launch(image_paths: tuple[str, ...], codebook_file: str) -> dict[int, list[dict]]:
    """Run :func:`run_jobs` on 3 gloo processes, as world sizes 1, 2 and 3 (process
    groups); per world size, every rank's outputs."""
    import multiprocessing

    import torch.multiprocessing as mp

    folder = tempfile.mkdtemp(prefix="ssavlad_dist_")
    # forkserver: one fresh, single-threaded server imports torch once and forks the 3 ranks (three
    # spawned interpreters importing torch cost most of the time; a fork of this test process could
    # inherit a thread pool's locks)
    multiprocessing.set_forkserver_preload(["torch", "torch.distributed", "distributed_jobs",
                                            "ssavlad_torch.distributed.ekf",
                                            "ssavlad_torch.distributed.encode",
                                            "ssavlad_torch.distributed.kmeans"])
    mp.start_processes(_worker, args=(free_port(), folder, list(image_paths), codebook_file),
                       nprocs=3, start_method="forkserver")
    return {w: [torch.load(Path(folder) / f"world{w}_rank{r}.pt", weights_only=False) for r in range(w)]
            for w in (1, 2, 3)}


@functools.lru_cache(maxsize=None)
def inputs(corridor_dir: str) -> tuple[tuple[str, ...], str]:
    """Seven Corridor map images (uneven over 2 or 3 ranks: the sampler pads) and a K = 8 codebook
    file trained on them."""
    from ssavlad_torch.codebook import train_codebook
    from ssavlad_torch.features import extract_folder, list_images

    paths = tuple(str(p) for p in list_images(Path(corridor_dir) / "ref")[:7])
    fs = extract_folder(list(paths), num_workers=0, progress=False)
    file = os.path.join(tempfile.mkdtemp(prefix="ssavlad_dist_cb_"), "codebook.pt")
    train_codebook(fs.stack(), 8, seed=0).save(file)
    return paths, file
