"""Datasets: one in-memory structure (:mod:`.types`) and loaders that fill it.

- :func:`load_dataset` / :func:`write_dataset`: the project's on-disk format (docs/datasets.md);
  the synthetic world (:mod:`ssavlad_torch.sim`) is written in it.
- :func:`load_corridor`: the Corridor image dataset (ref/query traversals, frame correspondences).
- :func:`load_image_folder`: any image folder with a poses CSV.
- :func:`load_mrclam`: UTIAS MRCLAM logs (:mod:`.mrclam`, imported on first use).
- :func:`load_ble_flat`, :func:`load_ble_tracks`, :func:`load_librsf`: the radio recordings (BLE
  flat, BLE tracks, libRSF UWB; :mod:`.ble_flat`, :mod:`.ble_tracks`, :mod:`.librsf`).
"""

from typing import Any

from ._csv import DatasetFormatError
from .ble_flat import load_ble_flat
from .ble_tracks import load_ble_tracks
from .corridor import load_corridor
from .folder import load_image_folder
from .format import load_dataset, write_dataset
from .librsf import load_librsf
from .types import (
    Beacons,
    Dataset,
    Frames,
    Odometry,
    PointSet,
    PoseTrack,
    RobotLog,
    RobotSightings,
    Sightings,
)

__all__ = [
    "Beacons", "Dataset", "Frames", "Odometry", "PointSet", "PoseTrack", "RobotLog", "RobotSightings",
    "Sightings",
    "DatasetFormatError", "load_dataset", "write_dataset", "load_corridor", "load_image_folder",
    "load_mrclam", "load_ble_flat", "load_ble_tracks", "load_librsf",
]


def __getattr__(name: str) -> Any:
    # The MRCLAM loader lives in its own module, loaded only when asked for.
    if name == "load_mrclam":
        from .mrclam import load_mrclam

        return load_mrclam
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
