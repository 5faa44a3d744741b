"""Input files as local paths, wherever the capture lives: a local tree as it is, an S3 prefix streamed to disk.

LibRaw needs a file (or all bytes in memory) and ffmpeg seeks in MOV/MP4 files (their index may sit at the end),
so an input on object storage is streamed — block by block, never whole in memory — into a private temporary
directory on the worker that needs it, checked (size and sha256 against what planning recorded: an object that
vanished, was truncated or replaced meanwhile is an ``InputReadError``, i.e. a ``failures`` row), used, and
removed. A worker SIGKILLed mid-task cannot remove its directory; directories are named after their process, and
the next ``LocalInputs`` on that host removes those whose process is gone.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
import uuid
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from piv3etl.errors import InputReadError
from piv3etl.store.location import Location, as_location
from piv3etl.store.lock import pid_alive

TEMP_PARENT = "piv3etl-inputs"


def sweep_orphans(parent: Path) -> int:
    """Remove the input directories of processes that died (``<pid>-<hex>``). Returns how many."""
    removed = 0
    for entry in parent.iterdir() if parent.is_dir() else ():
        pid = entry.name.split("-", 1)[0]
        if pid.isdigit() and int(pid) != os.getpid() and not pid_alive(int(pid)):
            shutil.rmtree(entry, ignore_errors=True)
            removed += 1
    return removed


class LocalInputs:
    """``with LocalInputs(root, [(relpath, sha256, size), ...]) as local_root:`` — ``local_root / relpath`` exists.

    For a local root this is the root itself (nothing copied). ``tmp_dir`` defaults to the process's ``TMPDIR``."""

    def __init__(
        self,
        root: str | os.PathLike[str] | Location,
        files: Iterable[tuple[str, str | None, int | None]],
        tmp_dir: str | os.PathLike[str] | None = None,
    ):
        self.root = as_location(root)
        self.files = list(files)
        self._tmp_parent = Path(tmp_dir or tempfile.gettempdir()) / TEMP_PARENT
        self._dir: Path | None = None

    def __enter__(self) -> Path:
        if self.root.is_local:
            return self.root.path
        self._tmp_parent.mkdir(parents=True, exist_ok=True)
        sweep_orphans(self._tmp_parent)
        self._dir = self._tmp_parent / f"{os.getpid()}-{uuid.uuid4().hex[:12]}"
        self._dir.mkdir()
        try:
            for rel, sha256, size in self.files:
                fetch_checked(self.root / rel, self._dir / rel, rel, sha256, size)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self._dir

    def __exit__(self, *exc: object) -> None:
        if self._dir is not None:
            shutil.rmtree(self._dir, ignore_errors=True)
            self._dir = None


def fetch_checked(obj: Location, target: Path, rel: str, sha256: str | None, size: int | None) -> None:
    """Stream ``obj`` into ``target``, hashing as it goes; refuse what differs from the planned size and hash."""
    target.parent.mkdir(parents=True, exist_ok=True)
    h, n = hashlib.sha256(), 0
    try:
        with open(target, "wb") as fh:
            for block in obj.iter_chunks():
                h.update(block)
                n += len(block)
                fh.write(block)
    except FileNotFoundError as exc:
        raise InputReadError(
            f"{obj}: the input object disappeared after it was planned; the next run retries it if it comes back"
        ) from exc
    if size is not None and n != size:
        raise InputReadError(
            f"{obj}: read {n} bytes, the object had {size} when the run was planned (truncated "
            "or replaced while the run ran)"
        )
    if sha256 is not None and h.hexdigest() != sha256:
        raise InputReadError(
            f"{obj}: content changed since the run was planned (sha256 differs); the next run ingests the new content"
        )


def unit_files(unit: Any) -> list[tuple[str, str | None, int | None]]:
    """(relpath, sha256, size) of every input a unit reads: its primary, companion and calibration files."""
    files = [unit.primary, unit.companion, unit.calibration]
    return [(f.path, f.sha256, f.size_bytes) for f in files if f is not None]
