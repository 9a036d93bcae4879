"""torch.distributed jobs, one file each; the same code runs with gloo (CPU) and nccl (GPU) under
``torchrun`` (docs/distributed.md).

- :mod:`.comm`: the collectives (:class:`~.comm.Comm`), the process group from torchrun's
  environment (:func:`~.comm.init_from_env`), contiguous shards (:func:`~.comm.shard_range`).
- :mod:`.kmeans`: the codebook trained with each rank holding a shard of the descriptors.
- :mod:`.encode`: sharded feature extraction and encoding, and the merged keyframe database.
- :mod:`.ekf`: the batched EKF split over ranks by trajectory.
"""

from .comm import LOCAL, Comm, TorchComm, init_from_env, shard_range

__all__ = ["Comm", "TorchComm", "LOCAL", "init_from_env", "shard_range"]
