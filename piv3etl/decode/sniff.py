"""Identify a file's format from its content (magic bytes and header structure), never from its name alone.

``sniff(path)`` returns a ``Sniffed`` record with the format, the header metadata we could read (make, model,
capture time, dimensions) and, when the content is unusable, the error that explains why. It reads headers only.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

from piv3etl.decode.tiffmeta import PHOTOMETRIC_CFA, PHOTOMETRIC_LINEAR_RAW, TiffInfo, parse_tiff
from piv3etl.errors import (
    CorruptInputError,
    EmptyInputError,
    ExtensionMismatchError,
    InputError,
    NoRawDataError,
    Piv3Error,
    UnsupportedFormatError,
    parser_boundary,
)

RAW_FORMATS = frozenset({"cr2", "dng", "nef"})
IMAGE_FORMATS = RAW_FORMATS | {"jpeg", "png"}
VIDEO_FORMATS = frozenset({"mov", "mp4"})
ZED_VIDEO_FORMATS = frozenset({"svo", "svo2"})

# Which content formats each extension may legitimately hold.
EXTENSION_FORMATS: dict[str, frozenset[str]] = {
    ".cr2": frozenset({"cr2"}),
    ".dng": frozenset({"dng"}),
    ".nef": frozenset({"nef"}),
    ".jpg": frozenset({"jpeg"}),
    ".jpeg": frozenset({"jpeg"}),
    ".png": frozenset({"png"}),
    ".mov": frozenset({"mov", "mp4"}),
    ".mp4": frozenset({"mp4", "mov"}),
    ".svo2": frozenset({"svo2"}),
    ".svo": frozenset({"svo", "svo2"}),
    ".tif": frozenset({"tiff", "dng"}),
    ".tiff": frozenset({"tiff", "dng"}),
}
_MP4_BOXES = {b"ftyp", b"moov", b"mdat", b"wide", b"free", b"skip", b"pnot"}
_HEADER_BYTES = 64


@dataclass(frozen=True)
class Sniffed:
    """What the content of one file is. ``error`` is set when the file cannot be ingested as it stands."""

    format: str
    make: str | None = None
    model: str | None = None
    exif_datetime: str | None = None  # EXIF "YYYY:MM:DD HH:MM:SS"
    exif_subsec: str | None = None
    exif_offset: str | None = None
    width: int | None = None
    height: int | None = None
    orientation: int | None = None
    error: Piv3Error | None = None  # an InputError, or what the parser boundary made of an internal one


def _check_pixels(where: str, width: int, height: int, max_pixels: int) -> None:
    if width * height > max_pixels:
        raise CorruptInputError(
            f"{where}: header claims an image of {width}×{height} pixels, beyond the limit of "
            f"{max_pixels / 1e6:.0f} MP (config raw.max_megapixels); the header is corrupt"
        )


def _jpeg_info(fh: BinaryIO, size: int, where: str, max_pixels: int) -> Sniffed:
    """Walk JPEG markers up to the start of scan: EXIF (APP1) and frame size (SOFn); check the end marker."""
    fh.seek(2)
    exif: TiffInfo | None = None
    width = height = None
    steps = 0
    while steps < 512:
        steps += 1
        marker = fh.read(2)
        if len(marker) < 2 or marker[0] != 0xFF:
            raise CorruptInputError(f"{where}: JPEG marker structure is broken after {fh.tell()} bytes")
        code = marker[1]
        if code == 0xD9 or code == 0xDA:
            break
        if code == 0x01 or 0xD0 <= code <= 0xD7:
            continue
        length_bytes = fh.read(2)
        if len(length_bytes) < 2:
            raise CorruptInputError(f"{where}: JPEG ends inside a segment header")
        (length,) = struct.unpack(">H", length_bytes)
        start = fh.tell()
        if code == 0xE1 and exif is None and length > 8:
            if fh.read(6) == b"Exif\x00\x00":
                try:
                    exif = parse_tiff(fh, size=length - 8, base=start + 6, where=f"{where} (EXIF)")
                except CorruptInputError:
                    exif = None  # a damaged EXIF block is not a damaged image; the time falls back to time.txt
        elif code in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
            fh.seek(start + 1)
            dims = fh.read(4)
            if len(dims) < 4:
                raise CorruptInputError(f"{where}: JPEG ends inside its frame header (SOF at byte {start - 4})")
            height, width = struct.unpack(">HH", dims)
        fh.seek(start + length - 2)
    if width is None or height is None:
        raise CorruptInputError(f"{where}: JPEG has no frame header (SOF), so no image size")
    if width == 0 or height == 0:
        raise CorruptInputError(f"{where}: JPEG frame header gives a {width}×{height} image")
    _check_pixels(where, width, height, max_pixels)
    fh.seek(max(0, size - 4096))
    if b"\xff\xd9" not in fh.read():
        raise CorruptInputError(f"{where}: JPEG is truncated (no end-of-image marker in its last 4 KiB)")
    return Sniffed(
        format="jpeg",
        make=exif.make if exif else None,
        model=exif.model if exif else None,
        exif_datetime=(exif.datetime_original or exif.datetime) if exif else None,
        exif_subsec=exif.subsec_original if exif else None,
        exif_offset=exif.offset_time_original if exif else None,
        width=width,
        height=height,
        orientation=exif.orientation if exif else None,
    )


def _tiff_info(fh: BinaryIO, size: int, where: str, max_pixels: int) -> Sniffed:
    info = parse_tiff(fh, size=size, where=where)
    make = (info.make or "").lower()
    if info.variant == "cr2":
        fmt = "cr2"
    elif info.is_dng:
        fmt = "dng"
    elif make.startswith("nikon"):
        fmt = "nef"
    else:
        fmt = "tiff"
    base: dict[str, Any] = dict(
        make=info.make,
        model=info.model,
        exif_datetime=info.datetime_original or info.datetime,
        exif_subsec=info.subsec_original,
        exif_offset=info.offset_time_original,
        orientation=info.orientation,
    )
    largest = info.largest_image
    error: InputError | None = None
    for img in info.images:
        try:
            _check_pixels(where, img.width, img.height, max_pixels)
        except CorruptInputError as exc:
            error = exc
            break
    truncated = max((i.data_end for i in info.images), default=0)
    if error is None and fmt == "cr2":
        # A CR2 keeps its raw strip in its last directory, and it is most of the file. Publishers' cut-down test
        # files keep the headers and thumbnails only: their strip is missing or points past the end of the file.
        biggest = max((i.data_bytes for i in info.images), default=0)
        if truncated > size or biggest < size // 4:
            beyond = f"; its raw strip would end at byte {truncated:,}" if truncated > size else ""
            error = NoRawDataError(
                f"{where}: CR2 holds headers and a thumbnail but no raw image data ({size:,} bytes{beyond}); "
                f"the file was cut down or truncated — use the original from the camera card"
            )
    if error is None and truncated > size:
        error = CorruptInputError(
            f"{where}: truncated — image data runs to byte {truncated:,} but the file has {size:,} bytes"
        )
    if error is None and fmt == "dng" and not info.raw_images:
        error = NoRawDataError(f"{where}: DNG without a CFA or LinearRaw image directory (no raw image data)")
    if (
        fmt == "tiff"
        and error is None
        and any(i.photometric in (PHOTOMETRIC_CFA, PHOTOMETRIC_LINEAR_RAW) for i in info.images)
    ):
        fmt = "raw_tiff"  # an unnamed TIFF-based raw (ARW, PEF, ...): LibRaw may still read it
    return Sniffed(
        format=fmt,
        width=largest.width if largest else None,
        height=largest.height if largest else None,
        error=error,
        **base,
    )


def sniff_bytes_format(head: bytes) -> str:
    """Format from the first bytes alone (``unknown`` when nothing matches). Used for non-TIFF/JPEG formats."""
    if head.startswith(b"\x89MCAP0"):
        return "svo2"
    if head.startswith(b"\x89PNG\r\n\x1a\n"):
        return "png"
    if len(head) >= 12 and head[4:8] in _MP4_BOXES:
        if head[4:8] == b"ftyp":
            return "mov" if head[8:12] == b"qt  " else "mp4"
        return "mov"
    if head.startswith(b"\xff\xd8\xff"):
        return "jpeg"
    if head[:4] in (b"II*\x00", b"MM\x00*"):
        return "tiff"
    return "unknown"


def _text_format(path: Path, head: bytes) -> str:
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        return "unknown"
    name = path.name.lower()
    if "[LEFT_CAM_" in text or "[STEREO]" in text or (name.endswith(".conf") and "[" in text):
        return "zed_conf"
    if name in ("time.txt", "calib.txt", "pose.txt"):
        return name.replace(".", "_")
    return "text"


def sniff(path: str | os.PathLike[str], *, max_pixels: int = 250_000_000) -> Sniffed:
    """Identify ``path`` by content and cross-check its extension. Never raises for bad content: see ``.error``."""
    path = Path(path)
    where = str(path)
    size = path.stat().st_size
    ext = path.suffix.lower()
    if size == 0:
        return Sniffed(format="empty", error=EmptyInputError(f"{where}: file is empty (0 bytes)"))
    with open(path, "rb") as fh:
        head = fh.read(_HEADER_BYTES)
        fmt = sniff_bytes_format(head)
        try:
            if fmt == "jpeg":
                result = _jpeg_info(fh, size, where, max_pixels)
            elif fmt == "tiff":
                result = _tiff_info(fh, size, where, max_pixels)
            elif fmt == "unknown":
                fh.seek(0)
                result = Sniffed(format=_text_format(path, fh.read(4096)))
            else:
                result = Sniffed(format=fmt)
        except InputError as exc:
            result = Sniffed(format=fmt, error=exc)
        except Exception as exc:  # noqa: BLE001 - the parser boundary: any internal error means unreadable bytes
            result = Sniffed(format=fmt, error=parser_boundary(where, f"{fmt} header", exc))
    if ext == ".svo" and result.format == "unknown":
        # SVO v1 has no published signature; the extension plus "no other known content" is all there is.
        result = Sniffed(format="svo")
    allowed = EXTENSION_FORMATS.get(ext)
    if allowed is not None and result.format not in allowed and result.format not in ("unknown", "text"):
        described = (
            "a plain TIFF (not a raw: no DNGVersion, no CFA data)"
            if result.format == "tiff"
            else (f"{result.format.upper()}")
        )
        return Sniffed(
            format=result.format,
            make=result.make,
            model=result.model,
            exif_datetime=result.exif_datetime,
            width=result.width,
            height=result.height,
            error=ExtensionMismatchError(
                f"{where}: named {ext} but its content is {described}; rename it to match its content or "
                f"replace it with the real {ext.lstrip('.').upper()} file"
            ),
        )
    if allowed is not None and result.format in ("unknown", "text"):
        return Sniffed(
            format="unknown",
            error=CorruptInputError(
                f"{where}: named {ext} but its first bytes {head[:8]!r} match no {sorted(allowed)} signature"
            ),
        )
    if result.format == "tiff" and result.error is None:
        result = Sniffed(
            format="tiff",
            make=result.make,
            model=result.model,
            width=result.width,
            height=result.height,
            error=UnsupportedFormatError(
                f"{where}: plain TIFF image (no raw data); only raws (CR2/DNG/NEF), JPEG and PNG are ingested"
            ),
        )
    return result
