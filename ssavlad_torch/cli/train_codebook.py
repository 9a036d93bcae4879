"""CLI subcommand ``ssavlad train-codebook IMAGE_DIR -k 64 -o codebook.pt``: SIFT from a folder, then
k-means. Under ``torchrun`` (``WORLD_SIZE > 1``) every rank extracts a contiguous block of the
images and the codebook is trained sharded (:mod:`ssavlad_torch.distributed.kmeans`, k-means||
seeding); rank 0 writes it (docs/distributed.md)."""

from __future__ import annotations

import argparse
import dataclasses
import time

import torch

from ..codebook import KMeansConfig, train_codebook
from ..config import ConfigError, load_config
from ..distributed.comm import Comm, init_from_env
from ..features import FeatureSet, SIFTConfig, extract_folder, list_images
from . import add_config_arguments, check_device, flag_overrides, show_progress


@dataclasses.dataclass
class TrainCodebookConfig:
    """``--config`` of ``ssavlad train-codebook``: the SIFT extraction and the k-means."""

    sift: SIFTConfig = dataclasses.field(default_factory=SIFTConfig)
    kmeans: KMeansConfig = dataclasses.field(default_factory=KMeansConfig)


FLAGS = {"root_sift": "sift.root_sift", "max_keypoints": "sift.max_keypoints", "resize": "sift.resize",
         "k": "kmeans.k", "seed": "kmeans.seed", "backend": "kmeans.backend", "n_iter": "kmeans.n_iter",
         "init": "kmeans.init"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("image_dir", help="folder of training images")
    p.add_argument("-o", "--out", required=True, help="output codebook file (.pt) (required)")
    add_config_arguments(p, what="sections 'sift' (SIFTConfig) and 'kmeans'; flags and --set override it")
    p.add_argument("-k", type=int, help="number of centers (default 64)")
    p.add_argument("--seed", type=int, help="k-means seed (default 0)")
    p.add_argument("--backend", choices=["torch", "faiss"],
                   help="k-means implementation (default torch)")
    p.add_argument("--n-iter", type=int, help="most Lloyd iterations (default 50)")
    p.add_argument("--init", choices=["k-means||", "k-means++", "random"],
                   help="seeding (default k-means++; under torchrun only k-means||)")
    p.add_argument("--root-sift", action="store_true", default=None,
                   help="RootSIFT descriptors (default: off)")
    p.add_argument("--max-keypoints", type=int,
                   help="strongest keypoints kept per image (0 = all; default 0)")
    p.add_argument("--resize", type=int,
                   help="resize so the longer image side has this many pixels (default: no resize)")
    p.add_argument("--recursive", action="store_true", help="also read images in sub-folders (default: off)")
    p.add_argument("--on-error", choices=["raise", "skip"], default="raise",
                   help="an unreadable image: stop, or skip it and report it (default: raise)")
    p.add_argument("--workers", type=int, help="extraction worker processes (default: all cores)")
    p.add_argument("--cache", help="feature cache folder (default: none)")
    p.add_argument("--device", default="cpu", help="torch device for k-means (default: cpu)")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bars (default: shown when stderr is a terminal)")


def _check_enough(fs, n: int, k: int, image_dir: str) -> None:
    """A user error, naming the cause, when the images gave fewer descriptors than centers."""
    if n == 0:
        raise ConfigError(f"{image_dir}: no keypoints in any of the {len(fs)} images read"
                          f"{f' ({len(fs.skipped)} skipped)' if fs.skipped else ''}: SIFT found nothing to "
                          "cluster (images too small or featureless, e.g. 1x1?)")
    if n < k:
        raise ConfigError(f"-k {k}: the {len(fs)} images gave only {n} descriptors "
                          f"({fs.n_empty} images without keypoints); use a smaller -k or more images")


def run(args: argparse.Namespace) -> int:
    cfg = load_config(TrainCodebookConfig, args.config, overrides=flag_overrides(args, FLAGS))
    sift, km = cfg.sift, cfg.kmeans
    if km.k < 1:  # before SIFT over the whole folder
        raise ConfigError(f"kmeans.k (-k): expected a positive number of centers, got {km.k}")
    check_device(args.device)
    comm = init_from_env(args.device)
    if comm.world_size > 1:
        try:
            return _run_sharded(args, cfg, comm)
        finally:
            comm.close()

    t0 = time.perf_counter()
    fs = extract_folder(
        args.image_dir, sift, num_workers=args.workers, on_error=args.on_error, cache=args.cache,
        recursive=args.recursive, progress=show_progress(args),
    )
    t_feat = time.perf_counter() - t0
    x = fs.stack()
    _check_enough(fs, x.shape[0], km.k, args.image_dir)
    cb = train_codebook(
        x, km.k, **km.options(), device=args.device, feature_type=sift.feature_type,
        train_files_hash=fs.files_hash(), progress=show_progress(args),
    )
    cb.meta.update({"sift": sift.as_dict(), "n_images": len(fs), "image_dir": str(args.image_dir)})
    cb.save(args.out)
    print(f"images       {len(fs)} read, {len(fs.skipped)} skipped, {fs.n_empty} without keypoints")
    for path, why in fs.skipped:
        print(f"  skipped    {path}: {why}")
    print(f"descriptors  {x.shape[0]} x {x.shape[1]} ({sift.feature_type}), extracted in {t_feat:.1f} s"
          f" ({fs.n_cached} from cache)")
    _summary(cb, km, args.out)
    return 0


def _run_sharded(args: argparse.Namespace, cfg: TrainCodebookConfig, comm: Comm) -> int:
    """This rank's block of the images, then the sharded trainer; rank 0 writes and reports."""
    from ..distributed.comm import shard_range
    from ..distributed.kmeans import train_codebook_sharded

    sift, km = cfg.sift, cfg.kmeans
    if km.init != "k-means||" or km.backend != "torch":
        raise ConfigError(f"under torchrun (WORLD_SIZE={comm.world_size}) the codebook trains sharded with "
                          f"k-means|| seeding and the torch backend: pass --init 'k-means||' (got "
                          f"init={km.init}, backend={km.backend})")
    paths = [str(p) for p in list_images(args.image_dir, recursive=args.recursive)]
    lo, hi = shard_range(len(paths), comm.rank, comm.world_size)  # contiguous: rows in image order
    fs = extract_folder(paths[lo:hi], sift, num_workers=args.workers, on_error=args.on_error,
                        cache=args.cache, progress=show_progress(args) and comm.rank == 0)
    x = torch.from_numpy(fs.stack()).to(args.device)
    tally = torch.tensor([x.shape[0], len(fs), len(fs.skipped), fs.n_empty], dtype=torch.long)
    n, n_read, n_skipped, n_empty = comm.all_reduce_sum(tally.to(x.device)).tolist()
    if n < km.k:
        raise ConfigError(f"-k {km.k}: the {n_read} images gave only {n} descriptors ({n_empty} images "
                          "without keypoints); use a smaller -k or more images")
    opts = km.options()
    cb = train_codebook_sharded(x, km.k, comm=comm, seed=km.seed, n_iter=km.n_iter, tol=km.tol,
                                init_max_points=opts["init_max_points"], progress=show_progress(args),
                                feature_type=sift.feature_type,
                                train_files_hash=FeatureSet(paths, [], sift).files_hash())
    cb.meta.update({"sift": sift.as_dict(), "n_images": n_read, "image_dir": str(args.image_dir)})
    if comm.rank == 0:
        cb.save(args.out)
        print(f"ranks        {comm.world_size} (each a contiguous block of the images)")
        print(f"images       {n_read} read, {n_skipped} skipped, {n_empty} without keypoints")
        print(f"descriptors  {n} x {x.shape[1]} ({sift.feature_type})")
        _summary(cb, km, args.out)
    comm.barrier()
    return 0


def _summary(cb, km: KMeansConfig, out: str) -> None:
    """The codebook's report lines."""
    r = cb.radii
    q = {f"q{lvl:g}": float(cb.radius_quantiles[i].median())
         for i, lvl in enumerate(cb.quantile_levels.tolist())}
    print(f"k-means      K={cb.K}, backend={km.backend}, {cb.meta['n_iter']} iterations"
          f" ({'converged' if cb.meta['converged'] else 'iteration limit'}),"
          f" {cb.meta['train_seconds']:.1f} s")
    print(f"objective    {cb.stats['objective']:.6g} (sum of squared distances)")
    print(f"re-seeded    {cb.meta['n_reseeded']} empty clusters during training;"
          f" {cb.stats['empty_clusters']} empty after the full pass")
    print(f"radius (Eq.1) min {float(r.min()):.4g}  median {float(r.median()):.4g}  max {float(r.max()):.4g}")
    print("radius quantiles (median over centers)  " + "  ".join(f"{k} {v:.4g}" for k, v in q.items()))
    print(f"nn distance  median {cb.stats['nn_dist_median']:.4g}  mean {cb.stats['nn_dist_mean']:.4g}")
    counts = cb.counts.to(torch.float64)
    print(f"counts       min {int(counts.min())}  median {float(counts.median()):.0f}"
          f"  max {int(counts.max())}")
    print(f"wrote        {out}")
