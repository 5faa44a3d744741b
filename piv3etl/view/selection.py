"""What ``piv3etl view`` shows, read from the manifests: video sets on their aligned grid and photo pairs.

Plain rows and array paths only — no pixels and no Rerun here, so the selection (and its errors) is tested and
used without the optional viewer installed. Each table is read as its readers are told to: the newest run's row
per source (``videos``, ``images``), per set and camera (``alignment``), per camera pair (``registration``).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from piv3etl.decode.zed_calib import StereoCalibration
from piv3etl.derive.stereo import rectification
from piv3etl.errors import ViewSelectionError
from piv3etl.store.query import connect

TABLES = ["videos", "frames", "alignment", "depth", "poses", "images", "registration"]


@dataclass(frozen=True)
class Frame:
    """One decoded frame of a clip that falls on the set's aligned grid."""

    frame_index: int
    pts_s: float
    array_index: int
    aligned_index: int
    flags: tuple[str, ...]
    dropped_before: int
    motion_x: float | None
    motion_y: float | None


@dataclass(frozen=True)
class Clip:
    """One camera's recording in a set: its frames array and the frames on the aligned grid."""

    camera: str
    array: str
    fps: float
    frames: tuple[Frame, ...]  # aligned frames, by aligned_index
    decoded_frames: int


@dataclass(frozen=True)
class ZedStereo:
    """The ZED recording's derived arrays (same frame numbering as its left frames) and geometry."""

    right: str | None
    depth: str | None
    confidence: str | None
    intrinsics: np.ndarray | None  # (3, 3) rectified left camera matrix at the stored resolution
    size: tuple[int, int] | None  # (width, height) the intrinsics belong to
    poses: tuple[tuple[int, np.ndarray], ...]  # (frame_index, (4, 4) camera-to-world, mm)


@dataclass(frozen=True)
class VideoSet:
    scene: str
    clips: dict[str, Clip]
    alignment: tuple[dict[str, Any], ...]
    grid_frames: int
    zed: ZedStereo | None
    problems: tuple[str, ...] = ()  # what of this set cannot be shown, one sentence each


@dataclass(frozen=True)
class Shot:
    camera: str
    array: str
    width: int
    height: int
    flags: tuple[str, ...]
    sharpness: float | None
    source_path: str


@dataclass(frozen=True)
class PhotoPair:
    scene: str
    pair_index: str
    shots: dict[str, Shot]
    registrations: tuple[dict[str, Any], ...] = field(default=())

    @property
    def flagged(self) -> bool:
        return any(s.flags for s in self.shots.values()) or any(r["status"] != "ok" for r in self.registrations)


def _rows(con: Any, sql: str, params: list[Any] | None = None) -> list[dict[str, Any]]:
    cursor = con.execute(sql, params or [])
    names = [d[0] for d in cursor.description]
    return [dict(zip(names, row)) for row in cursor.fetchall()]


def _scenes(con: Any, table: str) -> list[str]:
    """The scenes of ``videos`` (video sets) or ``images`` (photo scenes), sorted."""
    return [r[0] for r in con.execute(f"SELECT DISTINCT scene FROM {table} ORDER BY scene").fetchall()]


def _check_names(asked: list[str], known: list[str], what: str) -> None:
    missing = [name for name in asked if name not in known]
    if missing:
        shown = ", ".join(known[:12]) + (" …" if len(known) > 12 else "") if known else "none"
        raise ViewSelectionError(f"no {what} {', '.join(map(repr, missing))} in this store (it has: {shown})")


def _intrinsics(row: dict[str, Any]) -> tuple[np.ndarray, tuple[int, int]]:
    """The rectified left camera matrix the depth was computed in (``P1`` of the rectification, or the
    calibration's own matrix when the inputs were already rectified, as the ZED's are)."""
    calib = StereoCalibration.from_dict(json.loads(row["calibration"]))
    if row["inputs_rectified"]:
        k = calib.left.matrix
    else:
        k = rectification(calib).P1[:, :3]
    return np.asarray(k, dtype=np.float64), (calib.width, calib.height)


def _zed_stereo(con: Any, left: dict[str, Any]) -> tuple[ZedStereo, list[str]]:
    group = left["array"].rsplit("/", 1)[0]
    depth_rows = _rows(
        con,
        'SELECT kind, "array", calibration, inputs_rectified FROM depth WHERE starts_with("array", ?) '
        "QUALIFY row_number() OVER (PARTITION BY kind ORDER BY run_id DESC) = 1",
        [group + "/"],
    )
    by_kind = {r["kind"]: r for r in depth_rows}
    poses = _rows(
        con,
        "SELECT frame_index, pose FROM poses WHERE cache_key = ? AND source_path = ? "
        "QUALIFY row_number() OVER (PARTITION BY frame_index ORDER BY run_id DESC) = 1 ORDER BY frame_index",
        [left["cache_key"], left["source_path"]],
    )
    problems = []
    depth = by_kind.get("depth_left")
    if depth is None:
        problems.append(
            "the ZED recording has no depth (ingest computes it when the set has a calib.txt or an "
            "SN<serial>.conf): no depth image and no point cloud"
        )
    if not poses:
        problems.append("the ZED recording has no poses (odometry needs depth): no camera path")
    k, size = _intrinsics(depth) if depth is not None else (None, None)
    right = group + "/right" if _has_array(con, group + "/right") else None
    stereo = ZedStereo(
        right=right,
        depth=depth["array"] if depth else None,
        confidence=by_kind["confidence"]["array"] if "confidence" in by_kind else None,
        intrinsics=k,
        size=size,
        poses=tuple((int(r["frame_index"]), np.asarray(r["pose"], dtype=np.float64).reshape(4, 4)) for r in poses),
    )
    return stereo, problems


def _has_array(con: Any, path: str) -> bool:
    # The right eye is an array of the same group, not a row of its own: it is listed in the arrays table.
    return bool(con.execute("SELECT count(*) FROM arrays WHERE path = ?", [path]).fetchone()[0])


def video_sets(store: str | os.PathLike[str] | Any, names: list[str] | None = None) -> list[VideoSet]:
    """The video sets ``names`` (default: all), each with its clips' aligned frames."""
    con = connect(store, only=[*TABLES, "arrays"])
    known = _scenes(con, "videos")
    _check_names(names or [], known, "video set")
    result = []
    for scene in names or known:
        videos = _rows(
            con,
            'SELECT camera, "array", fps, cache_key, source_path FROM videos WHERE scene = ? AND "array" IS NOT NULL '
            "QUALIFY row_number() OVER (PARTITION BY camera, source_path ORDER BY run_id DESC) = 1 ORDER BY camera",
            [scene],
        )
        alignment = _rows(
            con,
            "SELECT camera, method, offset_s, offset_frames, confidence, status, message, flags, grid_fps, "
            "grid_frames, aligned_frames, grid_gaps, cache_key FROM alignment WHERE scene = ? "
            "QUALIFY row_number() OVER (PARTITION BY camera ORDER BY aligned_at DESC) = 1 ORDER BY camera",
            [scene],
        )
        clips: dict[str, Clip] = {}
        problems: list[str] = []
        for video in videos:
            frames = _rows(
                con,
                "SELECT frame_index, pts_s, array_index, aligned_index, flags, dropped_before, motion_x, motion_y "
                'FROM frames WHERE "array" = ? ORDER BY frame_index',
                [video["array"]],
            )
            aligned = tuple(
                Frame(
                    frame_index=int(f["frame_index"]),
                    pts_s=float(f["pts_s"]),
                    array_index=int(f["array_index"]),
                    aligned_index=int(f["aligned_index"]),
                    flags=tuple(f["flags"] or ()),
                    dropped_before=int(f["dropped_before"] or 0),
                    motion_x=f["motion_x"],
                    motion_y=f["motion_y"],
                )
                for f in frames
                if f["aligned_index"] is not None and f["array_index"] is not None
            )
            if not aligned:
                row = next((a for a in alignment if a["camera"] == video["camera"]), None)
                why = f"alignment {row['status']}: {row['message'] or 'no message'}" if row else "no alignment row"
                problems.append(
                    f"{video['camera']} has no frame on the aligned grid ({why}); align it with "
                    "`piv3etl ingest … --offset SET:CAMERA=S`, or `--no-clip-limits` for clips shorter than 25 s"
                )
                continue
            clips[video["camera"]] = Clip(video["camera"], video["array"], float(video["fps"]), aligned, len(frames))
        zed = None
        if "zed" in clips:
            left = next(v for v in videos if v["camera"] == "zed")
            zed, zed_problems = _zed_stereo(con, left)
            problems += zed_problems
        grid = max((int(a["grid_frames"]) for a in alignment if a["grid_frames"] is not None), default=0)
        if not clips:
            problems.insert(0, "no camera of this set has aligned frames: nothing to play on the aligned grid")
        result.append(VideoSet(scene, clips, tuple(alignment), grid, zed, tuple(problems)))
    return result


def photo_pairs(store: str | os.PathLike[str] | Any, scenes: list[str] | None = None) -> list[PhotoPair]:
    """The photo scenes ``scenes`` (default: all), one pair per scene and pairing index."""
    con = connect(store, only=["images", "registration"])
    known = _scenes(con, "images")
    _check_names(scenes or [], known, "photo scene")
    wanted = scenes or known
    images = _rows(
        con,
        'SELECT scene, camera, pair_index, "array", width, height, flags, sharpness, source_path FROM images '
        'WHERE "array" IS NOT NULL AND list_contains(?, scene) '
        "QUALIFY row_number() OVER (PARTITION BY camera, source_path ORDER BY run_id DESC) = 1 "
        "ORDER BY scene, pair_index, camera",
        [wanted],
    )
    registrations = _rows(
        con,
        "SELECT scene, camera_from, camera_to, array_from, array_to, homography, status, reason, uncertainty_px, "
        "inliers, overlap FROM registration WHERE media = 'image' AND list_contains(?, scene) "
        "QUALIFY row_number() OVER (PARTITION BY scene, camera_from, camera_to ORDER BY run_id DESC) = 1",
        [wanted],
    )
    pairs: dict[tuple[str, str], dict[str, Shot]] = {}
    for r in images:
        shot = Shot(
            r["camera"],
            r["array"],
            int(r["width"]),
            int(r["height"]),
            tuple(r["flags"] or ()),
            r["sharpness"],
            r["source_path"],
        )
        pairs.setdefault((r["scene"], r["pair_index"] or r["scene"]), {})[r["camera"]] = shot
    result = []
    for (scene, pair_index), shots in sorted(pairs.items()):
        arrays = {s.array for s in shots.values()}
        regs = tuple(
            r for r in registrations if r["scene"] == scene and r["array_from"] in arrays and r["array_to"] in arrays
        )
        result.append(PhotoPair(scene, pair_index, shots, regs))
    return result
