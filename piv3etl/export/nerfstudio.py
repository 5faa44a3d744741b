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
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from piv3etl.data.selection import StoreSelection, ZedPair, ZedRecording, fingerprint, frames_in_order
from piv3etl.errors import ExportSelectionError
from piv3etl.export.folders import (
    BoundedWrites,
    ExportReport,
    claim_output,
    commit_folder,
    is_current,
    write_lineage,
)
from piv3etl.export.job import run_export
from piv3etl.lifecycle import Executor, Planned, UnitResult, WorkUnit
from piv3etl.store.location import Location
from piv3etl.store.zarr_store import ArrayStore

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
    first camera's frame (a rectified stereo eye): each measured pixel re-projected, the nearest kept, 0 elsewhere.
    ``K_*`` are pinhole intrinsics without skew (rectified views)."""
    if depth_mm.ndim != 2:
        raise ValueError(f"depth is (H, W), got {depth_mm.shape}")
    h, w = depth_mm.shape
    if centre_mm[1] == centre_mm[2] == 0 and np.allclose(K_from[[0, 1, 1], [0, 1, 2]], K_to[[0, 1, 1], [0, 1, 2]]):
        return _depth_along_rows(depth_mm, float(K_from[0, 0]) * float(centre_mm[0]), float(K_to[0, 2] - K_from[0, 2]))
    ys, xs = np.nonzero(depth_mm)
    z = depth_mm[ys, xs].astype(np.float32)
    # Float32 and per-axis arithmetic: a full 3×N matrix product in float64 costs ~6× as much at 1080p.
    X = (xs.astype(np.float32) - np.float32(K_from[0, 2])) * (z / np.float32(K_from[0, 0])) - np.float32(centre_mm[0])
    Y = (ys.astype(np.float32) - np.float32(K_from[1, 2])) * (z / np.float32(K_from[1, 1])) - np.float32(centre_mm[1])
    Z = z - np.float32(centre_mm[2])
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.rint(np.float32(K_to[0, 0]) * X / Z + np.float32(K_to[0, 2]))
        v = np.rint(np.float32(K_to[1, 1]) * Y / Z + np.float32(K_to[1, 2]))
    Z = np.rint(Z)
    keep = (u >= 0) & (u < w) & (v >= 0) & (v < h) & (Z >= 1) & (Z <= np.iinfo(np.uint16).max)
    flat = np.full(h * w, np.iinfo(np.uint16).max, dtype=np.uint16)
    np.minimum.at(flat, v[keep].astype(np.int64) * w + u[keep].astype(np.int64), Z[keep].astype(np.uint16))
    flat[flat == np.iinfo(np.uint16).max] = 0
    return flat.reshape(h, w)


def _depth_along_rows(depth_mm: np.ndarray, f_times_b: float, shift_px: float) -> np.ndarray:
    """The rectified case of ``depth_in_other_view`` (the other eye along x, same focal lengths and rows): each
    measured pixel moves along its row by its disparity f·B/Z, which is 4–5× cheaper than re-projecting it."""
    h, w = depth_mm.shape
    flat = depth_mm.reshape(-1)
    measured = np.flatnonzero(flat)
    z = flat[measured]
    x = measured % w - np.rint(np.float32(f_times_b) / z.astype(np.float32) - np.float32(shift_px)).astype(np.int64)
    keep = (x >= 0) & (x < w)
    out = np.full(h * w, np.iinfo(np.uint16).max, dtype=np.uint16)
    np.minimum.at(out, measured[keep] - (measured[keep] % w) + x[keep], z[keep])
    out[out == np.iinfo(np.uint16).max] = 0
    return out.reshape(h, w)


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


def _mask(depth: np.ndarray | Callable[[], np.ndarray], valid: np.ndarray | None, size: tuple[int, int]) -> np.ndarray:
    """255 where the view is valid (its validity map, else where it has a depth), 0 elsewhere."""
    where = (
        _resize(valid, size, cv2.INTER_NEAREST) > 0
        if valid is not None
        else (depth() if callable(depth) else depth) > 0
    )
    return np.where(where, 255, 0).astype(np.uint8)


def _resize(image: np.ndarray, size: tuple[int, int], interpolation: int) -> np.ndarray:
    return image if image.shape[1::-1] == size else cv2.resize(image, size, interpolation=interpolation)


def _kept_frames(rec: ZedRecording, every: int) -> list[dict[str, Any]]:
    tracked = [f for f in rec.frames if rec.poses.get(f["frame_index"]) is not None]
    return tracked[::every]


@dataclass(frozen=True)
class _Rig:
    """The rectified pair at the export's size."""

    size: tuple[int, int]
    K_left: np.ndarray
    K_right: np.ndarray
    right_offset: np.ndarray  # (4, 4): right camera-to-world = left camera-to-world @ right_offset
    centre_mm: np.ndarray
    same_cameras: bool  # both eyes share their intrinsics: written once at the top of transforms.json

    @classmethod
    def of(cls, source: ZedRecording | ZedPair, max_side: int | None) -> _Rig:
        size = scaled_size(source.width, source.height, max_side)
        offset = np.eye(4)
        offset[:3, 3] = source.right_centre_mm
        K_left = scale_intrinsics(source.K_left, source.width, source.height, *size)
        K_right = scale_intrinsics(source.K_right, source.width, source.height, *size)
        same = bool(np.allclose(K_left, K_right, rtol=0, atol=1e-9))
        return cls(size, K_left, K_right, offset, source.right_centre_mm, same)


@dataclass(frozen=True)
class _Instant:
    """One stereo instant: per eye its image, its depth (None: the left's re-projected) and validity (None: where
    there is a depth), the left camera-to-world pose and what to record about it."""

    stem: str
    c2w: np.ndarray
    images: dict[str, np.ndarray]
    depths: dict[str, np.ndarray | None]
    valid: dict[str, np.ndarray | None]
    extra: dict[str, Any]


def _recording_instants(
    rec: ZedRecording, kept: list[dict[str, Any]], eyes: tuple[str, ...], store: ArrayStore
) -> Iterator[_Instant]:
    arrays = {"left": rec.left, "depth": rec.depth or "", **({"right": rec.right or ""} if "right" in eyes else {})}
    indices = [f["array_index"] for f in kept]
    streams = {name: frames_in_order(store.open_array(a), indices) for name, a in arrays.items()}
    for frame in kept:
        got = {name: next(stream)[1] for name, stream in streams.items()}
        pose = rec.poses[frame["frame_index"]]
        assert pose is not None  # _kept_frames keeps tracked frames only
        yield _Instant(
            stem=f"{frame['frame_index'] + 1:06d}",
            c2w=pose,
            images={eye: got[eye] for eye in eyes},
            depths={"left": got["depth"], "right": None},
            valid={"left": None, "right": None},
            extra={"piv3etl_frame_index": int(frame["frame_index"]), "piv3etl_pts_s": float(frame["pts_s"])},
        )


def _pair_instants(pair: ZedPair, eyes: tuple[str, ...], store: ArrayStore) -> Iterator[_Instant]:
    def read(path: str | None) -> np.ndarray | None:
        return np.asarray(store.open_array(path)[...]) if path else None

    images = {"left": read(pair.left), "right": read(pair.right)}
    yield _Instant(
        stem=pair.pair_index,
        c2w=np.eye(4),  # a pair has no trajectory: its left camera is the world
        images={eye: image for eye, image in images.items() if eye in eyes and image is not None},
        depths={"left": read(pair.depth_left), "right": read(pair.depth_right)},
        valid={"left": read(pair.valid_left), "right": read(pair.valid_right)},
        extra={"piv3etl_pair_index": pair.pair_index},
    )


def _fill_folder(
    instants: Iterator[_Instant],
    rig: _Rig,
    options: NerfstudioOptions,
    pool: ThreadPoolExecutor,
    report: ExportReport,
    info: dict[str, Any],
) -> Callable[[Path], dict[str, Any]]:
    """What ``commit_folder`` runs: every instant's views as files, then ``transforms.json`` naming them."""
    params = [cv2.IMWRITE_PNG_COMPRESSION, options.png_compression]

    def fill(tmp: Path) -> dict[str, Any]:
        for sub in ("images", "depth", *(("masks",) if options.masks else ())):
            (tmp / sub).mkdir()
        frames_out, val = [], []
        writes = BoundedWrites(pool, report, limit=48)
        for n, instant in enumerate(instants):
            measured = instant.depths["left"]
            if measured is None:
                raise ExportSelectionError(f"{info['source_path']}: no left depth at {instant.stem}")
            left_depth = _resize(measured, rig.size, cv2.INTER_NEAREST)
            for eye, image in instant.images.items():
                measured_here = instant.depths[eye]
                depth: np.ndarray | Callable[[], np.ndarray]
                if eye == "left":
                    c2w, depth = instant.c2w, left_depth
                elif measured_here is None:  # the left depth re-projected, on the writing pool
                    c2w = instant.c2w @ rig.right_offset
                    depth = partial(depth_in_other_view, left_depth, rig.K_left, rig.K_right, rig.centre_mm)
                else:
                    c2w, depth = instant.c2w @ rig.right_offset, _resize(measured_here, rig.size, cv2.INTER_NEAREST)
                entry: dict[str, Any] = {
                    "file_path": f"images/{eye}_{instant.stem}.png",
                    "depth_file_path": f"depth/{eye}_{instant.stem}.png",
                    "transform_matrix": opencv_to_nerfstudio(c2w).tolist(),
                    **instant.extra,
                    "piv3etl_eye": eye,
                }
                if not rig.same_cameras:
                    entry.update(_camera(rig.K_left if eye == "left" else rig.K_right, *rig.size))
                writes.submit(tmp / entry["file_path"], _resize(image, rig.size, cv2.INTER_AREA), params)
                writes.submit(tmp / entry["depth_file_path"], depth, params)
                if options.masks:
                    entry["mask_path"] = f"masks/{eye}_{instant.stem}.png"
                    writes.submit(tmp / entry["mask_path"], partial(_mask, depth, instant.valid[eye], rig.size), params)
                frames_out.append(entry)
                if options.val_every and n % options.val_every == options.val_every - 1:
                    val.append(entry["file_path"])
        writes.wait()
        transforms: dict[str, Any] = {"camera_model": "OPENCV"}
        if rig.same_cameras:
            transforms.update(_camera(rig.K_left, *rig.size))
        transforms["frames"] = frames_out
        if options.val_every:
            held_out = set(val)
            transforms["train_filenames"] = [f["file_path"] for f in frames_out if f["file_path"] not in held_out]
            transforms["val_filenames"] = val
            transforms["test_filenames"] = val
        # Written last inside the temporary folder: it names only files that are already there.
        (tmp / "transforms.json").write_text(json.dumps(transforms, indent=1) + "\n")
        report.file_written()
        return {"files": sum(1 for p in tmp.rglob("*") if p.is_file()), **info, "options": asdict(options)}

    return fill


@dataclass(frozen=True)
class _Folder:
    """One unit: a folder of the export, the version (fingerprint) it is written at, and what it shows."""

    name: str
    version: str
    source: ZedRecording | ZedPair


class NerfstudioExport:
    """The export as a job (export/job.py): one unit per folder that is new or whose rows or options changed."""

    kind = "export"

    def __init__(
        self,
        store_root: str | Path | Location,
        out: str | Path,
        *,
        sets: list[str] | None = None,
        scenes: list[str] | None = None,
        options: NerfstudioOptions | None = None,
        overwrite: bool = False,
        threads: int = 2,
        on_files: Callable[[int], None] | None = None,
    ):
        self.store_root, self.out = store_root, Path(out)
        self.sets, self.scenes, self.overwrite, self.threads = sets, scenes, overwrite, threads
        self.options = options or NerfstudioOptions()
        self.report = ExportReport(out=str(self.out.resolve()), on_files=on_files)
        self.run_id = f"nerfstudio-{self.out.name}"
        self._lineage: dict[str, Any] = {}
        self._folders: dict[str, str] = {}

    def __getstate__(self) -> dict[str, Any]:  # to a worker: no progress callback, no selection
        state = dict(self.__dict__)
        state["report"] = ExportReport(out=self.report.out)
        return state

    def _folders_to_write(self, selection: StoreSelection) -> list[_Folder]:
        named = bool(self.sets or self.scenes)
        folders = []
        for scene in selection.check_sets(self.sets) if self.sets or not named else []:
            try:
                rec = selection.zed_recording(scene)
            except ExportSelectionError as exc:
                if named:
                    raise
                self.report.skipped_sets[scene] = str(exc)
                continue
            folders.append(_Folder(scene, fingerprint(rec.fingerprint_parts(), asdict(self.options)), rec))
        for scene in selection.check_photo_scenes(self.scenes) if self.scenes or not named else []:
            pairs = selection.zed_pairs(scene)
            for pair in pairs:
                name = f"photo-{scene}" if len(pairs) == 1 else f"photo-{scene}-{pair.pair_index}"
                folders.append(_Folder(name, fingerprint(pair.fingerprint_parts(), asdict(self.options)), pair))
        return folders

    def plan_export(self) -> Planned:
        selection = StoreSelection(self.store_root)
        self._root = selection.root
        folders = self._folders_to_write(selection)
        previous = claim_output(self.out, "nerfstudio", self.overwrite)
        self._folders = {**previous.get("sets", {}), **{f.name: f.version for f in folders}}
        self._lineage = selection.lineage("nerfstudio", options=asdict(self.options))
        due = []
        for folder in folders:
            if is_current(self.out, folder.name, folder.version):
                self.report.skipped_existing.append(folder.name)
            else:
                due.append(WorkUnit(f"nerfstudio-{folder.name}", folder))
        return Planned([("write", due)])

    def run_unit(self, phase: str, unit: WorkUnit) -> UnitResult:
        folder: _Folder = unit.payload
        store = ArrayStore(self._root)
        options, source = self.options, folder.source
        with ThreadPoolExecutor(max_workers=self.threads, thread_name_prefix="piv3etl-export") as pool:
            if isinstance(source, ZedRecording):
                kept = _kept_frames(source, options.every)
                info = {
                    "source_path": source.source_path,
                    "frame_index": [int(f["frame_index"]) for f in kept],
                    "untracked_frames": sum(1 for v in source.poses.values() if v is None),
                }
                eyes = ("left", "right") if options.right and source.right else ("left",)
                instants = _recording_instants(source, kept, eyes, store)
            else:
                info = {"source_path": source.source_path, "pair_index": source.pair_index}
                instants = _pair_instants(source, ("left", "right") if options.right else ("left",), store)
            fill = _fill_folder(instants, _Rig.of(source, options.max_side), options, pool, self.report, info)
            commit_folder(self.out, folder.name, folder.version, fill, self.report)
        return UnitResult(counts={"folder": folder.name, "files": self.report.written.get(folder.name, 0)})

    def finish_export(self, planned: Planned, results: list[UnitResult]) -> ExportReport:
        for r in results:
            self.report.written[r.counts["folder"]] = r.counts["files"]
        write_lineage(self.out, {**self._lineage, "sets": dict(sorted(self._folders.items()))})
        return self.report

    def abort(self) -> None:
        """Nothing to remove: a folder being written is under a hidden temporary name (commit_folder)."""


def export_nerfstudio(
    store_root: str | Path | Location,
    out: str | Path,
    *,
    sets: list[str] | None = None,
    scenes: list[str] | None = None,
    options: NerfstudioOptions | None = None,
    overwrite: bool = False,
    threads: int = 2,
    on_files: Callable[[int], None] | None = None,
    executor: Executor | None = None,
) -> ExportReport:
    """Write one nerfstudio dataset per ZED recording (``OUT/<set>``) and per photo scene with a ZED pair
    (``OUT/photo-<scene>``) of ``store_root`` (see the module doc); with ``sets`` or ``scenes``, only those. A set
    asked for by name that has no ZED recording or no poses raises ``ExportSelectionError``; without names, such
    sets are reported as skipped. ``executor``: where the folders are written (default here, one after another)."""
    job = NerfstudioExport(
        store_root,
        out,
        sets=sets,
        scenes=scenes,
        options=options,
        overwrite=overwrite,
        threads=threads,
        on_files=on_files,
    )
    return run_export(job, executor)
