"""Sharded SIFT + encoding over 1-3 gloo processes (a DistributedSampler, 7 images: padded shares)
merge into the keyframe database one process builds, in image order."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from distributed_jobs import inputs, launch

from ssavlad_torch.codebook import Codebook
from ssavlad_torch.distributed.comm import LOCAL
from ssavlad_torch.distributed.encode import merge_rows, shard_images
from ssavlad_torch.encoders import build_encoder
from ssavlad_torch.features import extract_folder
from ssavlad_torch.mapping import encode_images


@pytest.fixture(scope="module")
def setup(corridor_dir):
    paths, cb_file = inputs(str(corridor_dir))
    return paths, cb_file, launch(paths, cb_file)


@pytest.mark.parametrize("world", [1, 2, 3])
def test_distributed_database_equals_one_process(setup, world) -> None:
    paths, cb_file, runs = setup
    enc = build_encoder("VLAD", Codebook.load(cb_file))
    ref = encode_images(enc, extract_folder(list(paths), num_workers=0, progress=False).descriptors)
    poses = np.arange(len(paths) * 3, dtype=np.float64).reshape(-1, 3)
    for out in runs[world]:
        db = out["db"]
        assert db["numbers"].tolist() == list(range(len(paths)))
        torch.testing.assert_close(db["descriptors"], ref, rtol=0, atol=1e-6)
        torch.testing.assert_close(db["poses"], torch.from_numpy(poses))


def test_distributed_sampler_shards_and_merge_drop_repeats() -> None:
    class Two:  # a stand-in communicator of 2 ranks for the index arithmetic only
        def __init__(self, rank: int) -> None:
            self.rank, self.world_size = rank, 2

    shares = [shard_images(5, Two(r)) for r in (0, 1)]
    assert shares == [[0, 2, 4], [1, 3, 0]]  # interleaved, the last share padded with a repeat
    num, rows = merge_rows(torch.tensor([4, 0, 2, 0]), torch.tensor([[40], [0], [20], [0]]), comm=LOCAL)
    assert num.tolist() == [0, 2, 4] and rows.flatten().tolist() == [0, 20, 40]
