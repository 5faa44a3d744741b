"""Capture times: EXIF date strings and the dataset's ``time.txt``.

``time.txt`` (PIV3CAMS layout, ``IMAGE_DATA/time.txt``) has one capture per line::

    # pairing index (or file stem)   capture time (camera clock)
    000001  2019-07-12 15:32:10.250
    Canon_000002,2019:07:12 15:33:01

Fields are separated by whitespace, a comma or a tab; the time may use ``-`` or ``:`` in the date, ``T`` or a
space between date and time, and a fractional second. A first field that is a file stem (``Canon_000002``) makes the
entry camera-specific; a bare index applies to every camera. Lines starting with ``#`` and a header line are skipped.
"""

from __future__ import annotations

import re
from datetime import datetime

from piv3etl.errors import CorruptInputError, guarded_parser

_EXIF_RE = re.compile(
    r"^\s*(\d{4})[:\-./](\d{2})[:\-./](\d{2})[ T_](\d{2})[:\-.](\d{2})[:\-.](\d{2})(?:[.,](\d{1,9}))?\s*$"
)
_INDEX_RE = re.compile(r"(?<!\d)(\d{6})(?!\d)")


def parse_exif_datetime(text: str | None, subsec: str | None = None) -> datetime | None:
    """'YYYY:MM:DD HH:MM:SS' (+ SubSecTime digits) → naive datetime (camera clock). None when absent or invalid."""
    if not text:
        return None
    m = _EXIF_RE.match(text)
    if not m:
        return None
    year, month, day, hour, minute, second, frac = m.groups()
    digits = frac or (subsec.strip() if subsec and subsec.strip().isdigit() else "")
    micro = int((digits + "000000")[:6]) if digits else 0
    try:
        return datetime(int(year), int(month), int(day), int(hour), int(minute), int(second), micro)
    except ValueError:
        return None  # e.g. "0000:00:00 00:00:00", which cameras write when the clock was never set


@guarded_parser("time.txt parser")
def parse_time_txt(text: str, where: str = "time.txt") -> dict[tuple[str | None, str], datetime]:
    """Parse ``time.txt`` → {(camera or None, pairing index): time}. Raises when no line is usable."""
    entries: dict[tuple[str | None, str], datetime] = {}
    bad = 0
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = [f for f in re.split(r"[,\t]|\s{2,}", line) if f.strip()]
        if len(fields) < 2:
            fields = line.split(None, 1)
        if len(fields) < 2:
            bad += 1
            continue
        key, stamp = fields[0].strip(), " ".join(f.strip() for f in fields[1:])
        when = parse_exif_datetime(stamp)
        m = _INDEX_RE.search(key)
        if when is None or m is None:
            if key.isdigit() and when is not None:
                entries[(None, key.zfill(6))] = when
            else:
                bad += 1
            continue
        prefix = key[: m.start()].strip("_- ").lower()
        camera = {"canon": "canon", "p20": "p20", "huawei": "p20", "zed": "zed"}.get(prefix) if prefix else None
        entries[(camera, m.group(1))] = when
    if not entries:
        raise CorruptInputError(f"{where}: no line of the form '<index> <YYYY-MM-DD HH:MM:SS[.fff]>' ({bad} unusable)")
    return entries


def lookup_time(entries: dict[tuple[str | None, str], datetime], camera: str, index: str | None) -> datetime | None:
    if index is None:
        return None
    return entries.get((camera, index)) or entries.get((None, index))
