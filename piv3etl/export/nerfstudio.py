"""Export ZED recordings as nerfstudio datasets (``transforms.json``), one folder per video set:

    OUT/<set>/transforms.json                 intrinsics, camera-to-world poses, file names, train/val split
    OUT/<set>/images/{left,right}_NNNNNN.png  rectified views (NNNNNN = frame_index + 1 of the recording)
    OUT/<set>/depth/{left,right}_NNNNNN.png   uint16 mm, 0 = no depth (nerfstudio's depth_unit_scale_factor 1e-3)
    OUT/<set>/masks/{left,right}_NNNNNN.png   with --masks: 255 where the frame has a depth, 0 elsewhere
    OUT/<set>/export.json                     which recording, frames and options the folder was made from
    OUT/piv3etl.json                          lineage: store, table versions, runs, each set's fingerprint

**Poses.** Our ``poses`` are the rectified left camera's camera-to-world in mm, right-handed, x right, y down,
z forward, world = the recording's first frame. nerfstudio wants metres and OpenGL axes (x right, y up, looking
along −z) for the camera; we turn the world the same way, so the first frame's camera sits at the origin with
the identity rotation: ``T_ns = F · T_ours · F`` with ``F = diag(1, −1, −1, 1)`` and the translation / 1000
(``opencv_to_nerfstudio``). The right eye is its own frames: the left pose times the rectified baseline (the
rectified eyes share their orientation), with the right eye's intrinsics (written per frame only where they differ
from the left's; after rectification they normally do not). Only tracked frames are exported.

**Depth.** The left depth is the store's ``depth`` array, exact. The right eye's depth is the left depth
re-projected into the right view (each measured point moved to where the right camera sees it, the nearest kept
where two land on one pixel, 0 where the right eye sees what the left did not): nerfstudio needs a depth for every
frame or for none, and a depth-supervised model would otherwise learn nothing from half its views.

``--max-side`` scales images (area filter), depth (nearest: depths are never blended across an edge) and the
intrinsics together; ``--every N`` keeps every N-th tracked frame; ``--val-every N`` puts every N-th kept instant
(both eyes, so no view leaks across the split) in ``val_filenames``/``test_filenames``, the rest in
``train_filenames``, which nerfstudio's dataparser reads instead of its own fraction split.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from piv3etl.errors import ExportSelectionError
from piv3etl.export.folders import ExportReport, claim_output, commit_folder, write_lineage, write_png
from piv3etl.export.selection import StoreSelection, ZedRecording, fingerprint, frames_in_order
from piv3etl.store.location import Location

FLIP_YZ = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True)
class NerfstudioOptions:
    every: int = 1
    max_side: int | None = None
    val_every: int | None = None
    masks: bool = False
    right: bool = True
    png_compression: int = 1

    def __post_init__(self) -> None:
        for name in ("every", "max_side", "val_every"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"{name}={value}: must be ≥ 1")


def opencv_to_nerfstudio(c2w_mm: np.ndarray) -> np.ndarray:
    """(4, 4) camera-to-world in our convention (mm; x right, y down, z forward) → nerfstudio's (m; OpenGL axes for
    camera and world, see the module doc)."""
    if c2w_mm.shape != (4, 4):
        raise ValueError(f"a camera-to-world pose is (4, 4), got {c2w_mm.shape}")
    out = FLIP_YZ @ c2w_mm @ FLIP_YZ
    out[:3, 3] /= 1000.0
    return out


def depth_in_other_view(
    depth_mm: np.ndarray, K_from: np.ndarray, K_to: np.ndarray, centre_mm: np.ndarray
) -> np.ndarray:
    """A (H, W) uint16 depth map seen from a camera with the same orientation whose centre is ``centre_mm`` in the
    first camera's frame (a rectified stereo eye): each measured pixel re-projected, the nearest kept, 0 elsewhere."""
    if depth_mm.ndim != 2:
        raise ValueError(f"depth is (H, W), got {depth_mm.shape}")
    h, w = depth_mm.shape
    ys, xs = np.nonzero(depth_mm)
    z = depth_mm[ys, xs].astype(np.float64)
    rays = np.linalg.solve(K_from, np.stack([xs, ys, np.ones_like(xs)]).astype(np.float64))
    points = rays * z - centre_mm.reshape(3, 1)
    proj = K_to @ points
    u, v = np.rint(proj[0] / proj[2]).astype(np.int64), np.rint(proj[1] / proj[2]).astype(np.int64)
    z_new = np.rint(points[2])
    keep = (u >= 0) & (u < w) & (v >= 0) & (v < h) & (z_new >= 1) & (z_new <= np.iinfo(np.uint16).max)
    flat = np.full(h * w, np.iinfo(np.uint16).max, dtype=np.uint16)
    np.minimum.at(flat, v[keep] * w + u[keep], z_new[keep].astype(np.uint16))
    flat[flat == np.iinfo(np.uint16).max] = 0
    return flat.reshape(h, w)


def scaled_size(width: int, height: int, max_side: int | None) -> tuple[int, int]:
    if not max_side or max(width, height) <= max_side:
        return width, height
    s = max_side / max(width, height)
    return max(1, round(width * s)), max(1, round(height * s))


def scale_intrinsics(K: np.ndarray, width: int, height: int, new_width: int, new_height: int) -> np.ndarray:
    """``K`` for the image resized from width×height to new_width×new_height (pixel centres as cv2.resize)."""
    sx, sy = new_width / width, new_height / height
    out = K.astype(np.float64, copy=True)
    out[0, 0], out[0, 2] = K[0, 0] * sx, (K[0, 2] + 0.5) * sx - 0.5
    out[1, 1], out[1, 2] = K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5
    return out


def _camera(K: np.ndarray, width: int, height: int) -> dict[str, Any]:
    return {
        "fl_x": float(K[0, 0]),
        "fl_y": float(K[1, 1]),
        "cx": float(K[0, 2]),
        "cy": float(K[1, 2]),
        "w": width,
        "h": height,
        "k1": 0.0,
        "k2": 0.0,
        "p1": 0.0,
        "p2": 0.0,
    }


def _resize(image: np.ndarray, size: tuple[int, int], interpolation: int) -> np.ndarray:
    return image if image.shape[1::-1] == size else cv2.resize(image, size, interpolation=interpolation)


def _kept_frames(rec: ZedRecording, every: int) -> list[dict[str, Any]]:
    tracked = [f for f in rec.frames if rec.poses.get(f["frame_index"]) is not None]
    return tracked[::every]


def _write_recording(
    rec: ZedRecording,
    options: NerfstudioOptions,
    selection: StoreSelection,
    pool: ThreadPoolExecutor,
    report: ExportReport,
) -> Callable[[Path], dict[str, Any]]:
    store = selection.store
    size = scaled_size(rec.width, rec.height, options.max_side)
    K_left = scale_intrinsics(rec.K_left, rec.width, rec.height, *size)
    K_right = scale_intrinsics(rec.K_right, rec.width, rec.height, *size)
    same_cameras = np.allclose(K_left, K_right, rtol=0, atol=1e-9)
    params = [cv2.IMWRITE_PNG_COMPRESSION, options.png_compression]
    right_offset = np.eye(4)
    right_offset[:3, 3] = rec.right_centre_mm
    eyes = ("left", "right") if options.right and rec.right else ("left",)

    def fill(tmp: Path) -> dict[str, Any]:
        kept = _kept_frames(rec, options.every)
        for sub in ("images", "depth", *(("masks",) if options.masks else ())):
            (tmp / sub).mkdir()
        arrays = {"left": store.open_array(rec.left), "depth": store.open_array(rec.depth or "")}
        if "right" in eyes:
            arrays["right"] = store.open_array(rec.right or "")
        frames_out, val = [], []
        pending: list[Any] = []
        indices = [f["array_index"] for f in kept]
        streams = {name: frames_in_order(a, indices) for name, a in arrays.items()}
        for n, frame in enumerate(kept):
            got = {name: next(stream)[1] for name, stream in streams.items()}
            pose = rec.poses[frame["frame_index"]]
            assert pose is not None  # _kept_frames keeps tracked frames only
            depth = _resize(got["depth"], size, cv2.INTER_NEAREST)
            stem = f"{frame['frame_index'] + 1:06d}"
            for eye in eyes:
                image = _resize(got[eye], size, cv2.INTER_AREA)
                if eye == "left":
                    c2w, eye_depth = pose, depth
                else:
                    c2w, eye_depth = (
                        pose @ right_offset,
                        depth_in_other_view(depth, K_left, K_right, rec.right_centre_mm),
                    )
                entry: dict[str, Any] = {
                    "file_path": f"images/{eye}_{stem}.png",
                    "depth_file_path": f"depth/{eye}_{stem}.png",
                    "transform_matrix": opencv_to_nerfstudio(c2w).tolist(),
                    "piv3etl_frame_index": int(frame["frame_index"]),
                    "piv3etl_pts_s": float(frame["pts_s"]),
                    "piv3etl_eye": eye,
                }
                if not same_cameras:
                    entry.update(_camera(K_left if eye == "left" else K_right, *size))
                jobs = [(tmp / entry["file_path"], image), (tmp / entry["depth_file_path"], eye_depth)]
                if options.masks:
                    entry["mask_path"] = f"masks/{eye}_{stem}.png"
                    jobs.append((tmp / entry["mask_path"], np.where(eye_depth > 0, 255, 0).astype(np.uint8)))
                pending += [pool.submit(write_png, path, data, params) for path, data in jobs]
                frames_out.append(entry)
                if options.val_every and n % options.val_every == options.val_every - 1:
                    val.append(entry["file_path"])
            if len(pending) > 48:  # bound memory: wait for the oldest writes
                for f in pending[:24]:
                    f.result()
                    report.file_written()
                pending = pending[24:]
        for f in pending:
            f.result()
            report.file_written()
        transforms: dict[str, Any] = {"camera_model": "OPENCV"}
        if same_cameras:
            transforms.update(_camera(K_left, *size))
        transforms["frames"] = frames_out
        if options.val_every:
            held_out = set(val)
            transforms["train_filenames"] = [f["file_path"] for f in frames_out if f["file_path"] not in held_out]
            transforms["val_filenames"] = val
            transforms["test_filenames"] = val
        # Written last inside the temporary folder: it names only files that are already there.
        (tmp / "transforms.json").write_text(json.dumps(transforms, indent=1) + "\n")
        report.file_written()
        return {
            "files": sum(1 for p in tmp.rglob("*") if p.is_file()),
            "source_path": rec.source_path,
            "frame_index": [int(f["frame_index"]) for f in kept],
            "untracked_frames": sum(1 for v in rec.poses.values() if v is None),
            "options": asdict(options),
        }

    return fill


def export_nerfstudio(
    store_root: str | Path | Location,
    out: str | Path,
    *,
    sets: list[str] | None = None,
    options: NerfstudioOptions | None = None,
    overwrite: bool = False,
    threads: int = 2,
    on_files: Callable[[int], None] | None = None,
) -> ExportReport:
    """Write one nerfstudio dataset per ZED recording of ``store_root`` under ``out`` (see the module doc). A set
    asked for by name that has no ZED recording or no poses raises ``ExportSelectionError``; without ``sets``,
    such sets are reported as skipped."""
    options = options or NerfstudioOptions()
    selection = StoreSelection(store_root)
    chosen = selection.check_sets(sets)
    recordings = []
    report = ExportReport(out=str(Path(out).resolve()), on_files=on_files)
    for scene in chosen:
        try:
            recordings.append(selection.zed_recording(scene))
        except ExportSelectionError as exc:
            if sets:
                raise
            report.skipped_sets[scene] = str(exc)
    out = Path(out)
    previous = claim_output(out, "nerfstudio", overwrite)
    written_sets = dict(previous.get("sets", {}))
    with ThreadPoolExecutor(max_workers=threads, thread_name_prefix="piv3etl-export") as pool:
        for rec in recordings:
            version = fingerprint(rec.fingerprint_parts(), asdict(options))
            commit_folder(out, rec.scene, version, _write_recording(rec, options, selection, pool, report), report)
            written_sets[rec.scene] = version
    write_lineage(out, selection.lineage("nerfstudio", sets=written_sets, options=asdict(options)))
    return report
