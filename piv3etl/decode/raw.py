"""Camera raw (CR2, DNG, NEF, …) decoding with rawpy/LibRaw.

``decode_raw`` returns the Bayer mosaic exactly as LibRaw reads it (visible area, uint16, lossless), the developed
8-bit image (sRGB by default) and, on request, linear 16-bit RGB, with the sensor metadata a user needs to redo the
development: black/white levels, CFA pattern, camera white balance and colour matrices.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np
import rawpy

from piv3etl.allocator import zero_filled_allocations
from piv3etl.config import RawConfig
from piv3etl.decode.native_stderr import LIBRAW_CORRUPT, watch_stderr
from piv3etl.errors import CorruptInputError, InputError, NoRawDataError, UnsupportedFormatError, parser_boundary


@dataclass(frozen=True)
class RawMeta:
    """Sensor metadata as LibRaw reports it (lists, so it serialises to JSON and Parquet directly)."""

    raw_type: str  # "Flat" (a CFA mosaic) or "Stack" (already several values per pixel, e.g. LinearRaw DNG)
    cfa_pattern: str  # e.g. "RGGB", read from raw_pattern/color_desc; "" for Stack raws
    color_desc: str
    black_levels: list[int]  # per CFA channel, in color_desc order
    white_level: int
    camera_wb: list[float]  # as-shot multipliers, color_desc order
    daylight_wb: list[float]
    rgb_xyz_matrix: list[float]  # 3×3 (row-major), XYZ → camera, as LibRaw applies it
    color_matrix: list[float]  # 3×4 (row-major), camera → output colour space
    flip: int  # LibRaw orientation code applied by postprocess (0 none, 3 180°, 5 90° CCW, 6 90° CW)
    raw_height: int
    raw_width: int


@dataclass(frozen=True)
class DecodedRaw:
    mosaic: np.ndarray  # (H, W) uint16 visible sensor area, or (H, W, C) for Stack raws; sensor units
    image: np.ndarray  # (H', W', 3) uint8 developed image, orientation applied
    linear16: np.ndarray | None  # (H', W', 3) uint16 linear RGB, or None
    meta: RawMeta
    params: dict[str, Any]  # the exact rawpy.postprocess arguments used (JSON-able)


def develop_params(cfg: RawConfig, *, linear: bool = False) -> dict[str, Any]:
    """rawpy.postprocess arguments as plain JSON values (enums by name)."""
    return {
        "demosaic_algorithm": cfg.demosaic,
        "use_camera_wb": cfg.use_camera_wb,
        "output_color": cfg.output_color,
        "output_bps": 16 if linear else 8,
        "gamma": [1.0, 1.0] if linear else list(cfg.gamma),
        "no_auto_bright": True if linear else cfg.no_auto_bright,
        "bright": cfg.bright,
        "user_flip": None,
    }


def postprocess_kwargs(params: dict[str, Any]) -> dict[str, Any]:
    """Turn ``develop_params`` output into rawpy keyword arguments."""
    kw = dict(params)
    kw["demosaic_algorithm"] = rawpy.DemosaicAlgorithm[kw["demosaic_algorithm"]]
    kw["output_color"] = rawpy.ColorSpace[kw["output_color"]]
    kw["gamma"] = tuple(kw["gamma"])
    if kw.get("user_flip") is None:
        kw.pop("user_flip", None)
    return kw


def _cfa_string(raw: rawpy.RawPy) -> tuple[str, str]:
    desc = raw.color_desc.decode("ascii", "replace")
    pattern = raw.raw_pattern
    if pattern is None or raw.raw_type != rawpy.RawType.Flat:
        return "", desc
    indices = [int(i) for i in np.asarray(pattern)[:2, :2].ravel()]
    if any(not 0 <= i < len(desc) for i in indices):  # a damaged header: LibRaw passes it on unchecked
        raise CorruptInputError(f"CFA pattern {indices} names colours beyond the colour description {desc!r}")
    return "".join(desc[i] for i in indices), desc


def _meta(raw: rawpy.RawPy) -> RawMeta:
    cfa, desc = _cfa_string(raw)
    sizes = raw.sizes
    return RawMeta(
        raw_type=raw.raw_type.name,
        cfa_pattern=cfa,
        color_desc=desc,
        black_levels=[int(v) for v in raw.black_level_per_channel],
        white_level=int(raw.white_level),
        camera_wb=[float(v) for v in raw.camera_whitebalance],
        daylight_wb=[float(v) for v in raw.daylight_whitebalance],
        rgb_xyz_matrix=[float(v) for v in np.asarray(raw.rgb_xyz_matrix)[:3, :3].ravel()],
        color_matrix=[float(v) for v in np.asarray(raw.color_matrix).ravel()],
        flip=int(sizes.flip),
        raw_height=int(sizes.raw_height),
        raw_width=int(sizes.raw_width),
    )


def _map_libraw_error(path: str, exc: Exception) -> InputError:
    name = type(exc).__name__
    if isinstance(exc, rawpy.LibRawFileUnsupportedError):
        return NoRawDataError(f"{path}: LibRaw found no raw image data it can decode ({name}: {exc})")
    if isinstance(exc, (rawpy.LibRawIOError, rawpy.LibRawDataError)):
        return CorruptInputError(f"{path}: raw data is damaged or truncated ({name}: {exc})")
    if isinstance(exc, (rawpy.LibRawTooBigError, rawpy.LibRawMemoryError)):  # type: ignore[attr-defined]  # not in rawpy's stubs
        return CorruptInputError(f"{path}: raw header asks for an impossible allocation ({name}: {exc})")
    return UnsupportedFormatError(f"{path}: LibRaw could not decode this file ({name}: {exc})")


class RawReader:
    """An open raw file: read the mosaic first, develop it after (so callers can store one while LibRaw does the
    other; rawpy releases the GIL while it develops). Every LibRaw error becomes an ``InputError`` naming the file.

    ``with RawReader(path, cfg) as r: r.mosaic, r.meta, r.develop(), r.develop_linear()``

    ``mosaic`` is a read-only view of LibRaw's own raw buffer (the visible area), valid until the reader is closed:
    a 30 MP mosaic is 60 MB, and copying it cost 1–3 % of a file's development (bench/raw_ingest.py). Developing
    does not touch that buffer (LibRaw develops from its own copy, which is why one raw can be developed twice), so
    the view can be stored on another thread while LibRaw develops. Copy it to keep it past ``close()``
    (``decode_raw`` does).
    """

    def __init__(self, path: str | os.PathLike[str], cfg: RawConfig):
        self.path, self.cfg = str(path), cfg
        self._raw: rawpy.RawPy | None = None
        self.mosaic: np.ndarray | None = None
        self.meta: RawMeta | None = None

    def __enter__(self) -> RawReader:
        try:
            # LibRaw reports damaged data only on stderr. rawpy unpacks on the first access to the raw image: that
            # allocates the raw buffer, which a damaged file may not fill (zero_filled_allocations says why).
            with watch_stderr(self.path, LIBRAW_CORRUPT), zero_filled_allocations():
                self._raw = rawpy.imread(self.path)
                self.meta = _meta(self._raw)
                mosaic = self._raw.raw_image_visible
                if mosaic.dtype != np.uint16:
                    raise CorruptInputError(f"raw samples are {mosaic.dtype}, expected uint16")
                mosaic.flags.writeable = False  # LibRaw's memory: nobody may write into it
                self.mosaic = mosaic
        except rawpy.LibRawError as exc:
            self.close()
            raise _map_libraw_error(self.path, exc) from exc
        except CorruptInputError as exc:
            self.close()
            if self.path in str(exc):
                raise
            raise CorruptInputError(f"{self.path}: {exc}") from exc
        except Exception as exc:  # LibRaw's metadata, as rawpy hands it over, is not what _meta expects
            self.close()
            raise parser_boundary(self.path, "raw metadata (LibRaw)", exc) from exc
        if self.meta.white_level <= 0 or self.mosaic.size == 0:
            self.close()
            raise NoRawDataError(
                f"{self.path}: LibRaw reports an empty raw image (white level {self.meta.white_level})"
            )
        return self

    def _develop(self, linear: bool) -> np.ndarray:
        if self._raw is None:
            raise ValueError(f"{self.path}: developed after close()")
        try:
            image = self._raw.postprocess(**postprocess_kwargs(develop_params(self.cfg, linear=linear)))
        except rawpy.LibRawError as exc:
            raise _map_libraw_error(self.path, exc) from exc
        if image.ndim != 3 or image.shape[2] != 3:
            raise CorruptInputError(f"{self.path}: developed image has shape {image.shape}, expected (H, W, 3)")
        return image

    def develop(self) -> np.ndarray:
        """(H', W', 3) uint8 with ``develop_params(cfg)``."""
        return self._develop(linear=False)

    def develop_linear(self) -> np.ndarray:
        """(H', W', 3) uint16 linear RGB (gamma 1, no auto-brightening)."""
        return self._develop(linear=True)

    @property
    def params(self) -> dict[str, Any]:
        return {
            "develop": develop_params(self.cfg),
            "linear16": develop_params(self.cfg, linear=True) if self.cfg.linear16 else None,
            "libraw": ".".join(str(v) for v in rawpy.libraw_version),
        }

    def close(self) -> None:
        if self._raw is not None:
            self._raw.close()
            self._raw = None

    def __exit__(self, *exc: object) -> None:
        self.close()


def decode_raw(path: str | os.PathLike[str], cfg: RawConfig) -> DecodedRaw:
    """Decode one raw file completely. Raises an ``InputError`` subclass naming the file on any decoder failure."""
    with RawReader(path, cfg) as reader:
        image = reader.develop()
        linear = reader.develop_linear() if cfg.linear16 else None
        assert reader.mosaic is not None and reader.meta is not None  # set on entering
        return DecodedRaw(
            mosaic=reader.mosaic.copy(), image=image, linear16=linear, meta=reader.meta, params=reader.params
        )
