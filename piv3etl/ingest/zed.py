"""Ingest of one ZED recording — SVO2 (no SDK), or a left|right side-by-side MP4/MOV from open capture tools —
decoded as a stream into rectified left and right (T, H, W, 3)
frame arrays, one ``videos`` row (camera ``zed``) and one ``frames`` row per frame, timed by the recording's own
nanosecond stamps. The left stream's rows carry the ego-motion cue, so the set alignment places the ZED next to the
Canon and the P20. SVO v1 needs the vendor SDK: a failure row says how to convert it."""

from __future__ import annotations

import zlib
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np

from piv3etl.config import IngestConfig
from piv3etl.decode.svo1 import Svo1Reader, pyzed_available
from piv3etl.decode.svo2 import SideBySideReader, Svo2Reader, svo_v1_error
from piv3etl.decode.zed_calib import calibration_for_size, read_calibration
from piv3etl.derive.align import MotionTracker
from piv3etl.derive.odometry import Odometry
from piv3etl.derive.stereo import compute_depth, num_disparities_for, rectification, rectify_pair
from piv3etl.errors import InputError
from piv3etl.ingest.rows import DepthMap, camera_rows, depth_rows, frame_rows, video_row
from piv3etl.ingest.units import Group, Unit, array_rows, group_attrs, group_path
from piv3etl.ingest.video import FRAME_DIMS
from piv3etl.records import failure_row
from piv3etl.store.zarr_store import ArrayStore


def ingest_zed_video(
    unit: Unit, group: Group, input_root: Path, store: ArrayStore, cfg: IngestConfig, run_id: str
) -> dict[str, list[dict[str, Any]]]:
    p = unit.primary
    rows: dict[str, list[dict[str, Any]]] = {
        "videos": [],
        "frames": [],
        "arrays": [],
        "failures": [],
        "depth": [],
        "poses": [],
        "cameras": [],
    }
    if p.format == "svo" and not pyzed_available():
        rows["failures"].append(failure_row(p.path, p.sha256, "decode_video", svo_v1_error(p.path), unit.key, run_id))
        return rows
    try:
        opener = Svo1Reader if p.format == "svo" else Svo2Reader if p.role == "zed_video" else SideBySideReader
        reader = opener(input_root / p.path, timeout_s=cfg.video.stall_timeout_s)
    except InputError as exc:
        rows["failures"].append(failure_row(p.path, p.sha256, "decode_video", exc, unit.key, run_id))
        return rows
    info = reader.info
    warnings, rect = [], None
    if unit.calibration is None:
        warnings.append("frames are not rectified: no calib.txt or SN<serial>.conf found for this recording")
    else:
        try:
            calib = calibration_for_size(
                read_calibration(input_root / unit.calibration.path), info.width, info.height, unit.calibration.path
            )
            rect = rectification(calib)
        except InputError as exc:
            warnings.append(f"frames are not rectified: {exc}")
    size = (info.height, info.width, 3)
    stamps, checksums, shifts = [], [], []
    tracker = MotionTracker()
    staging = store.stage(group_path("videos", unit, group), group_attrs(unit, group, run_id), cfg.store)
    attrs = {
        "units": "sRGB 8-bit",
        "rectified": rect is not None,
        "calibration": unit.calibration.path if rect is not None and unit.calibration is not None else None,
    }
    per_shard = cfg.video.frames_per_shard(info.width * info.height * 3)
    with_depth = rect is not None and cfg.stereo.video_depth
    with reader, staging as staged, ThreadPoolExecutor(max_workers=2, thread_name_prefix="piv3etl-writer") as pool:
        left_stream = staged.stream(
            "frames",
            size,
            kind="frames",
            dims=FRAME_DIMS,
            writer=pool,
            frames_per_shard=per_shard,
            attributes={**attrs, "eye": "left"},
            in_flight=1,
        )
        right_stream = staged.stream(
            "right",
            size,
            kind="frames",
            dims=FRAME_DIMS,
            writer=pool,
            frames_per_shard=per_shard,
            attributes={**attrs, "eye": "right"},
            in_flight=1,
        )
        maps = {}
        if with_depth:
            for name, dtype, units in (
                ("depth", np.uint16, "mm, 0 = invalid (left view)"),
                ("confidence", np.uint8, "1 (best) … 100 (least trustworthy)"),
            ):
                maps[name] = staged.stream(
                    name,
                    size[:2],
                    kind=name,
                    dims=("t", "y", "x"),
                    writer=pool,
                    frames_per_shard=per_shard,
                    attributes={"units": units},
                    dtype=dtype,
                    in_flight=1,
                )
        valid, poses = [], []
        odometry = Odometry(rect.P1[:, :3]) if with_depth and rect is not None else None
        for frame in reader.frames():
            left, right = frame.left, frame.right
            if rect is not None:
                left, right = rectify_pair(left, right, rect)
            left_stream.append(left)
            right_stream.append(right)
            if rect is not None and odometry is not None:  # with_depth
                result = compute_depth(left, right, rect.focal_px, rect.baseline_mm, cfg.stereo)
                maps["depth"].append(result.depth_left)
                maps["confidence"].append(result.confidence)
                valid.append(float(np.mean(result.depth_left > 0)))
                poses.append(odometry.update(left, result.depth_left))
            stamps.append(frame.timestamp_ns)
            t = (frame.timestamp_ns - stamps[0]) / 1e9  # from integer ns: float seconds since 1970 lose µs
            checksums.append(f"{zlib.adler32(np.ascontiguousarray(left).data):08x}")  # no copy of the frame
            shifts.append(tracker.update(t, left))
        if left_stream.count == 0:
            rows["failures"].append(
                failure_row(
                    p.path,
                    p.sha256,
                    "decode_video",
                    reader.error or InputError(f"{p.path}: no frames decoded"),
                    unit.key,
                    run_id,
                )
            )
            staged.abort()
            return rows
        arrays = [left_stream.close(), right_stream.close(), *(m.close() for m in maps.values())]
        staged.commit()
    if reader.error is not None:
        rows["failures"].append(failure_row(p.path, p.sha256, "decode_video", reader.error, unit.key, run_id))
    pts = [(ns - stamps[0]) / 1e9 for ns in stamps]  # seconds from the first frame, like a container's pts
    recorded = _utc_naive(stamps[0]) if p.role == "zed_video" else None  # side-by-side files stamp from 0
    rows["videos"].append(
        video_row(
            unit,
            group,
            codec=info.codec,
            width=info.width,
            height=info.height,
            source_width=2 * info.width,
            source_height=info.height,
            rotation=0.0,
            fps=info.fps,
            duration_s=pts[-1] + 1 / info.fps if info.fps else pts[-1],
            frame_count=len(pts),
            has_audio=False,
            audio_codec=None,
            audio_rate=None,
            array=arrays[0].path,
            max_side=None,
            scale=None,
            decode_error=str(reader.error) if reader.error else None,
            decoder_warnings=warnings,
            recorded_at=recorded,
            recorded_at_source=p.format if recorded else None,
            run_id=run_id,
        )
    )
    rows["frames"] = frame_rows(
        unit, group, pts=pts, checksums=checksums, shifts=shifts, fps=info.fps, array=arrays[0].path, run_id=run_id
    )
    rows["arrays"] = array_rows(arrays, unit, run_id)
    if with_depth and rect is not None:
        valid_fraction = float(np.mean(valid))
        rows["depth"] = depth_rows(
            unit,
            group,
            index=None,
            source_left=p.path,
            source_right=p.path,
            calibration=calib,
            focal_px=rect.focal_px,
            baseline_mm=rect.baseline_mm,
            num_disparities=num_disparities_for(rect.focal_px, rect.baseline_mm, cfg.stereo),
            inputs_rectified=False,
            stereo=cfg.stereo,
            run_id=run_id,
            maps=[
                DepthMap("depth_left", arrays[2].path, valid_fraction),
                DepthMap("confidence", arrays[3].path, valid_fraction),
            ],
        )
        rows["cameras"] = camera_rows(
            unit,
            group,
            index=None,
            arrays={"left": arrays[0].path, "right": arrays[1].path},
            calibration=calib,
            width=size[1],
            height=size[0],
            run_id=run_id,
        )
        common = {"scene": group.scene, "camera": group.camera, "source_path": p.path}
        rows["poses"] = [
            {
                **common,
                "frame_index": i,
                "pts_s": t,
                "pose": pose.ravel().tolist(),
                "tracked": step is not None or i == 0,
                "matches": step.matches if step else None,
                "inliers": step.inliers if step else None,
                "reprojection_px": step.reprojection_px if step else None,
                "cache_key": unit.key,
                "run_id": run_id,
            }
            for i, (t, (pose, step)) in enumerate(zip(pts, poses))
        ]
    return rows


def _utc_naive(ns: int) -> datetime | None:
    """An SVO2 frame timestamp (ns since 1970, UTC) as a naive datetime, like the other recorders' clocks."""
    when = datetime(1970, 1, 1) + timedelta(microseconds=ns // 1000)
    return when if when.year >= 1971 else None
