"""SIFT local features from any image a user has, image folders read in parallel, a feature cache.

The first box of the data flow: ``image -> SIFT descriptors (N, 128)``.

- :mod:`.sift`: one image: :class:`SIFTConfig`, :func:`read_image`, :func:`to_gray_uint8`,
  :func:`extract_sift`, :class:`ImageReadError`;
- :mod:`.folder`: many images: :func:`list_images`, :func:`extract_folder` (parallel, in order) and the
  :class:`FeatureSet` it returns, :func:`pad_descriptors` (the encoders' (B, N, 128) batch + mask);
- :mod:`.cache`: :class:`FeatureCache`, descriptors on disk keyed by (path, size, mtime, parameters)
  so sweeps never extract twice.

Example::

    >>> import pathlib, tempfile
    >>> import cv2, numpy as np
    >>> from ssavlad_torch.features import SIFTConfig, extract_folder
    >>> folder = pathlib.Path(tempfile.mkdtemp())
    >>> noise = (np.random.default_rng(0).random((120, 160)) * 255).astype(np.uint8)
    >>> img = cv2.GaussianBlur(noise, (5, 5), 2)
    >>> cv2.imwrite(str(folder / "a.png"), img)
    True
    >>> fs = extract_folder(folder, SIFTConfig(root_sift=True), num_workers=0, progress=False)
    >>> x, mask = fs.padded()                       # (B, N, 128), (B, N)
    >>> x.shape[0], x.shape[2], bool(mask.sum() > 0)
    (1, 128, True)
"""

from __future__ import annotations

from .cache import FeatureCache
from .folder import IMAGE_EXTENSIONS, FeatureSet, extract_folder, list_images, pad_descriptors
from .sift import SIFT_DIM, ImageReadError, SIFTConfig, extract_sift, read_image, to_gray_uint8

__all__ = [
    "IMAGE_EXTENSIONS",
    "ImageReadError",
    "SIFTConfig",
    "read_image",
    "to_gray_uint8",
    "extract_sift",
    "list_images",
    "FeatureCache",
    "FeatureSet",
    "extract_folder",
    "pad_descriptors",
    "SIFT_DIM",
]
