"""The parsers we wrote ourselves, as fuzz targets: each takes bytes, runs the parser's public entry point on them
and returns normally or raises one of our errors. Anything else escaping is a bug (a crash for the fuzzers), and
so is a ``ParserError``: that is the boundary's catch-all for an internal exception, which keeps the run going but
names neither the field nor the offset, so the parser itself should have checked.

Shared by the hypothesis mutation tests (``tests/property/test_parser_fuzz.py``, always in CI) and the
coverage-guided atheris harness (``tests/fuzz/atheris_parsers.py``: a short budget in CI, ``make fuzz`` by hand).
Seeds are real files: the sample capture's and the shared corpus's.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path

from piv3etl.decode.sniff import sniff
from piv3etl.decode.svo2 import probe_svo2
from piv3etl.decode.timestamps import parse_time_txt
from piv3etl.decode.video import probe
from piv3etl.decode.zed_calib import read_calibration
from piv3etl.errors import InputError, ParserError

_SCRATCH = Path(tempfile.mkdtemp(prefix="piv3etl-fuzz-"))


def _as_file(name: str, data: bytes) -> Path:
    path = _SCRATCH / f"{os.getpid()}-{name}"
    path.write_bytes(data)
    return path


def _sniff(name: str) -> Callable[[bytes], None]:
    def target(data: bytes) -> None:
        result = sniff(_as_file(name, data))  # never raises for content: the problem is in .error
        assert result.error is None or isinstance(result.error, InputError), result.error
        if isinstance(result.error, ParserError):
            raise AssertionError(f"the parser boundary caught an internal error: {result.error}")

    return target


def _path_parser(name: str, parse: Callable[[Path], object]) -> Callable[[bytes], None]:
    def target(data: bytes) -> None:
        try:
            parse(_as_file(name, data))
        except ParserError:
            raise
        except InputError:
            pass

    return target


def _time_txt(data: bytes) -> None:
    try:
        parse_time_txt(data.decode("utf-8", "replace"), where="time.txt")  # as the planner reads it
    except ParserError:
        raise
    except InputError:
        pass


# name → (target, seed files relative to a sample capture or the corpus, by suffix/name)
TARGETS: dict[str, Callable[[bytes], None]] = {
    "sniff_tiff": _sniff("x.dng"),  # TIFF/EXIF reader (DNG, CR2, NEF)
    "sniff_jpeg": _sniff("x.jpg"),  # JPEG markers + EXIF
    "sniff_video": _sniff("x.mov"),
    "zed_conf": _path_parser("SN1.conf", read_calibration),
    "calib_txt": _path_parser("calib.txt", read_calibration),
    "time_txt": _time_txt,
    "svo2": _path_parser("x.svo2", probe_svo2),
    "ffmpeg_probe": _path_parser("x.mp4", probe),
}
SEED_GLOBS: dict[str, tuple[str, ...]] = {
    "sniff_tiff": ("*.dng", "*.CR2", "*.cr2", "*.nef"),
    "sniff_jpeg": ("*.jpg", "*.JPG"),
    "sniff_video": ("*.MOV", "*.mov", "*.mp4"),
    "zed_conf": ("*.conf",),
    "calib_txt": ("calib.txt",),
    "time_txt": ("time.txt",),
    "svo2": ("*.svo2",),
    "ffmpeg_probe": ("*.MOV", "*.mp4"),
}
MAX_SEED_BYTES = 4 << 20


def seeds(name: str, roots: list[Path], limit: int = 6) -> list[bytes]:
    """Up to ``limit`` real files for a target, smallest first (fuzzing is faster on small inputs)."""
    found = sorted(
        {
            p
            for root in roots
            if root.is_dir()
            for g in SEED_GLOBS[name]
            for p in root.rglob(g)
            if p.is_file() and 0 < p.stat().st_size <= MAX_SEED_BYTES
        },
        key=lambda p: p.stat().st_size,
    )
    return [p.read_bytes() for p in found[:limit]]
