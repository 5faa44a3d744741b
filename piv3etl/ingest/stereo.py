"""Ingest of one ZED stereo pair of stills: rectified left and right images, left and right depth (uint16 mm),
validity codes and confidence (1–100, 100 = least trustworthy), from the nearest calibration file."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from piv3etl.config import IngestConfig
from piv3etl.decode.image import decode_image
from piv3etl.decode.zed_calib import calibration_for_size, read_calibration
from piv3etl.derive.quality import flags_for, score_image
from piv3etl.derive.stereo import compute_depth, rectification, rectify_pair
from piv3etl.errors import CalibrationError, InputError
from piv3etl.ingest.rows import DepthMap, camera_rows, depth_rows, image_row
from piv3etl.ingest.units import IMAGE_DIMS, Group, Unit, array_rows, group_attrs, group_path, unit_key
from piv3etl.records import failure_row
from piv3etl.store.zarr_store import ArrayStore

Rows = dict[str, list[dict[str, Any]]]
STEREO_KINDS = {
    "image": "image",
    "right": "right",
    "depth_left": "depth",
    "depth_right": "depth",
    "confidence": "confidence",
    "validity_left": "validity",
    "validity_right": "validity",
}
STEREO_UNITS = {
    "image": "sRGB 8-bit, rectified left",
    "right": "sRGB 8-bit, rectified right",
    "depth_left": "mm, 0 = invalid",
    "depth_right": "mm, 0 = invalid",
    "confidence": "1 (best) … 100 (least trustworthy)",
    "validity_left": "0 valid, 1 no_match, 2 occluded, 3 too_near, 4 too_far",
    "validity_right": "0 valid, 1 no_match, 2 occluded, 3 too_near, 4 too_far",
}


def ingest_stereo(
    unit: Unit,
    group: Group,
    input_root: Path,
    store: ArrayStore,
    cfg: IngestConfig,
    run_id: str,
    *,
    ingest_single: Callable[..., Rows],
) -> Rows:
    """A ZED left/right pair: both images, left and right depth (uint16 mm), validity and confidence.

    Without a usable calibration the two images are still ingested, each on its own through ``ingest_single``
    (``ingest.images.ingest_unit``), and the missing depth is a failure row saying what to provide."""
    left_f, right_f, calib_f = unit.primary, unit.companion, unit.calibration
    if right_f is None:
        raise ValueError(f"{left_f.path}: a stereo unit without its right image")  # planning pairs them
    try:
        left, right = decode_image(input_root / left_f.path), decode_image(input_root / right_f.path)
        if calib_f is None:
            raise CalibrationError(
                f"{left_f.path}: no ZED calibration found for this stereo pair; put its "
                "calib.txt or SN<serial>.conf next to the capture (e.g. IMAGE_DATA/RAW/)"
            )
        if left.shape != right.shape:
            raise CalibrationError(
                f"{left_f.path} is {left.shape[1]}×{left.shape[0]} but {right_f.path} is "
                f"{right.shape[1]}×{right.shape[0]}: not a stereo pair"
            )
        calib = calibration_for_size(
            read_calibration(input_root / calib_f.path), left.shape[1], left.shape[0], calib_f.path
        )
        rect = rectification(calib)
        if not cfg.stereo.inputs_rectified:
            left, right = rectify_pair(left, right, rect)
        result = compute_depth(left, right, rect.focal_px, rect.baseline_mm, cfg.stereo)
    except InputError as exc:
        failed = failure_row(left_f.path, left_f.sha256, "depth", exc, unit.key, run_id)
        rows: dict[str, list[dict[str, Any]]] = {"images": [], "arrays": [], "failures": [failed]}
        for f in (left_f, right_f):  # lose nothing: each image on its own
            for table, got in ingest_single(
                Unit(f, None, unit_key(f, None, cfg), unit.time_txt_time), group, input_root, store, cfg, run_id
            ).items():
                rows.setdefault(table, []).extend(got)
        return rows
    scores = score_image(left, cfg.quality)
    arrays_in = {
        "image": left,
        "right": right,
        "depth_left": result.depth_left,
        "depth_right": result.depth_right,
        "confidence": result.confidence,
        "validity_left": result.validity_left,
        "validity_right": result.validity_right,
    }
    with store.stage(group_path("images", unit, group), group_attrs(unit, group, run_id), cfg.store) as staged:
        arrays = {
            name: staged.write(
                name,
                data,
                kind=STEREO_KINDS[name],
                dims=IMAGE_DIMS if data.ndim == 3 else ("y", "x"),
                attributes={"units": STEREO_UNITS[name]},
            )
            for name, data in arrays_in.items()
        }
        staged.commit()
    row = image_row(
        unit,
        group,
        height=left.shape[0],
        width=left.shape[1],
        scores=scores,
        flags=flags_for(scores, cfg.quality),
        arrays={"image": arrays["image"]},
        meta=None,
        develop=None,
        run_id=run_id,
        tolerance_s=cfg.time_tolerance_s,
        companion_ok=True,
    )
    row["companion_array"] = arrays["right"].path
    maps = []
    for name in ("depth_left", "depth_right", "confidence", "validity_left", "validity_right"):
        data = arrays_in[name]
        validity = (
            result.validity_left if name in ("depth_left", "confidence", "validity_left") else result.validity_right
        )
        median = float(np.median(data[data > 0])) if name.startswith("depth") and np.any(data > 0) else None
        maps.append(DepthMap(name, arrays[name].path, float(np.mean(validity == 0)), median))
    depth = depth_rows(
        unit,
        group,
        index=left_f.pair_index,
        source_left=left_f.path,
        source_right=right_f.path,
        calibration=calib,
        focal_px=rect.focal_px,
        baseline_mm=rect.baseline_mm,
        num_disparities=result.num_disparities,
        inputs_rectified=cfg.stereo.inputs_rectified,
        stereo=cfg.stereo,
        maps=maps,
        run_id=run_id,
    )
    cameras = camera_rows(
        unit,
        group,
        index=left_f.pair_index,
        arrays={"left": arrays["image"].path, "right": arrays["right"].path},
        calibration=calib,
        width=rect.size[0],
        height=rect.size[1],
        run_id=run_id,
    )
    return {
        "images": [row],
        "depth": depth,
        "cameras": cameras,
        "arrays": array_rows(arrays.values(), unit, run_id),
        "failures": [],
    }
