"""Walk an input root and describe every file: content format, camera, scene, pairing index, sha256.

Accepted layouts: the PIV3CAMS tree (``IMAGE_DATA/RAW/Canon/Canon_000001.CR2``, ``IMAGE_DATA/Compressed/P20/
P20_000001.jpg``, ``VIDEO_DATA/RAW/set01/...``) and a flat drop folder. The rules, in order:

- **format**: from the content (``decode.sniff``), cross-checked against the extension.
- **camera**: from metadata first (TIFF/EXIF Make: Canon → canon, HUAWEI → p20, Stereolabs → zed), then from the
  path (a folder or a file-name token ``canon``, ``p20``/``huawei``, ``zed``), else ``unknown``.
- **pairing index**: the last run of exactly six digits in the file name (``Canon_000001`` → ``000001``).
- **scene**: a ``setNN`` / ``scene*`` folder if the path has one, else ``set<NN>`` from a video named
  ``<Camera>_<NN>``, else the pairing index, else the file stem.
"""

from __future__ import annotations

import os
import re
from dataclasses import asdict, dataclass
from datetime import datetime
from pathlib import Path, PurePosixPath
from typing import Callable, Iterator

from piv3etl.decode.sniff import IMAGE_FORMATS, RAW_FORMATS, VIDEO_FORMATS, ZED_VIDEO_FORMATS, sniff
from piv3etl.decode.timestamps import parse_exif_datetime
from piv3etl.hashing import sha256_file

CAMERAS = ("canon", "p20", "zed", "unknown")
_INDEX_RE = re.compile(r"(?<!\d)(\d{6})(?!\d)")
_SCENE_DIR_RE = re.compile(r"^(set|scene)[_\-]?[A-Za-z0-9]+$", re.IGNORECASE)
_VIDEO_SET_RE = re.compile(r"^(canon|p20|huawei|zed)[_\-](\d{1,3})$", re.IGNORECASE)
_ZED_MAP_RE = re.compile(r"(^|/)(depth|confidence)(/|_)|_(depth|confidence)_")
_PATH_CAMERA_TOKENS = {"canon": "canon", "p20": "p20", "huawei": "p20", "zed": "zed"}


@dataclass(frozen=True)
class InputFile:
    """One discovered file. ``path`` is relative to the input root (POSIX separators)."""

    path: str
    sha256: str
    size_bytes: int
    mtime_ns: int
    format: str
    camera: str
    camera_source: str
    scene: str
    pair_index: str | None
    role: str
    status: str
    make: str | None = None
    model: str | None = None
    capture_time: datetime | None = None
    exif_offset: str | None = None
    orientation: int | None = None
    error_type: str | None = None
    error_message: str | None = None

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "InputFile":
        return cls(**data)


def pair_index_of(name: str) -> str | None:
    """The last run of exactly six digits in a file name (stem), or None."""
    found = _INDEX_RE.findall(PurePosixPath(name).stem)
    return found[-1] if found else None


def camera_from_metadata(make: str | None, model: str | None = None) -> str | None:
    m = (make or "").strip().lower()
    if m.startswith("canon"):
        return "canon"
    if m.startswith("huawei"):
        return "p20"
    if m.startswith("stereolabs"):
        return "zed"
    return None


def camera_from_path(relpath: str) -> str | None:
    """Camera named by a folder or by a token of the file name, nearest to the file first."""
    parts = PurePosixPath(relpath).parts
    for part in reversed([PurePosixPath(parts[-1]).stem, *parts[:-1]]):
        for token in re.split(r"[_\-\s.]+", part.lower()):
            if token in _PATH_CAMERA_TOKENS:
                return _PATH_CAMERA_TOKENS[token]
        if re.fullmatch(r"sn\d+", part.lower()):
            return "zed"
    return None


def scene_of(relpath: str, pair_index: str | None) -> str:
    parts = PurePosixPath(relpath).parts
    for part in reversed(parts[:-1]):
        if _SCENE_DIR_RE.match(part):
            return part.lower()
    stem = PurePosixPath(relpath).stem
    m = _VIDEO_SET_RE.match(stem)
    if m:
        return f"set{int(m.group(2)):02d}"
    return pair_index or stem


def role_of(fmt: str, has_error: bool) -> str:
    if fmt in RAW_FORMATS or fmt == "raw_tiff":
        return "raw"
    if fmt in IMAGE_FORMATS:
        return fmt
    if fmt in VIDEO_FORMATS:
        return "video"
    if fmt in ZED_VIDEO_FORMATS:
        return "zed_video"
    if fmt in ("zed_conf", "calib_txt"):
        return "calibration"
    if fmt == "time_txt":
        return "time"
    if fmt in ("text", "pose_txt"):
        return "text"
    return "unknown"


def describe_file(root: Path, abspath: Path, *, known: dict[str, tuple[int, int, str]] | None = None,
                  max_pixels: int = 250_000_000) -> InputFile:
    """Identify one file. ``known`` maps relpath → (size, mtime_ns, sha256) to skip re-hashing unchanged files."""
    rel = abspath.relative_to(root).as_posix()
    st = abspath.stat()
    cached = (known or {}).get(rel)
    if cached and cached[0] == st.st_size and cached[1] == st.st_mtime_ns:
        digest = cached[2]
    else:
        digest = sha256_file(abspath)
    sniffed = sniff(abspath, max_pixels=max_pixels)
    by_meta = camera_from_metadata(sniffed.make, sniffed.model)
    by_path = camera_from_path(rel)
    camera, source = (by_meta, "metadata") if by_meta else (by_path, "path") if by_path else ("unknown", "none")
    index = pair_index_of(rel)
    error = sniffed.error
    role = role_of(sniffed.format, error is not None)
    if role == "png" and camera == "zed" and _ZED_MAP_RE.search(rel.lower()):
        role = "zed_map"  # depth/confidence maps of an earlier export: outputs, not captures to ingest
    status = "failed" if error is not None else ("ignored" if role in ("text", "unknown", "zed_map") else "ok")
    return InputFile(
        path=rel, sha256=digest, size_bytes=st.st_size, mtime_ns=st.st_mtime_ns, format=sniffed.format,
        camera=camera, camera_source=source, scene=scene_of(rel, index), pair_index=index, role=role,
        status=status, make=sniffed.make, model=sniffed.model,
        capture_time=parse_exif_datetime(sniffed.exif_datetime, sniffed.exif_subsec),
        exif_offset=sniffed.exif_offset, orientation=sniffed.orientation,
        error_type=type(error).__name__ if error else None, error_message=str(error) if error else None,
    )


def walk_files(root: Path, *, exclude: list[Path] | None = None) -> Iterator[Path]:
    """Regular files under ``root`` in sorted order; symlinks are followed only when they stay inside ``root``."""
    root = root.resolve()
    excluded = [e.resolve() for e in (exclude or [])]
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        here = Path(dirpath)
        dirnames[:] = sorted(d for d in dirnames if (here / d).resolve() not in excluded)
        for name in sorted(filenames):
            path = here / name
            if path.is_symlink():
                target = path.resolve()
                if not target.is_relative_to(root) or not target.is_file():
                    continue
            if path.is_file():
                yield path


def discover(root: str | os.PathLike, *, exclude: list[Path] | None = None,
             known: dict[str, tuple[int, int, str]] | None = None, max_pixels: int = 250_000_000,
             on_file: Callable[[InputFile], None] | None = None) -> list[InputFile]:
    """Describe every file under ``root`` (see module doc). ``on_file`` is called after each file (progress)."""
    root = Path(root).resolve()
    if not root.is_dir():
        raise FileNotFoundError(f"input root {root} is not a directory")
    found = []
    for path in walk_files(root, exclude=exclude):
        item = describe_file(root, path, known=known, max_pixels=max_pixels)
        found.append(item)
        if on_file:
            on_file(item)
    return found
