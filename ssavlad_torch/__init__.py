"""ssavlad_torch: indoor robot localization combining feature clustering (SSA-VLAD image retrieval)
with a wireless sensor network, fused by a batched extended Kalman filter.

The package reads like the data flow (see docs/ and DESIGN):

    features -> codebook -> encoders -> retrieval   (vision fix)
    wsn                                              (centroid fix)
    motion, observation -> ekf -> fusion             (filtering)
    datasets, sim                                    (data)

Public names are imported lazily, so ``import ssavlad_torch`` stays fast and a CLI call only loads
what it uses.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

# public name -> submodule that defines it
_LAZY: dict[str, str] = {
    # vision
    "SIFTConfig": "features",
    "extract_sift": "features",
    "to_gray_uint8": "features",
    "read_image": "features",
    "list_images": "features",
    "extract_folder": "features",
    "FeatureSet": "features",
    "FeatureCache": "features",
    "pad_descriptors": "features",
    "Codebook": "codebook",
    "train_codebook": "codebook",
    "kmeans_plusplus": "codebook",
    "VLAD": "encoders",
    "RNNVLAD": "encoders",
    "SSAVLAD": "encoders",
    "encode_multi": "encoders",
    "build_encoder": "encoders",
    "save_encoder": "encoders",
    "load_encoder": "encoders",
    "fit_pca": "encoders",
    "KeyframeDatabase": "retrieval",
    "recall_at_k": "retrieval",
    # filtering
    "DiffDrive": "motion",
    "travels_from_velocity": "motion",
    "ObservationModel": "observation",
    "PositionFix": "observation",
    "OffsetPositionFix": "observation",
    "Biased": "observation",
    "PoseFix": "observation",
    "LandmarkPose": "observation",
    "RangeBearing": "observation",
    "wrap_angle": "geometry",
    "BatchedEKF": "ekf",
    "UpdateDiagnostics": "ekf",
    "chi2_quantile": "ekf",
    "PathLoss": "wsn",
    "simulate_beacons": "wsn",
    "CentroidLocalizer": "wsn",
    "CentroidFix": "wsn",
    "centroid_localize": "wsn",
    "fix_covariance": "wsn",
    "correlation_time": "wsn",
    "TimeGrid": "fusion",
    "make_grid": "fusion",
    "Stream": "fusion",
    "Perturbation": "fusion",
    "Reacquire": "fusion",
    "GaussMarkov": "fusion",
    "AdaptiveNoise": "fusion",
    "FilterResult": "fusion",
    "run_filter": "fusion",
    "dead_reckoning": "fusion",
    "odometry_offsets": "fusion",
    "bin_times": "fusion",
    # data
    "Dataset": "datasets",
    "load_dataset": "datasets",
    "write_dataset": "datasets",
    "load_corridor": "datasets",
    "load_image_folder": "datasets",
    "load_mrclam": "datasets",
    "load_ble_flat": "datasets",
    "load_ble_tracks": "datasets",
    "load_librsf": "datasets",
    "DatasetFormatError": "datasets",
    "generate_world": "sim",
    "ensure_world": "sim",
    "World": "sim",
    "WorldConfig": "sim",
    "load_world_config": "sim",
    "Renderer": "sim",
    "CameraConfig": "sim",
    "Condition": "sim",
    # evaluation
    "position_errors": "evaluation.metrics",
    "error_stats": "evaluation.metrics",
    "evaluate_mrclam": "evaluation.mrclam",
    "MrclamConfig": "evaluation.mrclam",
    # a user's own robot: map, localization, trajectory files
    "build_map": "mapping",
    "LocalizationMap": "mapping",
    "MapConfig": "mapping",
    "localize": "localization",
    "LocalizeConfig": "localization",
    "write_tum": "trajectory_io",
    "write_kitti": "trajectory_io",
    "read_tum": "trajectory_io",
    "read_kitti": "trajectory_io",
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name: str) -> Any:
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module 'ssavlad_torch' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"ssavlad_torch.{mod}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
