"""One call for a synchronised sample of a video set: every camera's frame at a point of the set's aligned grid, the
ZED depth in metres with its confidence, intrinsics and pose, and the registration to the other cameras.

    from piv3etl.data import Capture
    sample = Capture("out/store").sample("set01", 10)
    sample.cameras["canon"].rgb          # (H, W, 3) uint8, the Canon frame shown at grid point 10
    sample.zed.depth_m, sample.zed.K, sample.zed.T_c2w

Conventions (docs/training.md): camera axes are OpenCV's (x right, y down, z forward, right-handed); ``T_c2w`` maps
camera to world coordinates in **metres**, the world being the ZED's first tracked frame; ``K`` is the rectified
left camera at the stored resolution, pixel centres at integer coordinates. Depth 0 means no depth.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from piv3etl.data.selection import StoreSelection, VideoSet, ZedRecording
from piv3etl.errors import ExportSelectionError, WindowError
from piv3etl.store.tiles import ByteCache, TiledArray, Window

DEFAULT_CACHE_BYTES = 256 << 20


@dataclass(frozen=True)
class CameraFrame:
    """One camera's frame at a grid point: ``rgb`` (H, W, 3) uint8 (or the window asked for)."""

    camera: str
    rgb: np.ndarray
    pts_s: float  # the frame's own presentation time (its clip's timeline)
    frame_index: int  # in the clip's decode order (frames.frame_index)
    array: str
    array_index: int  # along axis 0 of ``array``
    gap_filled: bool  # no frame was aligned to this grid point: the nearest in time is shown


@dataclass(frozen=True)
class ZedFrame:
    """The ZED's left, rectified view at a grid point, with what 3-D work needs."""

    frame_index: int
    depth_m: np.ndarray  # (H, W) float32 metres, 0 = no depth
    confidence: np.ndarray | None  # (H, W) uint8 1–100, 100 = least trustworthy; None when not stored
    K: np.ndarray  # (3, 3) rectified left camera, stored resolution (shifted to the window when one is asked)
    T_c2w: np.ndarray | None  # (4, 4) metres, camera → world (first tracked frame); None = not tracked
    baseline_m: float  # rectified left → right baseline


@dataclass(frozen=True)
class Registration:
    """A homography between two cameras' pixels from the ``registration`` table (status ok), at the sampled grid
    point nearest to the one asked for (``grid_index``)."""

    camera_from: str
    camera_to: str
    matrix: np.ndarray  # (3, 3): from pixels → to pixels, full resolution, pixel centres at integers
    grid_index: int
    uncertainty_px: float | None


@dataclass(frozen=True)
class Sample:
    scene: str
    index: int  # grid point
    time_s: float  # on the set's reference timeline: overlap_start_s + index / grid_fps
    cameras: dict[str, CameraFrame]
    zed: ZedFrame | None
    registration: list[Registration]
    not_aligned: dict[str, str]  # cameras of the set with no frame on the grid, and why


class Capture:
    """A store's video sets for reading, at the table versions current when it is made. Arrays are
    opened on first use in each process and read through ``TiledArray`` (only the tiles a window touches, one
    cache of ``cache_bytes`` per process)."""

    def __init__(self, store: str | os.PathLike[str] | Any, *, cache_bytes: int = DEFAULT_CACHE_BYTES):
        self.selection = StoreSelection(store)
        self.cache_bytes = cache_bytes
        self._sets: dict[str, VideoSet] = {}
        self._zed: dict[str, ZedRecording | None] = {}
        self._open: dict[str, TiledArray] = {}
        self._pid = os.getpid()
        self._cache = ByteCache(cache_bytes)

    @property
    def sets(self) -> list[str]:
        return list(self.selection.sets)

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_open"], state["_cache"] = {}, None  # a DataLoader worker opens its own arrays and cache
        return state

    def video_set(self, scene: str) -> VideoSet:
        if scene not in self._sets:
            self.selection.check_sets([scene])
            self._sets[scene] = self.selection.video_set(scene)
        return self._sets[scene]

    def zed_recording(self, scene: str) -> ZedRecording | None:
        """The set's ZED recording with depth and poses, or None when it has none (``selection.zed_recording``
        raises with the reason)."""
        if scene not in self._zed:
            try:
                self._zed[scene] = self.selection.zed_recording(scene)
            except ExportSelectionError:
                self._zed[scene] = None
        return self._zed[scene]

    def array(self, path: str) -> TiledArray:
        """The array at ``path``, opened once per process."""
        if self._pid != os.getpid() or self._cache is None:
            self._open, self._pid, self._cache = {}, os.getpid(), ByteCache(self.cache_bytes)
        if path not in self._open:
            store = self.selection.store
            self._open[path] = TiledArray(store.open_array(path), store.zarr_store(read_only=True), path, self._cache)
        return self._open[path]

    def grid_frames(self, scene: str) -> int:
        return self.video_set(scene).grid_frames

    def sample(self, scene: str, index: int, *, window: Window | None = None) -> Sample:
        """Every aligned camera's frame at grid point ``index`` of ``scene`` (``window`` = (y0, y1, x0, x1) cuts
        each camera's frame and the ZED maps, checked against each array's shape), the ZED depth, confidence,
        ``K`` and ``T_c2w`` when the set has a ZED recording with depth, and the ok registrations."""
        vs = self.video_set(scene)
        if not 0 <= index < vs.grid_frames:
            raise WindowError(f"{scene}: grid point {index} outside 0–{vs.grid_frames - 1} (its aligned overlap)")
        cameras = {}
        for camera, track in vs.tracks.items():
            row = track.frames[int(track.chosen[index])]
            image = self.array(row["array"]).read(int(row["array_index"]), window)
            cameras[camera] = CameraFrame(
                camera,
                image,
                float(row["pts_s"]),
                int(row["frame_index"]),
                row["array"],
                int(row["array_index"]),
                bool(track.gap_filled[index]),
            )
        zed = self._zed_frame(scene, cameras.get("zed"), window)
        return Sample(
            scene=scene,
            index=index,
            time_s=vs.overlap_start_s + index / vs.grid_fps if vs.grid_fps else 0.0,
            cameras=cameras,
            zed=zed,
            registration=self._registration(scene, index),
            not_aligned=dict(vs.not_aligned),
        )

    def _zed_frame(self, scene: str, left: CameraFrame | None, window: Window | None) -> ZedFrame | None:
        rec = self.zed_recording(scene)
        if rec is None or left is None or rec.depth is None:
            return None
        i = left.array_index  # the depth and confidence arrays run parallel to the left view's frames
        depth = self.array(rec.depth).read(i, window).astype(np.float32) / 1000.0
        confidence = self.array(rec.confidence).read(i, window) if rec.confidence else None
        K = rec.K_left.astype(np.float64).copy()
        if window is not None:
            K[0, 2] -= window[2]
            K[1, 2] -= window[0]
        pose = rec.poses.get(left.frame_index)
        T = None
        if pose is not None:
            T = pose.copy()
            T[:3, 3] /= 1000.0  # the store's poses are in mm
        return ZedFrame(left.frame_index, depth, confidence, K, T, float(np.linalg.norm(rec.right_centre_mm)) / 1000.0)

    def _registration(self, scene: str, index: int) -> list[Registration]:
        rows = [
            r
            for r in self.selection.rows("registration")
            if r["scene"] == scene and r["media"] == "video" and r["status"] == "ok" and r["homography"]
        ]
        nearest: dict[tuple[str, str], dict[str, Any]] = {}
        for r in rows:
            pair = (r["camera_from"], r["camera_to"])
            best = nearest.get(pair)
            if best is None or abs(int(r["index"]) - index) < abs(int(best["index"]) - index):
                nearest[pair] = r
        return [
            Registration(
                a,
                b,
                np.asarray(r["homography"], np.float64).reshape(3, 3),
                int(r["index"]),
                r.get("uncertainty_px"),
            )
            for (a, b), r in sorted(nearest.items())
        ]
