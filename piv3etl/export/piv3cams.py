"""Export a store to the original PIV3CAMS folder layout:

    OUT/VIDEO_DATA/Frames/setNN/{canon_frames,p20_frames,zed_frames/left}/000001.png   aligned and trimmed
    OUT/IMAGE_DATA/Compressed/{Canon,P20}/Canon_000001.JPG, P20_000001.jpg             one per image
    OUT/IMAGE_DATA/Compressed/ZED/color/{left,right}/ZED_{left,right}_000001.png      ZED stereo pairs
    OUT/IMAGE_DATA/Compressed/ZED/depth/{left,right}/ZED_depth_{left,right}_000001.png  uint16 mm, 0 = none
    OUT/IMAGE_DATA/Compressed/ZED/confidence/ZED_confidence_000001.png                uint8 1–100
    OUT/IMAGE_DATA/RAW/calib.txt                                                       (format: decode/zed_calib.py)
    OUT/VIDEO_DATA/Frames/setNN/zed_frames/{left,depth}/000001.png, pose.txt, calib.txt  ZED recordings

``pose.txt``: one line per exported frame, ``NNNNNN r11 r12 r13 tx r21 r22 r23 ty r31 r32 r33 tz`` — the left
camera's camera-to-world pose (right-handed, y down, z forward, mm) with the world frame re-based to the first
exported frame, i.e. the start of the trimmed clip (the ``poses`` table's world is the first *recorded* frame;
docs/export.md says how to go from one to the other). ``calib.txt``: the calibration the recording was rectified
with (the format of ``IMAGE_DATA/RAW/calib.txt``).

Video frames: for every aligned set (``alignment.status = ok``), grid point ``i`` of the common overlap becomes
``{i + 1:06d}.png`` in every camera's folder, so all cameras of a set have the same number of files and file ``n``
of one camera shows the same instant as file ``n`` of another. The frame written is the one with
``aligned_index = i``, or — at a grid gap (a slower camera, a dropped frame) — the frame nearest in time, and
``export.json`` records which.

Each frames folder is written under a temporary name and renamed when complete (its ``export.json`` names the
alignment it shows; a re-aligned set is rewritten), each JPEG likewise: a rerun writes only what is missing.
"""

from __future__ import annotations

import json
import shutil
import uuid
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from piv3etl.errors import StoreError
from piv3etl.store.location import Location
from piv3etl.store.manifest import Manifests, require_store
from piv3etl.store.zarr_store import ArrayStore

VIDEO_FOLDERS = {"canon": "canon_frames", "p20": "p20_frames", "zed": "zed_frames/left"}
IMAGE_FOLDERS = {"canon": ("Canon", "Canon", ".JPG"), "p20": ("P20", "P20", ".jpg")}
IMAGE_SOURCES = ("srgb", "camera-jpeg")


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


def _commit_folder(
    out: Path, rel: str, version: str, fill: Callable[[Path], dict[str, Any]], report: ExportReport
) -> None:
    """Write folder ``rel`` via a temporary sibling; an existing one of the same ``version`` is kept."""
    final = out / rel
    marker = final / "export.json"
    if marker.exists() and json.loads(marker.read_text()).get("version") == version:
        report.skipped_existing.append(rel)
        return
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{final.name}.{uuid.uuid4().hex}.partial")
    tmp.mkdir()
    try:
        info = fill(tmp)
        (tmp / "export.json").write_text(json.dumps({**info, "version": version}, indent=1, sort_keys=True) + "\n")
        if final.exists():  # an older export (the set was re-aligned since): swap, then drop it
            old = final.with_name(f".{final.name}.{uuid.uuid4().hex}.old")
            final.rename(old)
            tmp.rename(final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    report.written[rel] = info["files"]


def _blocks(array: Any, indices: list[int], block: int) -> Iterator[tuple[int, np.ndarray]]:
    """(index, frame) for ascending ``indices``, reading ``block`` frames (one shard) per request."""
    cached_start, cached = -1, np.empty((0,))
    for i in indices:
        start = i - i % block
        if start != cached_start:
            cached_start, cached = start, np.asarray(array[start : min(start + block, array.shape[0])])
        yield i, cached[i - start]


def grid_choice(
    pts_s: np.ndarray,
    aligned_index: list[int | None],
    offset_s: float,
    start_s: float,
    grid_fps: float,
    grid_frames: int,
) -> tuple[np.ndarray, int]:
    """Frame number (row position) for each grid point, and how many grid points were gap-filled."""
    chosen = np.full(grid_frames, -1, dtype=np.int64)
    for row, idx in enumerate(aligned_index):
        if idx is not None:
            chosen[idx] = row
    gaps = np.flatnonzero(chosen < 0)
    if len(gaps):
        times = pts_s + offset_s
        order = np.argsort(times)
        targets = start_s + gaps / grid_fps
        pos = np.clip(np.searchsorted(times[order], targets), 1, len(order) - 1)
        left, right = order[pos - 1], order[pos]
        chosen[gaps] = np.where(np.abs(times[left] - targets) <= np.abs(times[right] - targets), left, right)
    return chosen, len(gaps)


def _export_video(
    out: Path,
    store: ArrayStore,
    alignment: dict[str, Any],
    frames: list[dict[str, Any]],
    png_compression: int,
    pool: ThreadPoolExecutor,
    report: ExportReport,
    poses: dict[int, dict[str, Any]] | None = None,
    calibration: str | None = None,
) -> None:
    folder = VIDEO_FOLDERS.get(alignment["camera"])
    if folder is None:
        report.skipped_sets[f"{alignment['scene']}/{alignment['camera']}"] = "camera has no PIV3CAMS folder"
        return
    frames = sorted(frames, key=lambda f: f["frame_index"])
    chosen, filled = grid_choice(
        np.asarray([f["pts_s"] for f in frames]),
        [f["aligned_index"] for f in frames],
        alignment["offset_s"],
        alignment["overlap_start_s"],
        alignment["grid_fps"],
        alignment["grid_frames"],
    )
    targets = [(folder, frames[0]["array"])]
    if alignment["camera"] == "zed":  # a ZED recording's per-frame depth, as 16-bit PNGs next to the left view
        depth = frames[0]["array"].rsplit("/", 1)[0] + "/depth"
        if store.has_array(depth):
            targets.append(("zed_frames/depth", depth))
    for sub, path in targets:
        _write_frames(
            out,
            store.open_array(path),
            frames,
            chosen,
            filled,
            alignment,
            f"VIDEO_DATA/Frames/{alignment['scene']}/{sub}",
            png_compression,
            pool,
            report,
        )
    zed_folder = out / "VIDEO_DATA" / "Frames" / alignment["scene"] / "zed_frames"
    if poses and alignment["camera"] == "zed":
        _write_poses(zed_folder, frames, chosen, poses, report)
    if calibration and alignment["camera"] == "zed":
        from piv3etl.decode.zed_calib import StereoCalibration, write_calib_txt

        text = write_calib_txt(StereoCalibration.from_dict(json.loads(calibration)))
        _write_text_atomic(
            zed_folder / "calib.txt", text, report, f"{zed_folder.relative_to(out).as_posix()}/calib.txt"
        )


def _write_text_atomic(path: Path, text: str, report: ExportReport, rel: str) -> None:
    if path.exists() and path.read_text() == text:
        report.skipped_existing.append(rel)
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{uuid.uuid4().hex}.partial{path.suffix}")
    tmp.write_text(text)
    tmp.rename(path)
    report.written[rel] = 1
    report.file_written()


def _write_poses(
    folder: Path,
    frames: list[dict[str, Any]],
    chosen: np.ndarray,
    poses: dict[int, dict[str, Any]],
    report: ExportReport,
) -> None:
    first = np.linalg.inv(np.asarray(poses[frames[chosen[0]]["frame_index"]]["pose"]).reshape(4, 4))
    lines = []
    for n, r in enumerate(chosen, start=1):
        pose = first @ np.asarray(poses[frames[r]["frame_index"]]["pose"]).reshape(4, 4)
        lines.append(f"{n:06d} " + " ".join(f"{v:.6f}" for v in pose[:3].ravel()))
    rel = folder.relative_to(folder.parents[3]).as_posix() + "/pose.txt"
    _write_text_atomic(folder / "pose.txt", "\n".join(lines) + "\n", report, rel)


def _write_frames(
    out: Path,
    array: Any,
    frames: list[dict[str, Any]],
    chosen: np.ndarray,
    filled: int,
    alignment: dict[str, Any],
    rel: str,
    png_compression: int,
    pool: ThreadPoolExecutor,
    report: ExportReport,
) -> None:
    block = array.shards[0] if array.shards else array.chunks[0]
    params = [cv2.IMWRITE_PNG_COMPRESSION, png_compression]

    def fill(tmp: Path) -> dict[str, Any]:
        wanted = sorted({frames[r]["array_index"] for r in chosen})
        by_array_index: dict[int, list[int]] = {}
        for grid_i, r in enumerate(chosen):
            by_array_index.setdefault(frames[r]["array_index"], []).append(grid_i)
        pending = []
        for array_index, image in _blocks(array, wanted, block):
            data = np.ascontiguousarray(image[..., ::-1]) if image.ndim == 3 else image  # RGB → BGR for OpenCV
            for grid_i in by_array_index[array_index]:
                pending.append(pool.submit(_write_png, tmp / f"{grid_i + 1:06d}.png", data, params))
            if len(pending) > 64:  # bound memory: wait for the oldest writes
                for f in pending[:32]:
                    f.result()
                    report.file_written()
                pending = pending[32:]
        for f in pending:
            f.result()
            report.file_written()
        return {
            "files": int(len(chosen)),
            "source_path": alignment["source_path"],
            "source_sha256": alignment["source_sha256"],
            "offset_s": alignment["offset_s"],
            "grid_fps": alignment["grid_fps"],
            "overlap_start_s": alignment["overlap_start_s"],
            "gap_filled": filled,
            "frame_index": [int(frames[r]["frame_index"]) for r in chosen],
        }

    _commit_folder(out, rel, f"{alignment['alignment_key']}:{png_compression}", fill, report)


def _write_png(path: Path, bgr: np.ndarray, params: list[int]) -> None:
    if not cv2.imwrite(str(path), bgr, params):
        raise OSError(f"could not write {path}")


def _export_images(
    out: Path,
    store: ArrayStore,
    images: list[dict[str, Any]],
    source: str,
    quality: int,
    pool: ThreadPoolExecutor,
    report: ExportReport,
) -> None:
    """One JPEG per image, each written to a temporary name and renamed; existing files are kept."""
    jobs = []
    for camera, (folder, prefix, ext) in IMAGE_FOLDERS.items():
        taken: dict[str, str] = {}
        for r in sorted((r for r in images if r["camera"] == camera), key=lambda r: r["source_path"]):
            name = (f"{prefix}_{r['pair_index']}" if r["pair_index"] else Path(r["source_path"]).stem) + ext
            if name in taken:
                report.skipped_images.append(f"{r['source_path']}: {name} already taken by {taken[name]}")
                continue
            taken[name] = r["source_path"]
            rel = f"IMAGE_DATA/Compressed/{folder}/{name}"
            if (out / rel).exists():
                report.skipped_existing.append(rel)
                continue
            array = r["companion_array"] if source == "camera-jpeg" and r["companion_array"] else r["array"]
            jobs.append((rel, array))

    def one(rel: str, array: str) -> None:
        final = out / rel
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = final.with_name(f".{final.stem}.{uuid.uuid4().hex}.partial{final.suffix}")
        rgb = np.asarray(store.open_array(array)[...])
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality]):
            raise OSError(f"could not write {tmp}")
        tmp.rename(final)

    for (rel, _), _done in zip(jobs, pool.map(lambda job: one(*job), jobs)):
        folder = rel.rsplit("/", 1)[0]
        report.written[folder] = report.written.get(folder, 0) + 1
        report.file_written()


ZED_FILES = {  # array name in the pair's group → (folder under ZED/, file stem prefix)
    "image": ("color/left", "ZED_left"),
    "right": ("color/right", "ZED_right"),
    "depth_left": ("depth/left", "ZED_depth_left"),
    "depth_right": ("depth/right", "ZED_depth_right"),
    "confidence": ("confidence", "ZED_confidence"),
}


def _write_png_atomic(final: Path, data: np.ndarray) -> None:
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f".{final.stem}.{uuid.uuid4().hex}.partial.png")
    _write_png(tmp, np.ascontiguousarray(data[..., ::-1]) if data.ndim == 3 else data, [])
    tmp.rename(final)


def _export_zed(
    out: Path,
    store: ArrayStore,
    images: list[dict[str, Any]],
    depth: list[dict[str, Any]],
    pool: ThreadPoolExecutor,
    report: ExportReport,
) -> None:
    """Every stereo pair's images and maps, 16-bit depth PNGs exact (lossless); one calib.txt per capture."""
    from piv3etl.decode.zed_calib import StereoCalibration, write_calib_txt

    by_key: dict[str, dict[str, dict[str, Any]]] = {}
    for row in depth:
        by_key.setdefault(row["cache_key"], {})[row["kind"]] = row
    jobs, calibrations = [], set()
    for image in images:
        maps = by_key.get(image["cache_key"])
        if image["camera"] != "zed" or not maps:
            continue
        index = image["pair_index"]
        group = image["array"].rsplit("/", 1)[0]
        for name, (folder, prefix) in ZED_FILES.items():
            rel = f"IMAGE_DATA/Compressed/ZED/{folder}/{prefix}_{index}.png"
            if (out / rel).exists():
                report.skipped_existing.append(rel)
            else:
                jobs.append((rel, f"{group}/{name}"))
        calibrations.add(maps["depth_left"]["calibration"])
    if len(calibrations) > 1:
        report.skipped_images.append(
            f"IMAGE_DATA/RAW/calib.txt: the pairs use {len(calibrations)} calibrations; "
            "written from the first (pairs with another one need their own export)"
        )
    for (rel, _), _done in zip(
        jobs, pool.map(lambda job: _write_png_atomic(out / job[0], np.asarray(store.open_array(job[1])[...])), jobs)
    ):
        folder = rel.rsplit("/", 1)[0]
        report.written[folder] = report.written.get(folder, 0) + 1
        report.file_written()
    if calibrations:
        calib = StereoCalibration.from_dict(json.loads(sorted(calibrations)[0]))
        path, text = out / "IMAGE_DATA" / "RAW" / "calib.txt", write_calib_txt(calib)
        if path.exists() and path.read_text() == text:
            report.skipped_existing.append("IMAGE_DATA/RAW/calib.txt")
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".calib.{uuid.uuid4().hex}.partial.txt")
            tmp.write_text(text)
            tmp.rename(path)
            report.written["IMAGE_DATA/RAW"] = 1
            report.file_written()


def export_piv3cams(
    store_root: str | Path | Location,
    out: str | Path,
    *,
    sets: list[str] | None = None,
    images: str = "srgb",
    jpeg_quality: int = 95,
    png_compression: int = 1,
    threads: int = 2,
    on_files: Callable[[int], None] | None = None,
) -> ExportReport:
    """Write the PIV3CAMS layout of ``store_root`` under ``out`` (see module doc). Returns what was written;
    ``on_files(n)`` is called as the n-th file is written (progress)."""
    if images not in IMAGE_SOURCES:
        raise ValueError(f"images={images!r}: choose {' or '.join(IMAGE_SOURCES)}")
    root = require_store(store_root)
    manifests = Manifests(root / "manifests")
    store = ArrayStore(root)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    report = ExportReport(out=str(out.resolve()), on_files=on_files)
    alignment = manifests.read("alignment").to_pylist()
    frames = manifests.read("frames").to_pylist()
    by_video: dict[str, list[dict[str, Any]]] = {}
    for f in frames:
        by_video.setdefault(f["cache_key"], []).append(f)
    poses_by_video: dict[str, dict[int, dict[str, Any]]] = {}
    for row in manifests.read("poses").to_pylist():
        poses_by_video.setdefault(row["cache_key"], {})[row["frame_index"]] = row
    depth_rows = manifests.read("depth").to_pylist()
    # A ZED recording's depth rows (index null) carry the calibration it was rectified with.
    video_calibrations = {
        r["cache_key"]: r["calibration"] for r in depth_rows if r["index"] is None and r["calibration"]
    }
    scenes = sorted({a["scene"] for a in alignment})
    unknown = sorted(set(sets or ()) - set(scenes))
    if unknown:
        raise StoreError(f"no aligned video set(s) {unknown} in {root}; sets: {', '.join(scenes) or 'none'}")
    with ThreadPoolExecutor(max_workers=threads, thread_name_prefix="piv3etl-export") as pool:
        for scene in scenes:
            if sets and scene not in sets:
                continue
            rows = [a for a in alignment if a["scene"] == scene]
            not_ok = [a for a in rows if a["status"] != "ok"]
            for a in not_ok:
                report.skipped_sets[f"{scene}/{a['camera']}"] = f"{a['status']}: {a['message']}"
            for a in rows:
                if a["status"] == "ok" and a["grid_frames"]:
                    _export_video(
                        out,
                        store,
                        a,
                        by_video[a["cache_key"]],
                        png_compression,
                        pool,
                        report,
                        poses=poses_by_video.get(a["cache_key"]),
                        calibration=video_calibrations.get(a["cache_key"]),
                    )
        image_rows = manifests.read("images").to_pylist()
        _export_images(out, store, image_rows, images, jpeg_quality, pool, report)
        _export_zed(out, store, image_rows, depth_rows, pool, report)
    return report
