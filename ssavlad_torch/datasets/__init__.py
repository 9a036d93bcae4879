"""Datasets: one in-memory structure (:mod:`.types`) and loaders that fill it."""

from .types import Beacons, Dataset, Frames, Odometry, PointSet, PoseTrack, RobotLog, Sightings

__all__ = ["Beacons", "Dataset", "Frames", "Odometry", "PointSet", "PoseTrack", "RobotLog", "Sightings"]
