"""One builder per manifest row that several ingest modules write: ``images``, ``videos``, ``frames``, ``depth``
and ``cameras``. Each takes the unit and group it describes plus typed keyword arguments, so every writer fills every
column the same way; ``tests/ingest/test_row_builders.py`` checks each against its JSON schema."""

from __future__ import annotations

import dataclasses
from datetime import datetime
from typing import Any

import numpy as np

from piv3etl.config import StereoConfig
from piv3etl.decode.raw import RawMeta
from piv3etl.derive.frame_timing import dropped_before, timing_flags
from piv3etl.derive.quality import FLAG_TIME_MISMATCH, QualityScores
from piv3etl.hashing import stable_json
from piv3etl.ingest.units import Group, Unit
from piv3etl.store.zarr_store import ArrayInfo


def capture_time(unit: Unit, tolerance_s: float) -> tuple[datetime | None, str, bool]:
    """(time, source, mismatch): EXIF first, else the nearest ``time.txt``; mismatch when both disagree."""
    exif = unit.primary.capture_time or (unit.companion.capture_time if unit.companion else None)
    listed = unit.time_txt_time
    if exif is not None:
        mismatch = listed is not None and abs((exif - listed).total_seconds()) > tolerance_s
        return exif, "exif", mismatch
    if listed is not None:
        return listed, "time_txt", False
    return None, "none", False


def image_row(
    unit: Unit,
    group: Group,
    *,
    height: int,
    width: int,
    scores: QualityScores,
    flags: list[str],
    arrays: dict[str, ArrayInfo],
    meta: RawMeta | None,
    develop: dict[str, Any] | None,
    run_id: str,
    tolerance_s: float,
    companion_ok: bool,
) -> dict[str, Any]:
    """The ``images`` row of a photo (raw + optional companion JPEG, a still, or a ZED pair's left image)."""
    when, source, mismatch = capture_time(unit, tolerance_s)
    if mismatch:
        flags = [*flags, FLAG_TIME_MISMATCH]
    p, c = unit.primary, unit.companion if companion_ok else None
    return {
        "scene": group.scene,
        "camera": group.camera,
        "pair_index": p.pair_index,
        "source_path": p.path,
        "source_sha256": p.sha256,
        "source_format": p.format,
        "array": arrays["image"].path,
        "height": int(height),
        "width": int(width),
        "capture_time": when,
        "capture_time_source": source,
        "capture_time_offset": p.exif_offset or (c.exif_offset if c else None),
        "time_txt_time": unit.time_txt_time,
        "flags": flags,
        "sharpness": scores.sharpness,
        "clipped_fraction": scores.clipped_fraction,
        "color_cast": scores.color_cast,
        "mean_luma": scores.mean_luma,
        "mosaic_array": arrays["mosaic"].path if "mosaic" in arrays else None,
        "linear16_array": arrays["linear16"].path if "linear16" in arrays else None,
        "companion_path": c.path if c else None,
        "companion_sha256": c.sha256 if c else None,
        "companion_array": arrays["jpeg"].path if "jpeg" in arrays else None,
        "make": p.make or (c.make if c else None),
        "model": p.model or (c.model if c else None),
        "orientation": p.orientation or (c.orientation if c else None),
        "raw_type": meta.raw_type if meta else None,
        "cfa_pattern": meta.cfa_pattern or None if meta else None,
        "black_levels": meta.black_levels if meta else None,
        "white_level": meta.white_level if meta else None,
        "camera_wb": meta.camera_wb if meta else None,
        "rgb_xyz_matrix": meta.rgb_xyz_matrix if meta else None,
        "color_matrix": meta.color_matrix if meta else None,
        "develop_params": stable_json(develop) if develop else None,
        "cache_key": unit.key,
        "run_id": run_id,
    }


def video_row(
    unit: Unit,
    group: Group,
    *,
    codec: str,
    width: int,
    height: int,
    source_width: int | None,
    source_height: int | None,
    rotation: float | None,
    fps: float | None,
    duration_s: float | None,
    frame_count: int,
    has_audio: bool,
    audio_codec: str | None,
    audio_rate: int | None,
    array: str,
    max_side: int | None,
    scale: float | None,
    decode_error: str | None,
    decoder_warnings: list[str],
    recorded_at: datetime | None,
    recorded_at_source: str | None,
    run_id: str,
) -> dict[str, Any]:
    """The ``videos`` row of a recording (MOV/MP4, or a ZED recording's left stream)."""
    p = unit.primary
    return {
        "scene": group.scene,
        "camera": group.camera,
        "source_path": p.path,
        "source_sha256": p.sha256,
        "codec": codec,
        "width": width,
        "height": height,
        "source_width": source_width,
        "source_height": source_height,
        "rotation": rotation,
        "fps": fps,
        "duration_s": duration_s,
        "frame_count": frame_count,
        "has_audio": has_audio,
        "audio_codec": audio_codec,
        "audio_rate": audio_rate,
        "array": array,
        "max_side": max_side,
        "scale": scale,
        "decode_error": decode_error,
        "decoder_warnings": list(decoder_warnings),
        "recorded_at": recorded_at,
        "recorded_at_source": recorded_at_source,
        "cache_key": unit.key,
        "run_id": run_id,
    }


def frame_rows(
    unit: Unit,
    group: Group,
    *,
    pts: list[float],
    checksums: list[str],
    shifts: list[tuple[float, float] | None],
    fps: float | None,
    array: str,
    run_id: str,
) -> list[dict[str, Any]]:
    """The ``frames`` rows of one recording: stamps, timing-fault flags, content checksums and the ego-motion cue.
    ``aligned_index`` is filled in by the set's alignment (``piv3etl.ingest.alignment``), which rewrites them."""
    flags, lost = timing_flags(pts, checksums, fps), dropped_before(pts, fps)
    common = {"scene": group.scene, "camera": group.camera, "source_path": unit.primary.path}
    return [
        {
            **common,
            "frame_index": i,
            "pts_s": t,
            "array": array,
            "array_index": i,
            "aligned_index": None,
            "flags": f,
            "dropped_before": d,
            "checksum": c,
            "motion_x": m[0] if m else None,
            "motion_y": m[1] if m else None,
            "cache_key": unit.key,
            "run_id": run_id,
        }
        for i, (t, f, d, c, m) in enumerate(zip(pts, flags, lost, checksums, shifts))
    ]


@dataclasses.dataclass(frozen=True)
class DepthMap:
    """One stored map of a stereo unit: ``kind`` (depth_left, confidence, ...), its array, and its figures."""

    kind: str
    array: str
    valid_fraction: float
    median_depth_mm: float | None = None


def depth_rows(
    unit: Unit,
    group: Group,
    *,
    index: str | None,
    source_left: str,
    source_right: str,
    calibration: Any,
    focal_px: float,
    baseline_mm: float,
    num_disparities: int,
    inputs_rectified: bool,
    stereo: StereoConfig,
    maps: list[DepthMap],
    run_id: str,
) -> list[dict[str, Any]]:
    """The ``depth`` rows of a ZED pair or recording: one per stored map, with the calibration it used
    (``calibration`` is the parsed ``ZedCalibration`` of the unit's calibration file)."""
    calib_file = unit.calibration
    if calib_file is None:
        raise ValueError("depth rows need the unit's calibration file")  # only units with one compute depth
    common = {
        "scene": group.scene,
        "camera": group.camera,
        "index": index,
        "source_left": source_left,
        "source_right": source_right,
        "calibration_path": calib_file.path,
        "calibration_sha256": calib_file.sha256,
        "calibration": stable_json(calibration.to_dict()),
        "resolution": calibration.resolution,
        "focal_px": focal_px,
        "baseline_mm": baseline_mm,
        "num_disparities": num_disparities,
        "inputs_rectified": inputs_rectified,
        "stereo_params": stable_json(dataclasses.asdict(stereo)),
        "cache_key": unit.key,
        "run_id": run_id,
    }
    return [
        {
            **common,
            "kind": m.kind,
            "array": m.array,
            "valid_fraction": m.valid_fraction,
            "median_depth_mm": m.median_depth_mm,
        }
        for m in maps
    ]


def camera_rows(
    unit: Unit,
    group: Group,
    *,
    index: str | None,
    arrays: dict[str, str],
    calibration: Any,
    width: int,
    height: int,
    run_id: str,
) -> list[dict[str, Any]]:
    """The ``cameras`` rows of a ZED pair or recording: each rectified eye's model at the stored size (``arrays``:
    eye → its image or frames array), so readers need no calibration code."""
    from piv3etl.derive.stereo import rectification, rectified_cameras

    calib_file = unit.calibration
    if calib_file is None:
        raise ValueError("camera rows need the unit's calibration file")
    rect = rectification(calibration)
    K_left, K_right, right_centre = rectified_cameras(calibration, width=width, height=height)
    eyes = {"left": (K_left, np.zeros(3), rect.R1), "right": (K_right, right_centre, rect.R2)}
    return [
        {
            "scene": group.scene,
            "camera": group.camera,
            "index": index,
            "eye": eye,
            "array": arrays[eye],
            "width": int(width),
            "height": int(height),
            "K": [float(v) for v in K.ravel()],
            "fx": float(K[0, 0]),
            "fy": float(K[1, 1]),
            "cx": float(K[0, 2]),
            "cy": float(K[1, 2]),
            "baseline_mm": float(rect.baseline_mm),
            "centre_mm": [float(v) for v in centre],
            "rectifying_rotation": [float(v) for v in R.ravel()],
            "calibration_path": calib_file.path,
            "resolution": calibration.resolution,
            "cache_key": unit.key,
            "run_id": run_id,
        }
        for eye, (K, centre, R) in eyes.items()
        if eye in arrays
    ]
