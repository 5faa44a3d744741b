"""Minimal, bounded TIFF/EXIF header reader (TIFF, DNG, CR2, NEF and the EXIF block inside JPEG APP1).

Reads only the IFD entries we use: camera make/model, capture time, image geometry and the byte ranges of the image
data. Nothing here decodes pixels; it exists so that discovery can identify files by content and so that truncated
files and absurd headers are caught before LibRaw sees them. Every loop is bounded, so hostile headers cannot make it
spin or allocate without limit.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from typing import Any, BinaryIO

from piv3etl.errors import CorruptInputError

# A tag's value as read: a number, text, bytes or a tuple of numbers; the parser checks what it uses.
TagValue = Any

_TYPE_SIZE = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 6: 1, 7: 1, 8: 2, 9: 4, 10: 8, 11: 4, 12: 8, 13: 4}
_TYPE_CODE = {1: "B", 3: "H", 4: "I", 6: "b", 7: "B", 8: "h", 9: "i", 11: "f", 12: "d", 13: "I"}

TAG_NEW_SUBFILE_TYPE = 254
TAG_WIDTH, TAG_HEIGHT, TAG_BITS, TAG_COMPRESSION, TAG_PHOTOMETRIC = 256, 257, 258, 259, 262
TAG_MAKE, TAG_MODEL, TAG_STRIP_OFFSETS, TAG_ORIENTATION, TAG_STRIP_BYTES = 271, 272, 273, 274, 279
TAG_DATETIME, TAG_TILE_OFFSETS, TAG_TILE_BYTES, TAG_SUBIFDS = 306, 324, 325, 330
TAG_EXIF_IFD, TAG_DATETIME_ORIGINAL, TAG_OFFSET_TIME_ORIGINAL, TAG_SUBSEC_ORIGINAL = 34665, 36867, 36881, 37521
TAG_DNG_VERSION, TAG_UNIQUE_MODEL = 50706, 50708
TAG_CFA_REPEAT, TAG_CFA_PATTERN, TAG_BLACK_LEVEL, TAG_WHITE_LEVEL = 33421, 33422, 50714, 50717
TAG_COLOR_MATRIX1, TAG_AS_SHOT_NEUTRAL = 50721, 50728
PHOTOMETRIC_CFA, PHOTOMETRIC_LINEAR_RAW = 32803, 34892

_WANTED = {
    TAG_NEW_SUBFILE_TYPE,
    TAG_WIDTH,
    TAG_HEIGHT,
    TAG_BITS,
    TAG_COMPRESSION,
    TAG_PHOTOMETRIC,
    TAG_MAKE,
    TAG_MODEL,
    TAG_STRIP_OFFSETS,
    TAG_ORIENTATION,
    TAG_STRIP_BYTES,
    TAG_DATETIME,
    TAG_TILE_OFFSETS,
    TAG_TILE_BYTES,
    TAG_SUBIFDS,
    TAG_EXIF_IFD,
    TAG_DATETIME_ORIGINAL,
    TAG_OFFSET_TIME_ORIGINAL,
    TAG_SUBSEC_ORIGINAL,
    TAG_DNG_VERSION,
    TAG_UNIQUE_MODEL,
    TAG_CFA_REPEAT,
    TAG_CFA_PATTERN,
    TAG_BLACK_LEVEL,
    TAG_WHITE_LEVEL,
    TAG_COLOR_MATRIX1,
    TAG_AS_SHOT_NEUTRAL,
}
_MAX_IFDS = 64
_MAX_ENTRIES = 4096
_MAX_VALUES = 1 << 20  # strip/tile offset arrays of huge files stay well below this


@dataclass(frozen=True)
class TiffImage:
    """One image directory: geometry and where its pixel data lies in the file."""

    width: int
    height: int
    photometric: int | None
    subfile_type: int
    data_end: int  # largest offset + byte count over its strips/tiles (0 when it has none)
    data_bytes: int


@dataclass(frozen=True)
class TiffInfo:
    """What a TIFF-structured header says. ``variant`` is ``cr2`` for Canon CR2, else ``tiff``."""

    byte_order: str
    variant: str
    make: str | None
    model: str | None
    datetime_original: str | None
    subsec_original: str | None
    offset_time_original: str | None
    datetime: str | None
    orientation: int | None
    dng_version: tuple[int, ...] | None
    images: tuple[TiffImage, ...] = field(default_factory=tuple)
    cfa_pattern: tuple[int, ...] | None = None

    @property
    def is_dng(self) -> bool:
        return self.dng_version is not None

    @property
    def raw_images(self) -> tuple[TiffImage, ...]:
        return tuple(i for i in self.images if i.photometric in (PHOTOMETRIC_CFA, PHOTOMETRIC_LINEAR_RAW))

    @property
    def largest_image(self) -> TiffImage | None:
        return max(self.images, key=lambda i: i.width * i.height, default=None)


class _Reader:
    def __init__(self, fh: BinaryIO, base: int, size: int, endian: str, where: str):
        self.fh, self.base, self.size, self.endian, self.where = fh, base, size, endian, where

    def read(self, offset: int, n: int) -> bytes:
        if offset < 0 or n < 0 or offset + n > self.size:
            raise CorruptInputError(
                f"{self.where}: TIFF header points outside the file (offset {offset}, {n} bytes, size {self.size})"
            )
        self.fh.seek(self.base + offset)
        data = self.fh.read(n)
        if len(data) != n:
            raise CorruptInputError(f"{self.where}: file ended while reading the TIFF header at offset {offset}")
        return data

    def unpack(self, fmt: str, offset: int) -> tuple[Any, ...]:
        return struct.unpack(self.endian + fmt, self.read(offset, struct.calcsize(self.endian + fmt)))


def _read_value(r: _Reader, typ: int, count: int, value_field_offset: int) -> TagValue:
    size = _TYPE_SIZE.get(typ)
    if size is None or count > _MAX_VALUES:
        return None
    total = size * count
    offset = value_field_offset if total <= 4 else r.unpack("I", value_field_offset)[0]
    raw = r.read(offset, total)
    if typ == 2:
        return raw.split(b"\x00", 1)[0].decode("latin-1").strip()
    if typ in (5, 10):
        ints = struct.unpack(r.endian + ("I" if typ == 5 else "i") * (2 * count), raw)
        return tuple(n / d if d else 0.0 for n, d in zip(ints[::2], ints[1::2]))
    return struct.unpack(r.endian + _TYPE_CODE[typ] * count, raw)


def _read_ifd(r: _Reader, offset: int) -> tuple[dict[int, TagValue], int]:
    (n,) = r.unpack("H", offset)
    if n > _MAX_ENTRIES:
        raise CorruptInputError(f"{r.where}: TIFF directory at offset {offset} claims {n} entries")
    tags: dict[int, TagValue] = {}
    for i in range(n):
        entry = offset + 2 + 12 * i
        tag, typ, count = r.unpack("HHI", entry)
        if tag in _WANTED:
            tags[tag] = _read_value(r, typ, count, entry + 8)
    (next_offset,) = r.unpack("I", offset + 2 + 12 * n)
    return tags, next_offset


def _first(value: TagValue) -> Any:
    if isinstance(value, tuple):
        return value[0] if value else None
    return value


def _image_of(tags: dict[int, TagValue]) -> TiffImage | None:
    width, height = _first(tags.get(TAG_WIDTH)), _first(tags.get(TAG_HEIGHT))
    offsets = tags.get(TAG_TILE_OFFSETS) or tags.get(TAG_STRIP_OFFSETS) or ()
    counts = tags.get(TAG_TILE_BYTES) or tags.get(TAG_STRIP_BYTES) or ()
    if width is None and height is None and not offsets:
        return None
    ends = [int(o) + int(c) for o, c in zip(offsets, counts)]
    return TiffImage(
        width=int(width or 0),
        height=int(height or 0),
        photometric=_first(tags.get(TAG_PHOTOMETRIC)),
        subfile_type=int(_first(tags.get(TAG_NEW_SUBFILE_TYPE)) or 0),
        data_end=max(ends, default=0),
        data_bytes=sum(int(c) for c in counts),
    )


def parse_tiff(fh: BinaryIO, *, size: int, base: int = 0, where: str = "<file>") -> TiffInfo:
    """Parse the TIFF structure starting at ``base`` in ``fh`` (``size`` bytes from there).

    Raises ``CorruptInputError`` naming ``where`` when the structure is unreadable.
    """
    head = _Reader(fh, base, size, "<", where).read(0, 8) if size >= 8 else b""
    if head[:4] == b"II*\x00":
        endian = "<"
    elif head[:4] == b"MM\x00*":
        endian = ">"
    else:
        raise CorruptInputError(f"{where}: not a TIFF structure (starts with {head[:4]!r})")
    r = _Reader(fh, base, size, endian, where)
    # CR2 is a TIFF whose header carries "CR" and a major version right after the first IFD offset.
    variant = "cr2" if size >= 12 and r.read(8, 2) == b"CR" else "tiff"
    first = r.unpack("I", 4)[0]

    collected: list[dict[int, TagValue]] = []
    seen: set[int] = set()
    queue = [first]
    exif: dict[int, TagValue] = {}
    while queue and len(seen) < _MAX_IFDS:
        off = queue.pop(0)
        if off == 0 or off in seen:
            continue
        seen.add(off)
        tags, nxt = _read_ifd(r, off)
        collected.append(tags)
        queue.append(nxt)
        queue.extend(int(s) for s in (tags.get(TAG_SUBIFDS) or ())[:16])
        exif_off = _first(tags.get(TAG_EXIF_IFD))
        if exif_off and exif_off not in seen and not exif:
            seen.add(int(exif_off))
            exif, _ = _read_ifd(r, int(exif_off))

    def pick(tag: int) -> Any:
        for tags in (*collected, exif):
            if tag in tags and tags[tag] not in (None, ""):
                return tags[tag]
        return None

    def pick_exif_first(tag: int) -> Any:
        return exif.get(tag) if exif.get(tag) else pick(tag)

    dng = pick(TAG_DNG_VERSION)
    images = tuple(i for i in (_image_of(t) for t in collected) if i is not None)
    return TiffInfo(
        byte_order=endian,
        variant=variant,
        make=_str_or_none(pick(TAG_MAKE)),
        model=_str_or_none(pick(TAG_MODEL)) or _str_or_none(pick(TAG_UNIQUE_MODEL)),
        datetime_original=_str_or_none(pick_exif_first(TAG_DATETIME_ORIGINAL)),
        subsec_original=_str_or_none(pick_exif_first(TAG_SUBSEC_ORIGINAL)),
        offset_time_original=_str_or_none(pick_exif_first(TAG_OFFSET_TIME_ORIGINAL)),
        datetime=_str_or_none(pick(TAG_DATETIME)),
        orientation=_first(pick(TAG_ORIENTATION)),
        dng_version=tuple(int(v) for v in dng) if isinstance(dng, tuple) else None,
        images=images,
        cfa_pattern=tuple(int(v) for v in pick(TAG_CFA_PATTERN)) if isinstance(pick(TAG_CFA_PATTERN), tuple) else None,
    )


def _str_or_none(value: object) -> str | None:
    if isinstance(value, str):
        return value.strip() or None
    return None
