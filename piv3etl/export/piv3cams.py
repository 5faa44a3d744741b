"""Export a store to the original PIV3CAMS folder layout:

    OUT/VIDEO_DATA/Frames/setNN/{canon_frames,p20_frames,zed_frames/left}/000001.png   aligned and trimmed
    OUT/IMAGE_DATA/Compressed/{Canon,P20}/Canon_000001.JPG, P20_000001.jpg             one per image
    OUT/IMAGE_DATA/Compressed/ZED/color/{left,right}/ZED_{left,right}_000001.png      ZED stereo pairs
    OUT/IMAGE_DATA/Compressed/ZED/depth/{left,right}/ZED_depth_{left,right}_000001.png  uint16 mm, 0 = none
    OUT/IMAGE_DATA/Compressed/ZED/confidence/ZED_confidence_000001.png                uint8 1–100
    OUT/IMAGE_DATA/RAW/calib.txt                                                       (format: decode/zed_calib.py)
    OUT/VIDEO_DATA/Frames/setNN/zed_frames/{left,depth}/000001.png, pose.txt, calib.txt  ZED recordings
    OUT/piv3etl.json                                  lineage: store, table versions, runs (export/folders.py)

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
import uuid
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from piv3etl.data.selection import StoreSelection, Track, fingerprint, frames_in_order
from piv3etl.export.folders import (
    BoundedWrites,
    ExportReport,
    claim_output,
    commit_folder,
    write_lineage,
    write_png,
    write_text_atomic,
)
from piv3etl.store.location import Location
from piv3etl.store.zarr_store import ArrayStore

VIDEO_FOLDERS = {"canon": "canon_frames", "p20": "p20_frames", "zed": "zed_frames/left"}
IMAGE_FOLDERS = {"canon": ("Canon", "Canon", ".JPG"), "p20": ("P20", "P20", ".jpg")}
IMAGE_SOURCES = ("srgb", "camera-jpeg")


def _export_video(
    out: Path,
    store: ArrayStore,
    track: Track,
    png_compression: int,
    pool: ThreadPoolExecutor,
    report: ExportReport,
    poses: dict[int, np.ndarray | None] | None = None,
    calibration: str | None = None,
) -> None:
    scene, camera = track.alignment["scene"], track.camera
    folder = VIDEO_FOLDERS.get(camera)
    if folder is None:
        report.skipped_sets[f"{scene}/{camera}"] = "camera has no PIV3CAMS folder"
        return
    targets = [(folder, track.array)]
    if camera == "zed":  # a ZED recording's per-frame depth, as 16-bit PNGs next to the left view
        depth = track.array.rsplit("/", 1)[0] + "/depth"
        if store.has_array(depth):
            targets.append(("zed_frames/depth", depth))
    for sub, path in targets:
        _write_frames(
            out, store.open_array(path), track, f"VIDEO_DATA/Frames/{scene}/{sub}", png_compression, pool, report
        )
    zed_folder = out / "VIDEO_DATA" / "Frames" / scene / "zed_frames"
    if poses and camera == "zed":
        _write_poses(out, zed_folder, track, poses, report)
    if calibration and camera == "zed":
        from piv3etl.decode.zed_calib import StereoCalibration, write_calib_txt

        text = write_calib_txt(StereoCalibration.from_dict(json.loads(calibration)))
        _write_text(out, zed_folder / "calib.txt", text, report)


def _write_text(out: Path, path: Path, text: str, report: ExportReport) -> None:
    rel = path.relative_to(out).as_posix()
    if write_text_atomic(path, text):
        report.written[rel] = 1
        report.file_written()
    else:
        report.skipped_existing.append(rel)


def _write_poses(
    out: Path, folder: Path, track: Track, poses: dict[int, np.ndarray | None], report: ExportReport
) -> None:
    rows = track.rows()
    first_pose = poses.get(rows[0]["frame_index"])
    if first_pose is None:
        report.skipped_sets[f"{track.alignment['scene']}/zed pose.txt"] = "the first exported frame is not tracked"
        return
    first = np.linalg.inv(first_pose)
    lines = []
    for n, row in enumerate(rows, start=1):
        pose = poses.get(row["frame_index"])
        values = (first @ pose)[:3].ravel() if pose is not None else np.full(12, np.nan)
        lines.append(f"{n:06d} " + " ".join(f"{v:.6f}" for v in values))
    _write_text(out, folder / "pose.txt", "\n".join(lines) + "\n", report)


def _write_frames(
    out: Path,
    array: Any,
    track: Track,
    rel: str,
    png_compression: int,
    pool: ThreadPoolExecutor,
    report: ExportReport,
) -> None:
    params = [cv2.IMWRITE_PNG_COMPRESSION, png_compression]
    rows = track.rows()

    def fill(tmp: Path) -> dict[str, Any]:
        wanted = sorted({row["array_index"] for row in rows})
        by_array_index: dict[int, list[int]] = {}
        for grid_i, row in enumerate(rows):
            by_array_index.setdefault(row["array_index"], []).append(grid_i)
        writes = BoundedWrites(pool, report)
        for array_index, image in frames_in_order(array, wanted):
            for grid_i in by_array_index[array_index]:
                writes.submit(tmp / f"{grid_i + 1:06d}.png", image, params)
        writes.wait()
        a = track.alignment
        return {
            "files": len(rows),
            "source_path": a["source_path"],
            "source_sha256": a["source_sha256"],
            "offset_s": a["offset_s"],
            "grid_fps": a["grid_fps"],
            "overlap_start_s": a["overlap_start_s"],
            "gap_filled": int(track.gap_filled.sum()),
            "frame_index": [int(row["frame_index"]) for row in rows],
        }

    commit_folder(out, rel, f"{track.alignment['alignment_key']}:{png_compression}", fill, report)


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
    write_png(tmp, data)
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
        _write_text(out, out / "IMAGE_DATA" / "RAW" / "calib.txt", write_calib_txt(calib), report)


def export_piv3cams(
    store_root: str | Path | Location,
    out: str | Path,
    *,
    sets: list[str] | None = None,
    images: str = "srgb",
    jpeg_quality: int = 95,
    png_compression: int = 1,
    threads: int = 2,
    overwrite: bool = False,
    on_files: Callable[[int], None] | None = None,
) -> ExportReport:
    """Write the PIV3CAMS layout of ``store_root`` under ``out`` (see module doc). Returns what was written;
    ``on_files(n)`` is called as the n-th file is written (progress)."""
    if images not in IMAGE_SOURCES:
        raise ValueError(f"images={images!r}: choose {' or '.join(IMAGE_SOURCES)}")
    selection = StoreSelection(store_root)
    chosen_sets = selection.check_sets(sets)
    out = Path(out)
    previous = claim_output(out, "piv3cams", overwrite)
    store = selection.store
    report = ExportReport(out=str(out.resolve()), on_files=on_files)
    poses_by_video: dict[str, dict[int, np.ndarray | None]] = {}
    for row in selection.rows("poses"):
        poses_by_video.setdefault(row["cache_key"], {})[row["frame_index"]] = (
            np.asarray(row["pose"], np.float64).reshape(4, 4) if row["tracked"] else None
        )
    depth_rows = selection.rows("depth")
    # A ZED recording's depth rows (index null) carry the calibration it was rectified with.
    video_calibrations = {
        r["cache_key"]: r["calibration"] for r in depth_rows if r["index"] is None and r["calibration"]
    }
    sets_written = {}
    with ThreadPoolExecutor(max_workers=threads, thread_name_prefix="piv3etl-export") as pool:
        for scene in chosen_sets:
            video_set = selection.video_set(scene)
            for camera, why in video_set.not_aligned.items():
                report.skipped_sets[f"{scene}/{camera}"] = why
            for track in video_set.tracks.values():
                key = track.alignment["cache_key"]
                _export_video(
                    out,
                    store,
                    track,
                    png_compression,
                    pool,
                    report,
                    poses=poses_by_video.get(key),
                    calibration=video_calibrations.get(key),
                )
            sets_written[scene] = fingerprint([t.fingerprint_parts() for t in video_set.tracks.values()])
        image_rows = selection.rows("images")
        _export_images(out, store, image_rows, images, jpeg_quality, pool, report)
        _export_zed(out, store, image_rows, depth_rows, pool, report)
    write_lineage(
        out,
        selection.lineage(
            "piv3cams",
            sets={**previous.get("sets", {}), **sets_written},
            options={"images": images, "jpeg_quality": jpeg_quality, "png_compression": png_compression},
        ),
    )
    return report
