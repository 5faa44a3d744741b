"""Ingest of one MOV/MP4 video: decoded as a stream into a (T, H, W, 3) frames array, one row per video and per
frame. Frames decoded before any damage are kept (the damage is a failure row and ``videos.decode_error``)."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from piv3etl.config import IngestConfig
from piv3etl.decode.video import VideoInfo, VideoReader, output_size
from piv3etl.derive.align import MotionTracker
from piv3etl.errors import InputError
from piv3etl.ingest.rows import frame_rows, video_row
from piv3etl.ingest.units import Group, Unit, array_rows, group_attrs, group_path
from piv3etl.records import failure_row
from piv3etl.store.zarr_store import ArrayStore

FRAME_DIMS = ("t", "y", "x", "c")


def _expected_frames(info: VideoInfo) -> int | None:
    """From the container's duration and rate; the array is sized to it once (and corrected at the end)."""
    if info.duration_s and info.fps:
        return int(info.duration_s * info.fps) + 1
    return None


def ingest_video(
    unit: Unit, group: Group, input_root: Path, store: ArrayStore, cfg: IngestConfig, run_id: str
) -> dict[str, list[dict[str, Any]]]:
    """Decode, store and describe one video. Input problems become failure rows; store IO errors propagate."""
    p = unit.primary
    rows: dict[str, list[dict[str, Any]]] = {"videos": [], "frames": [], "arrays": [], "failures": []}
    try:
        reader = VideoReader(
            str(input_root / p.path),
            max_side=cfg.video.max_side,
            scale=cfg.video.scale,
            stall_timeout_s=cfg.video.stall_timeout_s,
        ).__enter__()
    except InputError as exc:
        rows["failures"].append(failure_row(p.path, p.sha256, "decode_video", exc, unit.key, run_id))
        return rows
    info = reader.info
    assert info is not None  # probed on entering
    reader.decoder_threads = cfg.video.threads_for(info.width, info.height)
    width, height = output_size(info, cfg.video.max_side, cfg.video.scale)
    pts, checksums, shifts = [], [], []
    tracker = MotionTracker()  # the set alignment's ego-motion cue, computed while the frame is at hand
    staging = store.stage(group_path("videos", unit, group), group_attrs(unit, group, run_id), cfg.store)
    with (
        reader,
        staging as staged,
        ThreadPoolExecutor(max_workers=2, thread_name_prefix="piv3etl-writer") as writer,
    ):  # 2 shards at once
        stream = staged.stream(
            "frames",
            (height, width, 3),
            kind="frames",
            dims=FRAME_DIMS,
            writer=writer,
            frames_per_shard=cfg.video.frames_per_shard(width * height * 3),
            attributes={"units": "sRGB 8-bit"},
            expected_frames=_expected_frames(info),
        )
        for frame in reader.frames(buffer=stream.slot):  # decoded straight into the shard buffer
            stream.append(frame.image)
            pts.append(frame.pts_s)
            checksums.append(frame.checksum)
            shifts.append(tracker.update(frame.pts_s, frame.image))
        if stream.count == 0:
            error = reader.error or InputError(f"{p.path}: no frames decoded")
            rows["failures"].append(failure_row(p.path, p.sha256, "decode_video", error, unit.key, run_id))
            staged.abort()  # nothing becomes visible
            return rows
        array = stream.close()
        staged.commit()
    if reader.error is not None:
        rows["failures"].append(failure_row(p.path, p.sha256, "decode_video", reader.error, unit.key, run_id))
    rows["videos"].append(
        video_row(
            unit,
            group,
            codec=info.codec,
            width=width,
            height=height,
            source_width=info.width,
            source_height=info.height,
            rotation=info.rotation,
            fps=info.fps,
            duration_s=info.duration_s,
            frame_count=len(pts),
            has_audio=info.has_audio,
            audio_codec=info.audio_codec,
            audio_rate=info.audio_rate,
            array=array.path,
            max_side=cfg.video.max_side,
            scale=cfg.video.scale,
            decode_error=str(reader.error) if reader.error else None,
            decoder_warnings=list(reader.warnings),
            recorded_at=info.creation_time,
            recorded_at_source="container" if info.creation_time else None,
            run_id=run_id,
        )
    )
    rows["frames"] = frame_rows(
        unit, group, pts=pts, checksums=checksums, shifts=shifts, fps=info.fps, array=array.path, run_id=run_id
    )
    rows["arrays"] = array_rows([array], unit, run_id)
    return rows
