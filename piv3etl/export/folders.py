"""How every export writes: folders committed by rename, files written under a temporary name, the lineage file,
and the refusal to write into a folder that holds something else.

A reader of an export never sees a half-written folder: a folder (one set) is filled under a hidden temporary
sibling and renamed into place, replacing an older version of itself in two renames (old aside, new in); a killed
export leaves only hidden ``.*.partial`` / ``.*.old`` siblings, which the next run removes. ``piv3etl.json`` at the
export's root says what it was made from (``StoreSelection.lineage``) and which folder holds which set at which
fingerprint, so a rerun rewrites only the sets whose rows or options changed.
"""

from __future__ import annotations

import json
import shutil
import uuid
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from piv3etl.errors import ExportTargetError

LINEAGE_FILE = "piv3etl.json"
# What a PIV3CAMS export written before the lineage file existed holds at its top (it is ours too).
LEGACY_TOPS = {"VIDEO_DATA", "IMAGE_DATA"}


@dataclass
class ExportReport:
    out: str
    written: dict[str, int] = field(default_factory=dict)  # folder → files
    skipped_existing: list[str] = field(default_factory=list)
    skipped_sets: dict[str, str] = field(default_factory=dict)  # set → why
    skipped_images: list[str] = field(default_factory=list)
    files: int = 0  # written so far, for progress displays
    on_files: Callable[[int], None] | None = field(default=None, repr=False, compare=False)

    def to_dict(self) -> dict[str, Any]:
        return {k: v for k, v in vars(self).items() if k != "on_files"}

    def file_written(self, n: int = 1) -> None:
        self.files += n
        if self.on_files is not None:
            self.on_files(self.files)


def read_lineage(out: Path) -> dict[str, Any]:
    path = out / LINEAGE_FILE
    return dict(json.loads(path.read_text())) if path.is_file() else {}


def claim_output(out: Path, layout: str, overwrite: bool) -> dict[str, Any]:
    """Make ``out`` ready for an export of ``layout`` and return its previous lineage (``{}`` for a new export).
    A folder holding anything that is not an export of ours of this layout is refused (``ExportTargetError``)
    unless ``overwrite``, which empties it first."""
    out.mkdir(parents=True, exist_ok=True)
    lineage = read_lineage(out)
    visible = sorted(p.name for p in out.iterdir() if not p.name.startswith("."))
    ours = lineage.get("layout") == layout or (
        not lineage and layout == "piv3cams" and visible and set(visible) <= LEGACY_TOPS
    )
    if visible and not ours:
        if not overwrite:
            what = f"a {lineage['layout']} export" if lineage.get("layout") else f"{', '.join(visible[:3])}…"
            raise ExportTargetError(
                f"{out} holds {what}, not a {layout} export of ours: give an empty or new folder, "
                "or --overwrite to replace what is there"
            )
        for p in out.iterdir():
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
        lineage = {}
    for leftover in out.glob(".*.partial"):  # a killed export's temporary folders: never visible to a reader
        shutil.rmtree(leftover, ignore_errors=True)
    return lineage


def write_lineage(out: Path, lineage: dict[str, Any]) -> None:
    write_text_atomic(out / LINEAGE_FILE, json.dumps(lineage, indent=1, sort_keys=True) + "\n")


def write_text_atomic(path: Path, text: str) -> bool:
    """Write ``text`` to ``path`` by rename; ``False`` (and nothing written) when it already holds exactly that."""
    if path.is_file() and path.read_text() == text:
        return False
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{uuid.uuid4().hex}.partial{path.suffix}")
    tmp.write_text(text)
    tmp.rename(path)
    return True


def write_png(path: Path, image: np.ndarray, params: list[int] | None = None) -> None:
    """``image`` (RGB uint8, or single-channel uint8/uint16) as a PNG, exact."""
    data = np.ascontiguousarray(image[..., ::-1]) if image.ndim == 3 else image  # RGB → BGR for OpenCV
    if not cv2.imwrite(str(path), data, params or []):
        raise OSError(f"could not write {path}")


def _write_made(path: Path, image: np.ndarray | Callable[[], np.ndarray], params: list[int] | None) -> None:
    write_png(path, image() if callable(image) else image, params)


class BoundedWrites:
    """PNG writes on a thread pool with at most ``limit`` in flight, so memory stays a few frames however long the
    recording; each finished write is counted in the report (progress)."""

    def __init__(self, pool: ThreadPoolExecutor, report: ExportReport, limit: int = 64):
        self.pool, self.report, self.limit = pool, report, limit
        self.pending: list[Future[None]] = []

    def submit(self, path: Path, image: np.ndarray | Callable[[], np.ndarray], params: list[int] | None = None) -> None:
        """Write ``image`` to ``path`` — or what ``image()`` returns, computed on the pool too (a derived map)."""
        self.pending.append(self.pool.submit(_write_made, path, image, params))
        if len(self.pending) > self.limit:  # wait for the oldest half
            self._wait(self.limit // 2)

    def _wait(self, n: int) -> None:
        for f in self.pending[:n]:
            f.result()
            self.report.file_written()
        self.pending = self.pending[n:]

    def wait(self) -> None:
        """Every write done (the first failure raised)."""
        self._wait(len(self.pending))


def replace_folder(tmp: Path, final: Path) -> None:
    """Put the complete folder ``tmp`` at ``final``, replacing an older one (aside, in, then dropped)."""
    if final.exists():
        old = final.with_name(f".{final.name}.{uuid.uuid4().hex}.partial")
        final.rename(old)
        tmp.rename(final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        tmp.rename(final)


def is_current(out: Path, rel: str, version: str) -> bool:
    """Whether folder ``rel`` of the export is complete at ``version`` (its ``export.json`` says so)."""
    marker = out / rel / "export.json"
    return marker.is_file() and json.loads(marker.read_text()).get("version") == version


def commit_folder(
    out: Path, rel: str, version: str, fill: Callable[[Path], dict[str, Any]], report: ExportReport
) -> None:
    """Write folder ``rel`` via a temporary sibling; an existing one of the same ``version`` is kept. ``fill``
    writes the files and returns the folder's ``export.json`` (with ``files``: how many it wrote)."""
    final = out / rel
    if is_current(out, rel, version):
        report.skipped_existing.append(rel)
        return
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{final.name}.{uuid.uuid4().hex}.partial")
    tmp.mkdir()
    try:
        info = fill(tmp)
        (tmp / "export.json").write_text(json.dumps({**info, "version": version}, indent=1, sort_keys=True) + "\n")
        replace_folder(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    report.written[rel] = info["files"]
