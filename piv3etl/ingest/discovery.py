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

import dataclasses
import errno
import os
import re
import stat
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from datetime import datetime
from pathlib import Path, PurePosixPath
from typing import Any

from piv3etl.decode.sniff import IMAGE_FORMATS, RAW_FORMATS, VIDEO_FORMATS, ZED_VIDEO_FORMATS, sniff
from piv3etl.decode.timestamps import parse_exif_datetime
from piv3etl.errors import InputError, UnreadableEntryError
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

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> InputFile:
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


def describe_file(
    root: Path, abspath: Path, *, known: dict[str, tuple[int, int, str]] | None = None, max_pixels: int = 250_000_000
) -> InputFile:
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
        path=rel,
        sha256=digest,
        size_bytes=st.st_size,
        mtime_ns=st.st_mtime_ns,
        format=sniffed.format,
        camera=camera,
        camera_source=source,
        scene=scene_of(rel, index),
        pair_index=index,
        role=role,
        status=status,
        make=sniffed.make,
        model=sniffed.model,
        capture_time=parse_exif_datetime(sniffed.exif_datetime, sniffed.exif_subsec),
        exif_offset=sniffed.exif_offset,
        orientation=sniffed.orientation,
        error_type=type(error).__name__ if error else None,
        error_message=str(error) if error else None,
    )


@dataclass(frozen=True)
class Skipped:
    """An entry of the tree that was not read, and why (``error``: an ``UnreadableEntryError``)."""

    path: str  # relative to the root, POSIX; bytes that are not UTF-8 shown as \xNN
    error: InputError


def _shown(path: Path, root: Path) -> str:
    """``path`` relative to ``root`` as text that can be stored: undecodable name bytes as \\xNN escapes."""
    return os.fsencode(path.relative_to(root).as_posix()).decode("utf-8", "backslashreplace")


def _valid_name(name: str) -> bool:
    try:
        name.encode("utf-8")
        return True
    except UnicodeEncodeError:  # os.scandir hands undecodable bytes over as lone surrogates
        return False


def _link_problem(path: Path, root: Path, excluded: list[Path]) -> tuple[Path | None, str | None]:
    """(target file inside the capture, None) for a link to follow, else (None, why it is not followed)."""
    try:
        os.stat(path)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            return None, "symlink loop (the links point at each other): not followed"
        return None, f"dangling symlink to {os.readlink(path)!r} (no such file): not followed"
    target = Path(os.path.realpath(path))
    if not target.is_relative_to(root):
        return None, f"symlink to {target}, outside the capture: not followed (copy the file in to ingest it)"
    if any(target.is_relative_to(e) for e in excluded):
        return None, "symlink into the store: not followed"
    if target.is_dir():
        return None, "symlink to a directory inside the capture: not followed (its files are read where they are)"
    if not target.is_file():
        return None, "symlink to something that is not a regular file: not followed"
    return target, None


def walk_files(
    root: Path, *, exclude: list[Path] | None = None, on_skip: Callable[[Skipped], None] | None = None
) -> Iterator[tuple[Path, Path | None]]:
    """(path, link target) for every regular file under ``root`` in sorted order; the target is set for a symlink
    to a file inside ``root`` (read once, under the target's own name). Whatever cannot or should not be read (see
    ``UnreadableEntryError``) goes to ``on_skip`` and the walk goes on. Iterative: any depth."""
    root = root.resolve()
    excluded = [e.resolve() for e in (exclude or [])]
    skip = on_skip or (lambda _: None)
    stack = [root]
    while stack:
        here = stack.pop()
        try:
            with os.scandir(here) as it:
                entries = sorted(it, key=lambda e: e.name)
        except OSError as exc:
            skip(
                Skipped(
                    _shown(here, root),
                    UnreadableEntryError(
                        f"{_shown(here, root)}/: directory cannot be read ({exc.strerror or exc}); "
                        "nothing under it was ingested"
                    ),
                )
            )
            continue
        subdirs = []
        for entry in entries:
            path = Path(entry.path)
            shown = _shown(path, root)
            if not _valid_name(entry.name):
                skip(
                    Skipped(
                        shown,
                        UnreadableEntryError(
                            f"{shown}: the name is not valid UTF-8 (undecodable bytes shown as \\xNN); rename the file "
                            "to ingest it"
                        ),
                    )
                )
                continue
            try:
                if entry.is_symlink():
                    target, why = _link_problem(path, root, excluded)
                    if why:
                        skip(Skipped(shown, UnreadableEntryError(f"{shown}: {why}")))
                    else:
                        yield path, target
                elif entry.is_dir(follow_symlinks=False):
                    if path.resolve() not in excluded:
                        subdirs.append(path)
                elif entry.is_file(follow_symlinks=False):
                    yield path, None
                else:
                    kind = _special_kind(entry.stat(follow_symlinks=False).st_mode)
                    skip(Skipped(shown, UnreadableEntryError(f"{shown}: a {kind}, not a regular file: not read")))
            except OSError as exc:  # vanished or unreadable while we looked at it
                skip(Skipped(shown, UnreadableEntryError(f"{shown}: cannot be examined ({exc.strerror or exc})")))
        stack.extend(reversed(subdirs))  # depth first, in name order


def _special_kind(mode: int) -> str:
    for test, name in (
        (stat.S_ISFIFO, "FIFO (named pipe)"),
        (stat.S_ISSOCK, "socket"),
        (stat.S_ISCHR, "character device"),
        (stat.S_ISBLK, "block device"),
    ):
        if test(mode):
            return name
    return "special file"


def discover(
    root: str | os.PathLike[str],
    *,
    exclude: list[Path] | None = None,
    known: dict[str, tuple[int, int, str]] | None = None,
    max_pixels: int = 250_000_000,
    on_file: Callable[[InputFile], None] | None = None,
    on_skip: Callable[[Skipped], None] | None = None,
) -> list[InputFile]:
    """Describe every file under ``root`` (see module doc). ``on_file`` is called after each file (progress);
    ``on_skip`` for each entry that was not read (see ``walk_files``), and for files that cannot be opened. A
    symlink to a file inside the capture is listed as ``ignored`` with its target's description: the content is
    read once, under the target's name."""
    root = Path(root).resolve()
    if not root.is_dir():
        raise FileNotFoundError(f"input root {root} is not a directory")
    skip = on_skip or (lambda _: None)
    found, by_target, links = [], {}, []
    for path, target in walk_files(root, exclude=exclude, on_skip=skip):
        if target is not None:
            links.append((path, target))
            continue
        try:
            item = describe_file(root, path, known=known, max_pixels=max_pixels)
        except OSError as exc:  # no read permission, or gone since the walk saw it
            shown = _shown(path, root)
            skip(Skipped(shown, UnreadableEntryError(f"{shown}: cannot be read ({exc.strerror or exc})")))
            continue
        found.append(item)
        by_target[path] = item
        if on_file:
            on_file(item)
    for path, target in links:
        described = by_target.get(target)
        rel = path.relative_to(root).as_posix()
        if described is None:
            skip(
                Skipped(
                    rel,
                    UnreadableEntryError(
                        f"{rel}: symlink to {target.relative_to(root).as_posix()}, which was not read: not followed"
                    ),
                )
            )
            continue
        found.append(
            dataclasses.replace(
                described, path=rel, status="ignored", role="unknown", error_type=None, error_message=None
            )
        )
    return found
