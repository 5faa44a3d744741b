"""A small DNG writer on top of tifffile: enough tags for LibRaw to read the mosaic bit-exactly."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np
import tifffile

_CFA_CODES = {"R": 0, "G": 1, "B": 2}
# XYZ (D65) → linear sRGB, IEC 61966-2-1.
XYZ_TO_SRGB = np.array([[3.2406, -1.5372, -0.4986], [-0.9689, 1.8758, 0.0415], [0.0557, -0.2040, 1.0570]])


def _srational(values: Iterable[float]) -> tuple[int, ...]:
    return tuple(x for v in values for x in (int(round(v * 10000)), 10000))


def write_dng(
    path: str | Path,
    mosaic: np.ndarray,
    *,
    make: str,
    model: str,
    cfa: str = "RGGB",
    black: int = 0,
    white: int = 65535,
    as_shot_neutral: tuple[float, float, float] = (1.0, 1.0, 1.0),
    datetime_original: str | None = None,
    subsec: str | None = None,
) -> None:
    """Write a (H, W) uint16 CFA mosaic as a DNG 1.4 with the given camera identity and sensor levels.

    ``datetime_original`` is EXIF style ("YYYY:MM:DD HH:MM:SS"). The colour matrix is chosen consistent with
    ``as_shot_neutral``: camera RGB = diag(neutral) · linear sRGB.
    """
    if mosaic.ndim != 2 or mosaic.dtype != np.uint16:
        raise ValueError(f"mosaic must be (H, W) uint16, got {mosaic.shape} {mosaic.dtype}")
    color_matrix = np.diag(as_shot_neutral) @ XYZ_TO_SRGB
    tags = [
        (271, "s", 0, make, True),
        (272, "s", 0, model, True),
        (50708, "s", 0, f"{make} {model}", True),
        (50706, "B", 4, (1, 4, 0, 0), True),
        (50707, "B", 4, (1, 1, 0, 0), True),
        (33421, "H", 2, (2, 2), True),
        (33422, "B", 4, tuple(_CFA_CODES[c] for c in cfa), True),
        (50714, "I", 1, (int(black),), True),
        (50717, "I", 1, (int(white),), True),
        (50721, "2i", 9, _srational(color_matrix.ravel()), True),
        (50778, "H", 1, (21,), True),  # CalibrationIlluminant1 = D65
        (50728, "2I", 3, _srational(as_shot_neutral), True),
    ]
    if datetime_original:
        tags += [(306, "s", 0, datetime_original, True), (36867, "s", 0, datetime_original, True)]
    if subsec:
        tags.append((37521, "s", 0, subsec, True))
    tifffile.imwrite(path, mosaic, photometric=32803, extratags=tags, metadata=None, software="piv3etl sample")
