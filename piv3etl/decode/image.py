"""Compressed still images (JPEG, PNG) → RGB arrays, with EXIF orientation applied as cameras intend."""

from __future__ import annotations

import os

import cv2
import numpy as np

from piv3etl.decode.native_stderr import JPEG_CORRUPT, PNG_CORRUPT, watch_stderr
from piv3etl.errors import CorruptInputError


def decode_image(path: str | os.PathLike[str]) -> np.ndarray:
    """Decode a JPEG or PNG. Returns (H, W, 3) RGB uint8, or uint16 for 16-bit PNGs; (H, W) for grey PNGs."""
    path = str(path)
    data = np.fromfile(path, dtype=np.uint8)
    is_png = data[:8].tobytes() == b"\x89PNG\r\n\x1a\n"
    flags = cv2.IMREAD_UNCHANGED if is_png else cv2.IMREAD_COLOR
    try:
        with watch_stderr(path, PNG_CORRUPT if is_png else JPEG_CORRUPT):
            image = cv2.imdecode(data, flags)
    except cv2.error as exc:  # OpenCV raises (rather than returning None) e.g. for absurd header dimensions
        raise CorruptInputError(f"{path}: the image decoder rejected this file ({str(exc).strip()[-160:]})") from exc
    if image is None:
        raise CorruptInputError(f"{path}: the image decoder could not read this file (damaged or not an image)")
    if image.ndim == 3 and image.shape[2] == 4:
        image = image[:, :, :3]
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    return np.ascontiguousarray(image)
