"""Reading images from disk with one clear sentence on failure (OpenCV's own log silenced)."""

from __future__ import annotations

import os

import cv2
import numpy as np

from ..errors import InputError


def read_image(path: str | os.PathLike, grayscale: bool = False) -> np.ndarray:
    """The image at ``path`` as stored (grey or BGR, 8 or 16 bit), or 8/16-bit grey.

    Raises InputError naming the file when it does not exist or is not an image OpenCV reads.
    """
    if os.path.isdir(path):
        raise InputError(f"image '{path}' is a directory, expected an image file.")
    if not os.path.isfile(path):
        raise InputError(f"image '{path}' does not exist.")
    # OpenCV logs its own complaint about a corrupt file on stderr; the sentence below is ours
    log = cv2.utils.logging
    level = log.getLogLevel()
    log.setLogLevel(log.LOG_LEVEL_SILENT)
    try:
        # The pixels as stored, in both modes: IMREAD_UNCHANGED ignores an EXIF orientation tag,
        # IMREAD_GRAYSCALE would apply it (a JPEG tagged "rotate 180°" turned under the
        # intrinsics in calibrate only, while pose read it as stored).
        flags = (cv2.IMREAD_GRAYSCALE | cv2.IMREAD_ANYDEPTH | cv2.IMREAD_IGNORE_ORIENTATION
                 if grayscale else cv2.IMREAD_UNCHANGED)
        img = cv2.imread(str(path), flags)
    finally:
        log.setLogLevel(level)
    if img is None:
        raise InputError(f"image '{path}' could not be read as an image (PNG, TIFF, JPEG, ...).")
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[:, :, :3]  # drop alpha
    return img
