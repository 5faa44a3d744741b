"""Small builders shared by tests: tiny DNGs, JPEGs and images with known content."""

from __future__ import annotations

import io
from datetime import datetime
from pathlib import Path

import numpy as np
from PIL import Image

from piv3etl.sample.dng import write_dng


def known_mosaic(h: int = 64, w: int = 96, *, black: int = 512, white: int = 16383, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(black, white // 2, size=(h, w)).astype(np.uint16)


def tiny_dng(
    path: Path,
    *,
    make: str = "Canon",
    model: str = "Canon EOS 5D Mark IV",
    cfa: str = "RGGB",
    mosaic: np.ndarray | None = None,
    when: str | None = "2019:07:12 15:32:10",
    subsec: str | None = "25",
    black: int = 512,
    white: int = 16383,
) -> np.ndarray:
    mosaic = known_mosaic(black=black, white=white) if mosaic is None else mosaic
    write_dng(
        path,
        mosaic,
        make=make,
        model=model,
        cfa=cfa,
        black=black,
        white=white,
        as_shot_neutral=(0.5, 1.0, 0.7),
        datetime_original=when,
        subsec=subsec,
    )
    return mosaic


def jpeg_bytes(rgb: np.ndarray, *, make: str | None = None, when: datetime | None = None, quality: int = 90) -> bytes:
    buf = io.BytesIO()
    kwargs = {}
    if make or when:
        exif = Image.Exif()
        if make:
            exif[271] = make
        if when:
            exif.get_ifd(0x8769)[36867] = when.strftime("%Y:%m:%d %H:%M:%S")
        kwargs["exif"] = exif.tobytes()
    Image.fromarray(rgb).save(buf, "JPEG", quality=quality, **kwargs)
    return buf.getvalue()


def textured(h: int = 256, w: int = 384, seed: int = 0) -> np.ndarray:
    """A sharp, neutral, mid-grey 8-bit RGB image (checkerboard + noise)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    board = (((yy // 8) + (xx // 8)) % 2) * 120 + 60
    grey = np.clip(board + rng.normal(0, 10, size=(h, w)), 0, 255).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=2)
