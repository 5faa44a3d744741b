"""What to do for a capture, and doing it for one scene×camera group.

``plan_run`` discovers the inputs, pairs raws with their JPEG companions, computes each unit's cache key and drops
the units the store already holds (or that failed before with the same content and parameters). ``ingest_group``
does the work for one group — decode, score, write arrays, stage manifest rows — and is what an orchestrator runs
per task. ``finish_run`` commits the rows. Nothing here knows about Prefect or Dask.
"""

from __future__ import annotations

import dataclasses
import logging
import re
import socket
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path, PurePosixPath
from typing import Any, Callable

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from piv3etl import PIPELINE_VERSION, __version__
from piv3etl.config import IngestConfig
from piv3etl.decode.image import decode_image
from piv3etl.decode.raw import RawMeta, RawReader
from piv3etl.decode.timestamps import lookup_time, parse_time_txt
from piv3etl.decode.svo2 import is_side_by_side
from piv3etl.decode.video import probe as probe_video
from piv3etl.decode.video import read_audio
from piv3etl.decode.zed_calib import CalibrationError, calibration_for_size, read_calibration
from piv3etl.derive.quality import FLAG_TIME_MISMATCH, QualityScores, flags_for, score_image
from piv3etl.derive.stereo import compute_depth, rectification, rectify_pair
from piv3etl.discover import InputFile, discover
from piv3etl.errors import InputError, UnsupportedFormatError
from piv3etl.hashing import stable_json
from piv3etl.records import (Group, Unit, array_rows, failure_row, group_attrs, group_path, new_run_id,
                              safe_name, unit_key, utcnow)
from piv3etl.store.manifest import Manifests
from piv3etl.store.session import StoreSession
from piv3etl.store.zarr_store import ArrayInfo, ArrayStore
from piv3etl.video_align import AUDIO_RATE_HZ, align_set, alignment_key
from piv3etl.video_ingest import ingest_video
from piv3etl.zed_ingest import ingest_zed_video

log = logging.getLogger(__name__)

@dataclass
class RunPlan:
    run_id: str
    input_root: str
    store_root: str
    config: IngestConfig
    inputs: list[InputFile]
    groups: list[Group]
    new_input_rows: list[dict[str, Any]] = field(default_factory=list)
    failure_rows: list[dict[str, Any]] = field(default_factory=list)
    skipped_done: int = 0
    skipped_failed: int = 0
    started_at: datetime = field(default_factory=utcnow)
    discover_seconds: float = 0.0
    # Video sets whose alignment is missing or stale: {"scene", "video_keys", "key"}.
    align_jobs: list[dict[str, Any]] = field(default_factory=list)
    # Rows of calibration files seen for the first time.
    calibration_rows: list[dict[str, Any]] = field(default_factory=list)


def _pair_units(files: list[InputFile]) -> list[tuple[InputFile, InputFile | None]]:
    """Match each raw with the JPEG of the same stem (else the same pairing index); the rest stand alone."""
    raws = [f for f in files if f.role == "raw"]
    others = [f for f in files if f.role in ("jpeg", "png")]
    used: set[str] = set()
    pairs: list[tuple[InputFile, InputFile | None]] = []
    for raw in raws:
        stem = PurePosixPath(raw.path).stem.lower()
        match = next((j for j in others if j.path not in used and j.role == "jpeg"
                      and PurePosixPath(j.path).stem.lower() == stem), None)
        if match is None and raw.pair_index:
            match = next((j for j in others if j.path not in used and j.role == "jpeg"
                          and j.pair_index == raw.pair_index), None)
        if match is not None:
            used.add(match.path)
        pairs.append((raw, match))
    pairs.extend((j, None) for j in others if j.path not in used)
    return pairs


def _stereo_side(path: str) -> str | None:
    """"left"/"right" from the nearest folder or file-name token that says so (ZED_left_000001.png, color/right/…)."""
    parts = PurePosixPath(path).parts
    for part in reversed([PurePosixPath(parts[-1]).stem, *parts[:-1]]):
        tokens = set(re.split(r"[_\-\s.]+", part.lower()))
        for side in ("left", "right"):
            if side in tokens:
                return side
    return None


def _stereo_pairs(files: list[InputFile]) -> tuple[list[tuple[InputFile, InputFile]], list[InputFile]]:
    """ZED stills → (left, right) pairs by pairing index; the rest (no side, no partner) stay single images."""
    sides: dict[tuple[str, str], InputFile] = {}
    rest = []
    for f in files:
        side = _stereo_side(f.path) if f.role in ("png", "jpeg") and f.pair_index else None
        if side is None or (f.pair_index, side) in sides:
            rest.append(f)
        else:
            sides[(f.pair_index, side)] = f
    pairs = []
    for (index, side), f in sorted(sides.items()):
        if side == "left" and (index, "right") in sides:
            pairs.append((f, sides[(index, "right")]))
        elif (index, "left" if side == "right" else "right") not in sides:
            rest.append(f)
    return pairs, rest


def _calibration_for(f: InputFile, calibrations: list[InputFile]) -> InputFile | None:
    """The calibration file sharing the longest folder prefix with ``f`` (ties: the shallower, then by name)."""
    parent = PurePosixPath(f.path).parent.parts

    def shared(c: InputFile) -> int:
        n = 0
        for a, b in zip(parent, PurePosixPath(c.path).parent.parts):
            if a != b:
                break
            n += 1
        return n

    best = sorted(calibrations, key=lambda c: (-shared(c), len(PurePosixPath(c.path).parts), c.path))
    return best[0] if best else None


def calibration_rows(f: InputFile, root: Path, run_id: str) -> list[dict[str, Any]]:
    """One ``calibration`` row per resolution of a calib.txt / SN<serial>.conf (raises ``InputError``)."""
    rows = []
    for calib in read_calibration(root / f.path).values():
        rect = rectification(calib)
        eye = lambda e: [e.fx, e.fy, e.cx, e.cy, e.k1, e.k2, e.p1, e.p2, e.k3]  # noqa: E731
        rows.append({"path": f.path, "sha256": f.sha256, "resolution": calib.resolution, "width": calib.width,
                     "height": calib.height, "left": eye(calib.left), "right": eye(calib.right),
                     "baseline_mm": calib.baseline_mm, "translation_mm": calib.T.tolist(),
                     "rotation_rodrigues": list(calib.rotation), "rectified_focal_px": rect.focal_px,
                     "rectified_baseline_mm": rect.baseline_mm, "run_id": run_id})
    return rows


def _time_tables(inputs: list[InputFile], root: Path, run_id: str) -> tuple[dict[str, dict], list[dict[str, Any]]]:
    """Parse every time.txt; returns ({directory: entries}, failure rows for unparseable ones)."""
    tables: dict[str, dict] = {}
    failures = []
    for f in inputs:
        if f.role != "time" or f.status != "ok":
            continue
        try:
            tables[str(PurePosixPath(f.path).parent)] = parse_time_txt(
                (root / f.path).read_text(errors="replace"), where=f.path)
        except InputError as exc:
            failures.append(failure_row(f.path, f.sha256, "inspect", exc, None, run_id))
    return tables, failures


def _time_for(f: InputFile, tables: dict[str, dict]) -> datetime | None:
    """The entry of the nearest time.txt whose folder contains the file."""
    parent = PurePosixPath(f.path).parent
    for folder in [parent, *parent.parents]:
        entries = tables.get(str(folder))
        if entries:
            found = lookup_time(entries, f.camera, f.pair_index)
            if found:
                return found
    return None


def group_failure_rows(group: Group, exc: BaseException, run_id: str) -> list[dict[str, Any]]:
    """Failure rows for every unit of a group whose task failed outright (e.g. its worker process died inside a
    decoder). No cache key: the next run retries them."""
    reason = f"{type(exc).__name__}: {exc}".strip()[:500]
    rows = []
    for unit in group.units:
        stage = {"raw": "decode_raw", "video": "decode_video", "zed_video": "decode_video"}.get(unit.primary.role,
                                                                                             "decode_image")
        message = (f"{unit.primary.path}: the task ingesting group {group.name} failed ({reason}); nothing of "
                   "this group was committed and the next run retries it")
        rows.append({**failure_row(unit.primary.path, unit.primary.sha256, stage, exc, None, run_id),
                     "message": message})
    return rows


def input_row(f: InputFile, run_id: str) -> dict[str, Any]:
    keep = ("path", "sha256", "size_bytes", "mtime_ns", "format", "camera", "camera_source", "scene", "pair_index",
            "role", "make", "model", "capture_time", "status")
    row = {k: getattr(f, k) for k in keep}
    row["run_id"] = run_id
    return row


def plan_run(input_root: str | Path, store_root: str | Path, cfg: IngestConfig, *, run_id: str | None = None,
             on_file: Callable[[InputFile], None] | None = None) -> RunPlan:
    """Discover inputs and decide which units need work (see module doc)."""
    root = Path(input_root).resolve()
    store_root = Path(store_root).resolve()
    run_id = run_id or new_run_id()
    manifests = Manifests(store_root / "manifests")
    previous = manifests.read("inputs", columns=["path", "sha256", "size_bytes", "mtime_ns"]).to_pylist()
    known = {r["path"]: (r["size_bytes"], r["mtime_ns"], r["sha256"]) for r in previous if r["mtime_ns"] is not None}
    seen_inputs = {(r["path"], r["sha256"]) for r in previous}
    started_at, clock = utcnow(), time.perf_counter()
    inputs = discover(root, exclude=[store_root], known=known,
                      max_pixels=int(cfg.raw.max_megapixels * 1e6), on_file=on_file)

    done = set(manifests.read("images", columns=["cache_key"]).column("cache_key").to_pylist())
    done |= set(manifests.read("videos", columns=["cache_key"]).column("cache_key").to_pylist())
    old_failures = manifests.read("failures", columns=["path", "sha256", "stage", "cache_key"]).to_pylist()
    failed_keys = {r["cache_key"] for r in old_failures if r["cache_key"]}
    failed_inspect = {(r["path"], r["sha256"]) for r in old_failures if r["stage"] == "inspect"}

    tables, time_failures = _time_tables(inputs, root, run_id)
    unreadable_times = {r["path"] for r in time_failures}
    inputs = [dataclasses.replace(f, status="failed") if f.path in unreadable_times else f for f in inputs]
    plan = RunPlan(run_id=run_id, input_root=str(root), store_root=str(store_root), config=cfg,
                   inputs=inputs, groups=[], started_at=started_at, discover_seconds=time.perf_counter() - clock)
    plan.new_input_rows = [input_row(f, run_id) for f in inputs if (f.path, f.sha256) not in seen_inputs]
    for f in inputs:
        if f.status == "failed" and f.error_type and (f.path, f.sha256) not in failed_inspect:
            plan.failure_rows.append({
                "path": f.path, "sha256": f.sha256, "stage": "inspect", "error_type": f.error_type,
                "message": f.error_message, "cache_key": None, "run_id": run_id, "failed_at": utcnow()})
    plan.failure_rows.extend(r for r in time_failures if (r["path"], r["sha256"]) not in failed_inspect)

    by_group: dict[tuple[str, str], list[InputFile]] = {}
    for f in inputs:
        if f.status == "ok" and f.role in ("raw", "jpeg", "png", "video", "zed_video"):
            by_group.setdefault((f.scene, f.camera), []).append(f)
    videos_by_scene: dict[str, list[str]] = {}
    calibrations = [f for f in inputs if f.role == "calibration" and f.status == "ok"]
    for (scene, camera), files in sorted(by_group.items()):
        units = []
        stills = [f for f in files if f.role not in ("video", "zed_video")]
        videos = [(f, None) for f in files if f.role in ("video", "zed_video")]
        stereo: list[tuple[InputFile, InputFile]] = []
        if camera == "zed":
            stereo, stills = _stereo_pairs(stills)
        for left, right in stereo:
            calib = _calibration_for(left, calibrations)
            key = unit_key(left, right, cfg, calibration=calib, stereo=True)
            if key in done:
                plan.skipped_done += 1
            elif key in failed_keys and not cfg.retry_failed:
                plan.skipped_failed += 1
            else:
                units.append(Unit(left, right, key, _time_for(left, tables), stereo=True, calibration=calib))
        for primary, companion in _pair_units(stills) + videos:
            # ZED videos: SVO/SVO2, or MP4/MOV that may be left|right side by side (decided by size at ingest)
            zed_recording = primary.role == "zed_video" or (primary.role == "video" and camera == "zed")
            calib = _calibration_for(primary, calibrations) if zed_recording else None
            # A ZED recording's rectification and depth depend on its calibration and the stereo parameters.
            key = unit_key(primary, companion, cfg, calibration=calib, stereo=zed_recording)
            if primary.role in ("video", "zed_video"):
                videos_by_scene.setdefault(scene, []).append(key)
            if key in done:
                plan.skipped_done += 1
                continue
            if key in failed_keys and not cfg.retry_failed:
                plan.skipped_failed += 1
                continue
            units.append(Unit(primary, companion, key, _time_for(primary, tables), calibration=calib,
                              stereo=zed_recording and primary.role == "video"))
        if units:
            plan.groups.append(Group(scene=scene, camera=camera, units=tuple(units)))
    known = {(r["path"], r["sha256"]) for r in manifests.read("calibration", columns=["path", "sha256"]).to_pylist()}
    for f in calibrations:
        if (f.path, f.sha256) in known or (f.path, f.sha256) in failed_inspect:
            continue
        try:
            plan.calibration_rows.extend(calibration_rows(f, root, run_id))
        except InputError as exc:  # e.g. a .conf missing a key: named in the message
            plan.failure_rows.append(failure_row(f.path, f.sha256, "inspect", exc, None, run_id))
    aligned = set(manifests.read("alignment", columns=["alignment_key"]).column("alignment_key").to_pylist())
    for scene, keys in sorted(videos_by_scene.items()):
        key = alignment_key(scene, keys, cfg.align)
        if key not in aligned:
            plan.align_jobs.append({"scene": scene, "video_keys": sorted(keys), "key": key})
    return plan


# -- doing the work for one group --------------------------------------------------------------------------------


def _capture_time(unit: Unit, tolerance_s: float) -> tuple[datetime | None, str, bool]:
    exif = unit.primary.capture_time or (unit.companion.capture_time if unit.companion else None)
    listed = unit.time_txt_time
    if exif is not None:
        mismatch = listed is not None and abs((exif - listed).total_seconds()) > tolerance_s
        return exif, "exif", mismatch
    if listed is not None:
        return listed, "time_txt", False
    return None, "none", False


def _image_row(unit: Unit, group: Group, image: np.ndarray, scores: QualityScores, flags: list[str],
               arrays: dict[str, ArrayInfo], meta: RawMeta | None, develop: dict[str, Any] | None, run_id: str,
               tolerance_s: float,
               companion_ok: bool) -> dict[str, Any]:
    when, source, mismatch = _capture_time(unit, tolerance_s)
    if mismatch:
        flags = [*flags, FLAG_TIME_MISMATCH]
    p, c = unit.primary, unit.companion if companion_ok else None
    return {
        "scene": group.scene, "camera": group.camera, "pair_index": p.pair_index, "source_path": p.path,
        "source_sha256": p.sha256, "source_format": p.format, "array": arrays["image"].path,
        "height": int(image.shape[0]), "width": int(image.shape[1]),
        "capture_time": when, "capture_time_source": source,
        "capture_time_offset": p.exif_offset or (c.exif_offset if c else None), "time_txt_time": unit.time_txt_time,
        "flags": flags, "sharpness": scores.sharpness, "clipped_fraction": scores.clipped_fraction,
        "color_cast": scores.color_cast, "mean_luma": scores.mean_luma,
        "mosaic_array": arrays["mosaic"].path if "mosaic" in arrays else None,
        "linear16_array": arrays["linear16"].path if "linear16" in arrays else None,
        "companion_path": c.path if c else None, "companion_sha256": c.sha256 if c else None,
        "companion_array": arrays["jpeg"].path if "jpeg" in arrays else None,
        "make": p.make or (c.make if c else None), "model": p.model or (c.model if c else None),
        "orientation": p.orientation or (c.orientation if c else None),
        "raw_type": meta.raw_type if meta else None, "cfa_pattern": meta.cfa_pattern or None if meta else None,
        "black_levels": meta.black_levels if meta else None, "white_level": meta.white_level if meta else None,
        "camera_wb": meta.camera_wb if meta else None, "rgb_xyz_matrix": meta.rgb_xyz_matrix if meta else None,
        "color_matrix": meta.color_matrix if meta else None,
        "develop_params": stable_json(develop) if develop else None,
        "cache_key": unit.key, "run_id": run_id,
    }


_RGB = ("y", "x", "c")
STEREO_KINDS = {"image": "image", "right": "right", "depth_left": "depth", "depth_right": "depth",
                "confidence": "confidence", "validity_left": "validity", "validity_right": "validity"}
STEREO_UNITS = {"image": "sRGB 8-bit, rectified left", "right": "sRGB 8-bit, rectified right",
                "depth_left": "mm, 0 = invalid", "depth_right": "mm, 0 = invalid",
                "confidence": "1 (best) … 100 (least trustworthy)",
                "validity_left": "0 valid, 1 no_match, 2 occluded, 3 too_near, 4 too_far",
                "validity_right": "0 valid, 1 no_match, 2 occluded, 3 too_near, 4 too_far"}


def _ingest_raw(unit: Unit, group: Group, input_root: Path, store: ArrayStore, cfg: IngestConfig,
                run_id: str) -> dict[str, list[dict[str, Any]]]:
    """Raw (+ companion). Array writes run on a writer thread, overlapping LibRaw's development (which releases
    the GIL) and the scoring, so storage costs little wall time. Raises ``InputError`` if the raw is unusable."""
    p, c = unit.primary, unit.companion
    failures: list[dict[str, Any]] = []
    with RawReader(input_root / p.path, cfg.raw) as reader, \
            store.stage(group_path("images", unit, group), group_attrs(unit, group, run_id), cfg.store) as staged, \
            ThreadPoolExecutor(max_workers=1, thread_name_prefix="piv3etl-writer") as writer:
        mosaic, meta = reader.mosaic, reader.meta
        writes = {"mosaic": writer.submit(staged.write, "mosaic", mosaic, kind="mosaic",
                                          dims=("y", "x") if mosaic.ndim == 2 else _RGB,
                                          attributes={"units": "sensor DN"})}
        image = reader.develop()
        writes["image"] = writer.submit(staged.write, "image", image, kind="image", dims=_RGB,
                                        attributes={"units": "sRGB 8-bit"})
        if cfg.raw.linear16:
            writes["linear16"] = writer.submit(staged.write, "linear16", reader.develop_linear(), kind="linear16",
                                               dims=_RGB, attributes={"units": "linear 16-bit"})
        companion_ok = False
        if c is not None:
            try:
                jpeg = decode_image(input_root / c.path)
                writes["jpeg"] = writer.submit(staged.write, "jpeg", jpeg, kind="jpeg", dims=_RGB,
                                               attributes={"units": "sRGB 8-bit"})
                companion_ok = True
            except InputError as exc:
                failures.append(failure_row(c.path, c.sha256, "decode_image", exc, None, run_id))
        scores = score_image(image, cfg.quality, mosaic=mosaic if mosaic.ndim == 2 else None,
                             white_level=meta.white_level)
        arrays = {name: future.result() for name, future in writes.items()}
        staged.commit()
        develop = reader.params
    row = _image_row(unit, group, image, scores, flags_for(scores, cfg.quality), arrays, meta, develop, run_id,
                     cfg.time_tolerance_s, companion_ok=companion_ok)
    return {"images": [row], "arrays": array_rows(arrays.values(), unit, run_id), "failures": failures}


def _ingest_still(unit: Unit, group: Group, input_root: Path, store: ArrayStore, cfg: IngestConfig,
                  run_id: str) -> dict[str, list[dict[str, Any]]]:
    """A JPEG or PNG on its own. Raises ``InputError`` if it cannot be decoded."""
    image = decode_image(input_root / unit.primary.path)
    if image.ndim != 3 or image.dtype != np.uint8:
        raise UnsupportedFormatError(f"{unit.primary.path}: {image.dtype} image of shape {image.shape}; only 8-bit "
                                     "RGB stills are ingested as images (16-bit/grey PNGs are depth or masks)")
    scores = score_image(image, cfg.quality)
    with store.stage(group_path("images", unit, group), group_attrs(unit, group, run_id), cfg.store) as staged:
        arrays = {"image": staged.write("image", image, kind="image", dims=_RGB, attributes={"units": "sRGB 8-bit"})}
        staged.commit()
    row = _image_row(unit, group, image, scores, flags_for(scores, cfg.quality), arrays, None, None, run_id,
                     cfg.time_tolerance_s, companion_ok=False)
    return {"images": [row], "arrays": array_rows(arrays.values(), unit, run_id), "failures": []}


def _side_by_side(path: Path) -> bool:
    try:
        info = probe_video(path)
    except InputError:
        return False  # the plain video path reports the problem
    return is_side_by_side(info.width, info.height)


def ingest_unit(unit: Unit, group: Group, input_root: Path, store: ArrayStore, cfg: IngestConfig,
                run_id: str) -> dict[str, list[dict[str, Any]]]:
    """Decode, score and store one unit. Input problems become failure rows; store IO errors propagate."""
    p, c = unit.primary, unit.companion
    if p.role == "zed_video" or (p.role == "video" and unit.stereo and _side_by_side(input_root / p.path)):
        return ingest_zed_video(unit, group, input_root, store, cfg, run_id)
    if p.role == "video":
        return ingest_video(unit, group, input_root, store, cfg, run_id)
    if unit.stereo:
        return ingest_stereo(unit, group, input_root, store, cfg, run_id)
    if p.role != "raw":
        try:
            return _ingest_still(unit, group, input_root, store, cfg, run_id)
        except InputError as exc:
            return {"images": [], "arrays": [], "failures": [
                failure_row(p.path, p.sha256, "decode_image", exc, unit.key, run_id)]}
    try:
        return _ingest_raw(unit, group, input_root, store, cfg, run_id)
    except InputError as exc:
        failed = failure_row(p.path, p.sha256, "decode_raw", exc, unit.key, run_id)
    if c is None:
        return {"images": [], "arrays": [], "failures": [failed]}
    # Lose nothing: the companion JPEG still becomes an image of its own.
    alone = Unit(c, None, unit_key(c, None, cfg), unit.time_txt_time)
    rows = ingest_unit(alone, group, input_root, store, cfg, run_id)
    rows["failures"].insert(0, failed)
    return rows


def ingest_stereo(unit: Unit, group: Group, input_root: Path, store: ArrayStore, cfg: IngestConfig,
                  run_id: str) -> dict[str, list[dict[str, Any]]]:
    """A ZED left/right pair: both images, left and right depth (uint16 mm), validity and confidence.

    Without a usable calibration the two images are still ingested, each on its own, and the missing depth is a
    failure row saying what to provide."""
    left_f, right_f, calib_f = unit.primary, unit.companion, unit.calibration
    try:
        left, right = decode_image(input_root / left_f.path), decode_image(input_root / right_f.path)
        if calib_f is None:
            raise CalibrationError(f"{left_f.path}: no ZED calibration found for this stereo pair; put its "
                                   "calib.txt or SN<serial>.conf next to the capture (e.g. IMAGE_DATA/RAW/)")
        if left.shape != right.shape:
            raise CalibrationError(f"{left_f.path} is {left.shape[1]}×{left.shape[0]} but {right_f.path} is "
                                   f"{right.shape[1]}×{right.shape[0]}: not a stereo pair")
        calib = calibration_for_size(read_calibration(input_root / calib_f.path), left.shape[1], left.shape[0],
                                     calib_f.path)
        rect = rectification(calib)
        if not cfg.stereo.inputs_rectified:
            left, right = rectify_pair(left, right, rect)
        result = compute_depth(left, right, rect.focal_px, rect.baseline_mm, cfg.stereo)
    except InputError as exc:
        failed = failure_row(left_f.path, left_f.sha256, "depth", exc, unit.key, run_id)
        rows: dict[str, list[dict[str, Any]]] = {"images": [], "arrays": [], "failures": [failed]}
        for f in (left_f, right_f):  # lose nothing: each image on its own
            for table, got in ingest_unit(Unit(f, None, unit_key(f, None, cfg), unit.time_txt_time), group,
                                          input_root, store, cfg, run_id).items():
                rows.setdefault(table, []).extend(got)
        return rows
    scores = score_image(left, cfg.quality)
    arrays_in = {"image": left, "right": right, "depth_left": result.depth_left, "depth_right": result.depth_right,
                 "confidence": result.confidence, "validity_left": result.validity_left,
                 "validity_right": result.validity_right}
    with store.stage(group_path("images", unit, group), group_attrs(unit, group, run_id), cfg.store) as staged:
        arrays = {name: staged.write(name, data, kind=STEREO_KINDS[name], dims=_RGB if data.ndim == 3 else ("y", "x"),
                                     attributes={"units": STEREO_UNITS[name]})
                  for name, data in arrays_in.items()}
        staged.commit()
    row = _image_row(unit, group, left, scores, flags_for(scores, cfg.quality), {"image": arrays["image"]}, None,
                     None, run_id, cfg.time_tolerance_s, companion_ok=True)
    row["companion_array"] = arrays["right"].path
    common = {"scene": group.scene, "camera": group.camera, "index": left_f.pair_index, "source_left": left_f.path,
              "source_right": right_f.path, "calibration_path": calib_f.path, "calibration_sha256": calib_f.sha256,
              "calibration": stable_json(calib.to_dict()),
              "resolution": calib.resolution, "focal_px": rect.focal_px, "baseline_mm": rect.baseline_mm,
              "num_disparities": result.num_disparities, "inputs_rectified": cfg.stereo.inputs_rectified,
              "stereo_params": stable_json(dataclasses.asdict(cfg.stereo)), "cache_key": unit.key, "run_id": run_id}
    depth_rows = []
    for name in ("depth_left", "depth_right", "confidence", "validity_left", "validity_right"):
        data = arrays_in[name]
        validity = result.validity_left if name in ("depth_left", "confidence", "validity_left") else \
            result.validity_right
        depth_rows.append({**common, "kind": name, "array": arrays[name].path,
                           "valid_fraction": float(np.mean(validity == 0)),
                           "median_depth_mm": float(np.median(data[data > 0])) if name.startswith("depth") and
                           np.any(data > 0) else None})
    return {"images": [row], "depth": depth_rows, "arrays": array_rows(arrays.values(), unit, run_id),
            "failures": []}


def ingest_group(group: Group, input_root: str | Path, store_root: str | Path, cfg: IngestConfig,
                 run_id: str) -> dict[str, int]:
    """Ingest every unit of a group, then stage its manifest rows. Returns counts."""
    input_root = Path(input_root)
    store = ArrayStore(store_root)
    manifests = Manifests(Path(store_root) / "manifests")
    rows: dict[str, list[dict[str, Any]]] = {"images": [], "videos": [], "frames": [], "depth": [], "poses": [],
                                             "arrays": [], "failures": []}
    started = time.perf_counter()
    for unit in group.units:
        for table, got in ingest_unit(unit, group, input_root, store, cfg, run_id).items():
            rows[table].extend(got)
    manifests.stage_unit(run_id, group.name, rows)
    return {"units": len(group.units), "images": len(rows["images"]), "videos": len(rows["videos"]),
            "depth_maps": sum(r["kind"].startswith("depth") for r in rows["depth"]),
            "frames": len(rows["frames"]), "failures": len(rows["failures"]), "arrays": len(rows["arrays"]),
            "seconds": time.perf_counter() - started}


def _rows_for(manifests: Manifests, run_id: str, table: str, keys: set[str]) -> tuple[list[dict], dict[str, str]]:
    """Rows of ``table`` with ``cache_key`` in ``keys``: this run's pending rows, else committed ones.
    Also returns cache_key → pending unit for the pending rows."""
    pending = manifests.read_pending(run_id, table)
    pending = pending.filter(pc.is_in(pending.column("cache_key"), value_set=pa.array(sorted(keys), pa.string())))
    units = dict(zip(pending.column("cache_key").to_pylist(), pending.column("_unit").to_pylist()))
    committed = manifests.read(table)
    missing = sorted(keys - set(units))
    committed = committed.filter(pc.is_in(committed.column("cache_key"), value_set=pa.array(missing, pa.string())))
    return pending.drop_columns(["_unit"]).to_pylist() + committed.to_pylist(), units


def align_scene(job: dict[str, Any], input_root: str | Path, store_root: str | Path, cfg: IngestConfig,
                run_id: str) -> dict[str, Any]:
    """Align the videos of one set (``plan.align_jobs`` entry) and stage its alignment and frames rows.

    Runs after the set's videos were ingested; their frames rows (pending in this run, or committed before)
    are rewritten with ``aligned_index`` and replace the earlier ones.
    """
    started = time.perf_counter()
    manifests = Manifests(Path(store_root) / "manifests")
    keys = set(job["video_keys"])
    videos, _ = _rows_for(manifests, run_id, "videos", keys)
    frames_rows, frame_units = _rows_for(manifests, run_id, "frames", keys)
    counts = {"scene": job["scene"], "videos": len(videos), "ok": 0, "not_ok": 0, "seconds": 0.0}
    if not videos:  # every video of the set failed to decode: the failures table says why
        return counts
    frames: dict[str, list[dict[str, Any]]] = {v["cache_key"]: [] for v in videos}
    for row in frames_rows:
        frames[row["cache_key"]].append(row)
    for rows in frames.values():
        rows.sort(key=lambda r: r["frame_index"])

    def audio(video: dict[str, Any]) -> np.ndarray:
        path = Path(input_root) / video["source_path"]
        if not path.exists():
            raise InputError(f"{video['source_path']}: source no longer under the input root")
        return read_audio(path, rate=AUDIO_RATE_HZ)

    rows, new_frames = align_set(job["scene"], videos, frames, cfg.align, job["key"], run_id, audio)
    supersedes: dict[str, list[str]] = {unit: ["frames"] for unit in sorted(set(frame_units.values()))}
    manifests.stage_unit(run_id, f"align-{safe_name(job['scene'])}",
                         {"alignment": rows, "frames": [f for fs in new_frames.values() for f in fs]},
                         supersedes=supersedes)
    counts.update(ok=sum(r["status"] == "ok" for r in rows), not_ok=sum(r["status"] != "ok" for r in rows),
                  seconds=time.perf_counter() - started)
    return counts


def finish_run(plan: RunPlan, group_counts: list[dict[str, int]], *, workers: int | None,
               dask_address: str | None, extra_failures: list[dict[str, Any]] | None = None,
               align_counts: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    """Commit all rows of the run (pending group rows + inputs + discovery failures + the runs row).

    ``extra_failures`` are rows for groups whose task failed outright (``group_failure_rows``);
    ``align_counts`` the results of ``align_scene``.
    """
    align_counts = align_counts or []
    extra_failures = extra_failures or []
    store = ArrayStore(plan.store_root)
    manifests = Manifests(Path(plan.store_root) / "manifests")
    failed_now = sum(c["failures"] for c in group_counts) + len(plan.failure_rows) + len(extra_failures)
    failed_inputs = sum(1 for f in plan.inputs if f.status == "failed")
    finished = utcnow()
    counts = {
        "inputs": len(plan.inputs), "new_inputs": len(plan.new_input_rows),
        "ignored_inputs": sum(1 for f in plan.inputs if f.status == "ignored"),
        "groups": len(plan.groups), "units": sum(len(g.units) for g in plan.groups),
        "images_written": sum(c["images"] for c in group_counts),
        "videos_written": sum(c.get("videos", 0) for c in group_counts),
        "frames_written": sum(c.get("frames", 0) for c in group_counts),
        "depth_maps_written": sum(c.get("depth_maps", 0) for c in group_counts),
        "arrays_written": sum(c["arrays"] for c in group_counts),
        "sets_aligned": len(align_counts),
        "videos_not_aligned": sum(c["not_ok"] for c in align_counts),
        "failures_new": failed_now, "failed_inputs_inspect": failed_inputs,
        "skipped_done": plan.skipped_done, "skipped_failed_before": plan.skipped_failed,
        "discover_seconds": round(plan.discover_seconds, 3),
        "group_seconds": round(sum(c.get("seconds", 0.0) for c in group_counts), 3),
    }
    status = "completed_with_failures" if (failed_now or failed_inputs or plan.skipped_failed) else "completed"
    if status == "completed" and counts["videos_not_aligned"]:
        status = "completed_with_warnings"
    run_row = {
        "run_id": plan.run_id, "kind": "ingest", "started_at": plan.started_at, "finished_at": finished,
        "code_version": __version__, "pipeline_version": PIPELINE_VERSION, "params": plan.config.to_json(),
        "counts": stable_json(counts), "input_root": plan.input_root, "store": plan.store_root, "status": status,
        "workers": workers, "dask_address": dask_address,
        "duration_s": (finished - plan.started_at).total_seconds(),
    }
    # Arrays first (already committed), their consolidated metadata next, rows last: a crash between any two
    # steps leaves no row pointing at an array readers cannot see.
    store.consolidate()
    committed = manifests.commit_pending(plan.run_id, extra={
        "inputs": plan.new_input_rows, "calibration": plan.calibration_rows,
        "failures": plan.failure_rows + extra_failures}, run_row=run_row)
    return {"run_id": plan.run_id, "status": status, "counts": counts, "committed_rows": committed,
            "host": socket.gethostname()}


def run_serial(input_root: str | Path, store_root: str | Path, cfg: IngestConfig | None = None, *,
               run_id: str | None = None, wait_for_lock_s: float = 0.0) -> dict[str, Any]:
    """The whole ingest in this process, one group after another (what the flow distributes over Dask)."""
    cfg = cfg or IngestConfig()
    run_id = run_id or new_run_id()
    with StoreSession(store_root, run_id, wait_s=wait_for_lock_s):
        plan = plan_run(input_root, store_root, cfg, run_id=run_id)
        counts = [ingest_group(g, plan.input_root, plan.store_root, cfg, run_id) for g in plan.groups]
        aligned = [align_scene(job, plan.input_root, plan.store_root, cfg, run_id) for job in plan.align_jobs]
        return finish_run(plan, counts, workers=1, dask_address=None, align_counts=aligned)


def store_status(store_root: str | Path, input_root: str | Path | None = None,
                 cfg: IngestConfig | None = None) -> dict[str, Any]:
    """What the store holds, and — given an input root — what a run would do now (writes nothing).

    ``pending`` counts units a run would ingest; ``done`` units already in the store; ``failed`` units and files
    that failed before with the same content and parameters (retried only with ``retry_failed``).
    """
    root = Path(store_root)
    manifests = Manifests(root / "manifests")
    status: dict[str, Any] = {
        "store": str(root.resolve()),
        "rows": {t: manifests.read(t).num_rows for t in ("inputs", "images", "arrays", "failures", "runs")},
        "interrupted_runs": [r for r in manifests.pending_runs()],
        "table_versions": manifests.versions(),
    }
    if input_root is not None:
        plan = plan_run(input_root, root, cfg or IngestConfig(), run_id="status-dry-run")
        pending = [u.primary.path for g in plan.groups for u in g.units]
        status.update({
            "input_root": plan.input_root, "files": len(plan.inputs),
            "new_files": len(plan.new_input_rows), "pending": len(pending), "done": plan.skipped_done,
            "failed": plan.skipped_failed + sum(1 for f in plan.inputs if f.status == "failed"),
            "ignored": sum(1 for f in plan.inputs if f.status == "ignored"), "pending_paths": pending[:50],
        })
    return status
