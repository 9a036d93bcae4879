"""Image-folder loader: any image folder with a poses CSV, read into a
:class:`~ssavlad_torch.datasets.types.Dataset`.

The CSV has a header and one row per image::

    image,x,y,theta[,t][,traversal][,robot]
    img_0000.png,0.0,0.0,0.0
    img_0001.png,0.5,0.0,0.0

``image`` is relative to the image folder (or absolute); ``x, y`` in metres, ``theta`` in radians
(empty cells: unknown pose, NaN); ``t`` in seconds (default: the row's position within its robot);
``traversal`` is ``db`` / ``query`` / ``train`` (default ``db``); ``robot`` names the run (default:
the traversal). Rows of one robot must be time-ordered.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..geometry import wrap_angle_np
from ._csv import Col, DatasetFormatError, image_paths, read_table
from .format import TRAVERSALS
from .types import Dataset, Frames, RobotLog

__all__ = ["load_image_folder"]

_IMAGE_EXT = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp"}

_POSES = (
    Col("image", "str"), Col("x", "float?"), Col("y", "float?"), Col("theta", "float?"),
    Col("t", "float", required=False), Col("traversal", "str", required=False, default="db"),
    Col("robot", "str", required=False, default=""),
)


def load_image_folder(
    folder: str | os.PathLike,
    poses_csv: str | os.PathLike | None = None,
    *,
    name: str | None = None,
    check_images: bool = True,
) -> Dataset:
    """Load an image folder whose poses are listed in a CSV.

    Args:
        folder: the image folder.
        poses_csv: the CSV (default ``folder/poses.csv``).
        name: the dataset name (default: the folder's name).
        check_images: raise if a listed image does not exist.

    Returns:
        A :class:`Dataset` with one robot per ``robot`` value (default: per traversal), frames in
        CSV order. ``stats["images_without_pose"]`` counts image files in ``folder`` that the CSV
        does not list (they are not loaded).

    Raises:
        FileNotFoundError: the folder, the CSV or a listed image is missing.
        DatasetFormatError: a malformed CSV row (file, line and column in the message).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: image folder not found")
    csv_path = Path(poses_csv) if poses_csv is not None else folder / "poses.csv"
    table = read_table(csv_path, _POSES)
    c = table.columns
    images = image_paths(table, folder, check=check_images)
    for i, trav in enumerate(c["traversal"]):
        if trav not in TRAVERSALS:
            raise DatasetFormatError(
                f"{table.where(i, 'traversal')}: expected one of {list(TRAVERSALS)}, got {trav!r}"
            )
    robot = [r or trav for r, trav in zip(c["robot"], c["traversal"])]
    robots = []
    for rname in dict.fromkeys(robot):
        idx = np.flatnonzero(np.asarray(robot, dtype=object) == rname)
        if table.has("t"):
            t = c["t"][idx]
            back = np.flatnonzero(np.diff(t) < 0)
            if back.size:
                raise DatasetFormatError(
                    f"{table.where(int(idx[back[0] + 1]), 't')}: time goes backwards for robot {rname!r}"
                )
        else:
            t = np.arange(len(idx), dtype=np.float64)
        frames = Frames(
            t=t, image=[images[i] for i in idx], x=c["x"][idx], y=c["y"][idx],
            theta=wrap_angle_np(c["theta"][idx]),
            traversal=[c["traversal"][i] for i in idx], frame=np.arange(len(idx)),
        )
        robots.append(RobotLog(rname, frames=frames))
    listed = {os.path.normcase(os.path.abspath(p)) for p in images}
    on_disk = [p for p in folder.iterdir() if p.suffix.lower() in _IMAGE_EXT]
    unlisted = sum(os.path.normcase(os.path.abspath(p)) not in listed for p in on_disk)
    return Dataset(
        name=name or folder.name, root=folder, robots=robots,
        meta={"poses_csv": str(csv_path)}, stats={"images_without_pose": int(unlisted)},
    )
