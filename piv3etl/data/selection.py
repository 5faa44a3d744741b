"""What an export reads, chosen one way for every layout: the store's video sets on their aligned grid, the ZED
recordings with their rectified cameras and poses, and the lineage (store, runs, table versions) of what was read.

The manifest tables are read once, at one set of Delta versions (the current ones when the selection is made), so
an export never mixes rows of two commits even while an ingest runs beside it; ``lineage()`` names those versions.

The aligned grid of a set (``alignment``): grid point ``i`` is the instant ``overlap_start_s + i / grid_fps`` of
the common overlap, the same for every camera of the set. A camera's frame at grid point ``i`` is the one with
``aligned_index = i``, or — at a grid gap (a slower camera, a dropped frame) — the frame nearest in time; each
``Track`` says which grid points were gap-filled, so a layout can record it.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from piv3etl import PIPELINE_VERSION, __version__
from piv3etl.errors import ExportSelectionError
from piv3etl.store.location import Location
from piv3etl.store.manifest import Manifests, require_store
from piv3etl.store.zarr_store import ArrayStore

TABLES_READ = ("alignment", "frames", "poses", "depth", "videos", "images", "runs", "registration", "cameras")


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


def frames_in_order(array: Any, indices: Iterable[int]) -> Iterator[tuple[int, np.ndarray]]:
    """``(index, frame)`` of ``array`` for each of ``indices``, reading one shard (or chunk) of frames per request:
    indices that mostly ascend (a grid, every N-th frame) read each shard once, and memory stays one shard."""
    block = array.shards[0] if array.shards else array.chunks[0]
    cached_start, cached = -1, np.empty((0,))
    for i in indices:
        start = int(i) - int(i) % block
        if start != cached_start:
            cached_start, cached = start, np.asarray(array[start : min(start + block, array.shape[0])])
        yield int(i), cached[int(i) - start]


@dataclass(frozen=True)
class Track:
    """One aligned camera of a set on the set's grid."""

    camera: str
    alignment: dict[str, Any]
    frames: list[dict[str, Any]]  # the video's frames rows, by frame_index
    chosen: np.ndarray  # (grid_frames,) position in ``frames`` of the frame shown at each grid point
    gap_filled: np.ndarray  # (grid_frames,) bool: no frame was aligned to this grid point, the nearest is shown

    @property
    def array(self) -> str:
        return str(self.frames[0]["array"])

    def rows(self) -> list[dict[str, Any]]:
        """The frames row shown at each grid point."""
        return [self.frames[int(r)] for r in self.chosen]

    def fingerprint_parts(self) -> list[Any]:
        return [self.camera, self.alignment["alignment_key"], [self.frames[int(r)]["checksum"] for r in self.chosen]]


@dataclass(frozen=True)
class VideoSet:
    """A video set: its aligned cameras on the common grid, and why the others are not."""

    scene: str
    tracks: dict[str, Track]
    not_aligned: dict[str, str]  # camera → status: message
    grid_fps: float
    grid_frames: int
    overlap_start_s: float


@dataclass(frozen=True)
class ZedRecording:
    """A ZED recording of a set: rectified left (``frames``) and right views, left depth (uint16 mm) and
    confidence arrays, the rectified cameras at the stored resolution and the left camera's poses."""

    scene: str
    source_path: str
    frames: list[dict[str, Any]]  # the left view's frames rows, by frame_index
    left: str
    right: str | None
    depth: str | None
    confidence: str | None
    width: int
    height: int
    K_left: np.ndarray  # (3, 3)
    K_right: np.ndarray  # (3, 3)
    right_centre_mm: np.ndarray  # (3,) in the left rectified camera's frame
    poses: dict[int, np.ndarray | None]  # frame_index → (4, 4) camera-to-world (mm, y down), None = not tracked
    calibration: str  # the depth row's calibration JSON
    pose_rows: list[dict[str, Any]] = field(repr=False)

    def fingerprint_parts(self) -> list[Any]:
        return [
            self.source_path,
            [f["checksum"] for f in self.frames],
            self.calibration,
            [[r["frame_index"], r["tracked"], r["pose"]] for r in self.pose_rows],
            self.depth,
            self.right,
        ]


@dataclass(frozen=True)
class ZedPair:
    """A ZED stereo pair of a photo scene: rectified left and right images, both depths (uint16 mm) and validity
    maps, and the rectified cameras at the stored resolution."""

    scene: str
    pair_index: str
    source_path: str
    left: str
    right: str | None
    depth_left: str
    depth_right: str | None
    valid_left: str | None
    valid_right: str | None
    width: int
    height: int
    K_left: np.ndarray
    K_right: np.ndarray
    right_centre_mm: np.ndarray
    calibration: str
    checksums: tuple[str, ...]

    def fingerprint_parts(self) -> list[Any]:
        return [self.source_path, self.pair_index, self.calibration, list(self.checksums)]


def fingerprint(*parts: Any) -> str:
    """A short, stable digest of JSON-able ``parts``: what a layout's folder was made from (rows and options)."""
    text = json.dumps(parts, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:32]


class StoreSelection:
    """The rows an export reads, at one set of table versions. ``sets`` lists the video sets."""

    def __init__(self, store_root: str | Location | Any):
        self.root = require_store(store_root)
        self.store = ArrayStore(self.root)
        manifests = Manifests(self.root / "manifests")
        self.versions = manifests.versions()
        self._tables = {t: manifests.read(t, version=self.versions.get(t)).to_pylist() for t in TABLES_READ}
        self.sets = sorted({a["scene"] for a in self._tables["alignment"]})
        self._used_runs: set[str] = set()

    def rows(self, table: str) -> list[dict[str, Any]]:
        return self._tables[table]

    def check_sets(self, wanted: list[str] | None) -> list[str]:
        """The sets to export (all when ``wanted`` is empty), or an ``ExportSelectionError`` listing the sets that
        exist."""
        unknown = sorted(set(wanted or ()) - set(self.sets))
        if unknown:
            raise ExportSelectionError(
                f"no video set {', '.join(unknown)} in {self.root}; its sets: {', '.join(self.sets) or 'none'}"
            )
        return [s for s in self.sets if not wanted or s in wanted]

    def _used(self, rows: Iterable[dict[str, Any]]) -> None:
        self._used_runs.update(r["run_id"] for r in rows if r.get("run_id"))

    def video_set(self, scene: str) -> VideoSet:
        alignment = [a for a in self._tables["alignment"] if a["scene"] == scene]
        frames_by_video: dict[str, list[dict[str, Any]]] = {}
        for f in self._tables["frames"]:
            if f["scene"] == scene:
                frames_by_video.setdefault(f["cache_key"], []).append(f)
        tracks, not_aligned = {}, {}
        for a in sorted(alignment, key=lambda a: a["camera"]):
            frames = sorted(frames_by_video.get(a["cache_key"], []), key=lambda f: f["frame_index"])
            if a["status"] != "ok" or not a["grid_frames"] or not frames:
                not_aligned[a["camera"]] = f"{a['status']}: {a['message'] or 'no frame on the aligned grid'}"
                continue
            chosen, _ = grid_choice(
                np.asarray([f["pts_s"] for f in frames]),
                [f["aligned_index"] for f in frames],
                a["offset_s"],
                a["overlap_start_s"],
                a["grid_fps"],
                a["grid_frames"],
            )
            aligned = np.zeros(a["grid_frames"], dtype=bool)
            aligned[[f["aligned_index"] for f in frames if f["aligned_index"] is not None]] = True
            tracks[a["camera"]] = Track(a["camera"], a, frames, chosen, ~aligned)
            self._used([a, *frames])
        first = next(iter(tracks.values()), None)
        return VideoSet(
            scene,
            tracks,
            not_aligned,
            float(first.alignment["grid_fps"]) if first else 0.0,
            int(first.alignment["grid_frames"]) if first else 0,
            float(first.alignment["overlap_start_s"]) if first else 0.0,
        )

    def zed_recording(self, scene: str) -> ZedRecording:
        """The set's ZED recording, or an ``ExportSelectionError`` saying what is missing (no ZED clip, no
        depth/calibration, no poses)."""
        videos = [v for v in self._tables["videos"] if v["scene"] == scene and v["camera"] == "zed" and v["array"]]
        if not videos:
            raise ExportSelectionError(f"set {scene} has no ZED recording in {self.root}")
        video = sorted(videos, key=lambda v: v["source_path"])[0]
        key = video["cache_key"]
        depth = next((r for r in self._tables["depth"] if r["cache_key"] == key and r["kind"] == "depth_left"), None)
        if depth is None or not depth["calibration"]:
            raise ExportSelectionError(
                f"set {scene}: the ZED recording {video['source_path']} has no depth and calibration in the store "
                "(was it ingested with zed.depth off, or did its calibration fail? see the failures table)"
            )
        pose_rows = sorted((r for r in self._tables["poses"] if r["cache_key"] == key), key=lambda r: r["frame_index"])
        if not any(r["tracked"] for r in pose_rows):
            raise ExportSelectionError(
                f"set {scene}: the ZED recording {video['source_path']} has no tracked pose in the poses table"
            )
        frames = sorted((f for f in self._tables["frames"] if f["cache_key"] == key), key=lambda f: f["frame_index"])
        confidence = next(
            (r["array"] for r in self._tables["depth"] if r["cache_key"] == key and r["kind"] == "confidence"), None
        )
        group = video["array"].rsplit("/", 1)[0]
        right = f"{group}/right"
        shape = self.store.open_array(video["array"]).shape
        K_left, K_right, centre = self._cameras(key, None, depth["calibration"], int(shape[2]), int(shape[1]))
        self._used([video, depth, *pose_rows, *frames])
        return ZedRecording(
            scene=scene,
            source_path=video["source_path"],
            frames=frames,
            left=video["array"],
            right=right if self.store.has_array(right) else None,
            depth=depth["array"],
            confidence=confidence,
            width=int(shape[2]),
            height=int(shape[1]),
            K_left=K_left,
            K_right=K_right,
            right_centre_mm=centre,
            poses={
                r["frame_index"]: np.asarray(r["pose"], np.float64).reshape(4, 4) if r["tracked"] else None
                for r in pose_rows
            },
            calibration=depth["calibration"],
            pose_rows=pose_rows,
        )

    @property
    def photo_scenes(self) -> list[str]:
        """Photo scenes with a ZED pair that has depth."""
        keys = {r["cache_key"] for r in self._tables["depth"] if r["kind"] == "depth_left" and r["index"] is not None}
        return sorted({r["scene"] for r in self._tables["images"] if r["camera"] == "zed" and r["cache_key"] in keys})

    def check_photo_scenes(self, wanted: list[str] | None) -> list[str]:
        unknown = sorted(set(wanted or ()) - set(self.photo_scenes))
        if unknown:
            raise ExportSelectionError(
                f"no photo scene with a ZED pair named {', '.join(unknown)} in {self.root}; "
                f"scenes with one: {', '.join(self.photo_scenes) or 'none'}"
            )
        return [s for s in self.photo_scenes if not wanted or s in wanted]

    def zed_pairs(self, scene: str) -> list[ZedPair]:
        maps: dict[str, dict[str, dict[str, Any]]] = {}
        for r in self._tables["depth"]:
            if r["index"] is not None:
                maps.setdefault(r["cache_key"], {})[r["kind"]] = r
        pairs = []
        images = [r for r in self._tables["images"] if r["scene"] == scene and r["camera"] == "zed"]
        for image in sorted(images, key=lambda r: r["pair_index"] or r["source_path"]):
            kinds = maps.get(image["cache_key"], {})
            depth = kinds.get("depth_left")
            if depth is None or not depth["calibration"]:
                continue
            group = image["array"].rsplit("/", 1)[0]
            shape = self.store.open_array(image["array"]).shape
            K_left, K_right, centre = self._cameras(
                image["cache_key"], depth["index"], depth["calibration"], int(shape[1]), int(shape[0])
            )
            self._used([image, *kinds.values()])
            pairs.append(
                ZedPair(
                    scene=scene,
                    pair_index=image["pair_index"] or image["cache_key"][:8],
                    source_path=image["source_path"],
                    left=image["array"],
                    right=f"{group}/right" if self.store.has_array(f"{group}/right") else None,
                    depth_left=depth["array"],
                    depth_right=kinds["depth_right"]["array"] if "depth_right" in kinds else None,
                    valid_left=kinds["validity_left"]["array"] if "validity_left" in kinds else None,
                    valid_right=kinds["validity_right"]["array"] if "validity_right" in kinds else None,
                    width=int(shape[1]),
                    height=int(shape[0]),
                    K_left=K_left,
                    K_right=K_right,
                    right_centre_mm=centre,
                    calibration=depth["calibration"],
                    # The pair's content and how its maps were made (the cache key hashes inputs and parameters).
                    checksums=(image["source_sha256"], image["cache_key"], str(depth["stereo_params"])),
                )
            )
        return pairs

    def _cameras(
        self, key: str, index: str | None, calibration: str, width: int, height: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(K_left, K_right, right_centre_mm) of a pair or recording: its ``cameras`` rows, or — in a store
        written before that table — derived from the calibration its depth row kept, as ingest derives them."""
        rows = {r["eye"]: r for r in self._tables["cameras"] if r["cache_key"] == key and r["index"] == index}
        if {"left", "right"} <= set(rows) and all((r["width"], r["height"]) == (width, height) for r in rows.values()):
            self._used(rows.values())
            return (
                np.asarray(rows["left"]["K"], np.float64).reshape(3, 3),
                np.asarray(rows["right"]["K"], np.float64).reshape(3, 3),
                np.asarray(rows["right"]["centre_mm"], np.float64),
            )
        from piv3etl.decode.zed_calib import StereoCalibration
        from piv3etl.derive.stereo import rectified_cameras

        return rectified_cameras(StereoCalibration.from_dict(json.loads(calibration)), width=width, height=height)

    def lineage(self, layout: str, **extra: Any) -> dict[str, Any]:
        """What the export read: the store, every manifest table version, the runs whose rows it used."""
        return {
            "layout": layout,
            "store": str(self.root),
            "table_versions": dict(sorted(self.versions.items())),
            "runs": sorted(self._used_runs),
            "piv3etl_version": __version__,
            "pipeline_version": PIPELINE_VERSION,
            **extra,
        }
