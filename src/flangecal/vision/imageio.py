"""Reading images from disk with one clear sentence on failure (OpenCV's own log silenced)."""

from __future__ import annotations

import os
import zlib

import cv2
import numpy as np

from .._io import read_bytes
from ..errors import InputError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def read_image(path: str | os.PathLike, grayscale: bool = False) -> np.ndarray:
    """The image at ``path`` as stored (grey or BGR, 8 or 16 bit), or 8/16-bit grey.

    Raises InputError naming the file when it does not exist or is not an image OpenCV reads,
    FileSystemError with the system's reason (permission denied, ...) when it cannot be read.
    """
    # The bytes first, decoded after: cv2.imread says None alike for a missing file, a
    # permission denied and a corrupt one.
    data = read_bytes(path, "image", "an image file")
    if not data:
        raise InputError(f"image '{path}' is empty (0 bytes), expected an image file.")
    problem = png_problem(data)
    if problem is not None:
        # refused before libpng sees it: libpng prints its own "libpng error: ..." on stderr
        raise InputError(f"image '{path}' could not be read as an image: {problem}.")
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
        img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error:
        img = None
    finally:
        log.setLogLevel(level)
    if img is None:
        raise InputError(f"image '{path}' could not be read as an image (PNG, TIFF, JPEG, ...).")
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[:, :, :3]  # drop alpha
    return img


def png_problem(data: bytes) -> str | None:
    """Why a file starting with the PNG signature is no complete PNG (cut short before its IEND
    chunk, or a critical chunk failing its CRC), or None (also for data that is no PNG at all).

    Only the chunk structure is checked, not the compressed pixels: libpng reports what is left
    (a valid CRC over a broken zlib stream, a crafted file) on stderr itself.
    """
    if not data.startswith(PNG_SIGNATURE):
        return None
    view = memoryview(data)
    pos = len(PNG_SIGNATURE)
    while True:
        if pos + 12 > len(data):
            return (f"the PNG file is cut short ({len(data)} bytes, no IEND chunk), expected a "
                    f"complete file")
        length = int.from_bytes(view[pos:pos + 4], "big")
        kind = bytes(view[pos + 4:pos + 8])
        end = pos + 12 + length
        if end > len(data):
            return (f"the PNG file is cut short ({len(data)} bytes, inside a chunk that needs "
                    f"{end}), expected a complete file")
        # critical chunks only (type's first letter upper case: IHDR, PLTE, IDAT, IEND); a
        # damaged ancillary one (tEXt, eXIf, ...) libpng drops with a warning, pixels intact
        critical = kind[:1].isupper()
        if critical and zlib.crc32(view[pos + 4:end - 4]) != int.from_bytes(view[end - 4:end],
                                                                             "big"):
            name = kind.decode("latin-1") if kind.isalpha() else kind.hex()
            return (f"its PNG chunk '{name}' at byte {pos} fails its CRC check (the file is "
                    f"corrupt), expected an intact file")
        if kind == b"IEND":
            return None
        pos = end
