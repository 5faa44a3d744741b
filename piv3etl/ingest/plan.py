"""What to do for a capture: discover the inputs, pair raws with their JPEG companions and ZED left/right stills,
find each unit's calibration and ``time.txt`` entry, compute its cache key and drop the units the store already
holds (or that failed before with the same content and parameters). Writes nothing."""

from __future__ import annotations

import dataclasses
import logging
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path, PurePosixPath
from typing import Any

from piv3etl.config import IngestConfig
from piv3etl.decode.timestamps import lookup_time, parse_time_txt
from piv3etl.decode.zed_calib import Intrinsics, read_calibration
from piv3etl.derive.stereo import rectification
from piv3etl.errors import InputError
from piv3etl.ingest.alignment import alignment_key
from piv3etl.ingest.discovery import InputFile, Skipped, discover
from piv3etl.ingest.inputs import LocalInputs
from piv3etl.ingest.remote_discovery import cache_object, discover_objects, read_cache, write_cache
from piv3etl.ingest.units import Group, Unit, unit_key
from piv3etl.records import failure_row, new_run_id, utcnow
from piv3etl.store.location import Location, as_location
from piv3etl.store.manifest import Manifests

log = logging.getLogger(__name__)

TimeTable = dict[tuple[str | None, str], datetime]  # one time.txt: (camera or None, pairing index) → time

# The hashes this process computed in its latest plan of each local input root, trusted for an unchanged size and
# modification time exactly as the inputs manifest's are. A run with work due is planned twice in one process
# (``ingest_unless_work_due`` before any cluster starts, then the flow under its own lease), and on a first ingest
# the manifest knows none of the files yet: without this every new input was read and hashed twice, in the
# process that schedules the workers. (Objects on S3 have the store's discovery cache, written at each plan.)
_LAST_LOCAL_PLAN: dict[Path, dict[str, tuple[int, int, str]]] = {}


UNIT_ROLES = ("raw", "jpeg", "png", "video", "zed_video")  # files that are (part of) a unit; others are sidecars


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
    # Video sets whose alignment is missing or stale: {"scene", "video_keys", "key"} (the job adds "units").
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
        match = next(
            (
                j
                for j in others
                if j.path not in used and j.role == "jpeg" and PurePosixPath(j.path).stem.lower() == stem
            ),
            None,
        )
        if match is None and raw.pair_index:
            match = next(
                (j for j in others if j.path not in used and j.role == "jpeg" and j.pair_index == raw.pair_index), None
            )
        if match is not None:
            used.add(match.path)
        pairs.append((raw, match))
    pairs.extend((j, None) for j in others if j.path not in used)
    return pairs


def _stereo_side(path: str) -> str | None:
    """ "left"/"right" from the nearest folder or file-name token that says so (ZED_left_000001.png, color/right/…)."""
    parts = PurePosixPath(path).parts
    for part in reversed([PurePosixPath(parts[-1]).stem, *parts[:-1]]):
        tokens = set(re.split(r"[_\-\s.]+", part.lower()))
        for side in ("left", "right"):
            if side in tokens:
                return side
    return None


def _stereo_pairs(files: list[InputFile]) -> tuple[list[tuple[InputFile, InputFile]], list[InputFile]]:
    """ZED stills → (left, right) pairs by pairing index; the rest (no side, no partner) stay single images."""
    sides: dict[tuple[str | None, str], InputFile] = {}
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
        rows.append(
            {
                "path": f.path,
                "sha256": f.sha256,
                "resolution": calib.resolution,
                "width": calib.width,
                "height": calib.height,
                "left": _eye(calib.left),
                "right": _eye(calib.right),
                "baseline_mm": calib.baseline_mm,
                "translation_mm": calib.T.tolist(),
                "rotation_rodrigues": list(calib.rotation),
                "rectified_focal_px": rect.focal_px,
                "rectified_baseline_mm": rect.baseline_mm,
                "run_id": run_id,
            }
        )
    return rows


def _eye(e: Intrinsics) -> list[float]:
    return [e.fx, e.fy, e.cx, e.cy, e.k1, e.k2, e.p1, e.p2, e.k3]


def _time_tables(inputs: list[InputFile], root: Path, run_id: str) -> tuple[dict[str, TimeTable], list[dict[str, Any]]]:
    """Parse every time.txt; returns ({directory: entries}, failure rows for unparseable ones)."""
    tables: dict[str, TimeTable] = {}
    failures = []
    for f in inputs:
        if f.role != "time" or f.status != "ok":
            continue
        try:
            tables[str(PurePosixPath(f.path).parent)] = parse_time_txt(
                (root / f.path).read_text(errors="replace"), where=f.path
            )
        except InputError as exc:
            failures.append(failure_row(f.path, f.sha256, "inspect", exc, None, run_id))
    return tables, failures


def _time_for(f: InputFile, tables: dict[str, TimeTable]) -> datetime | None:
    """The entry of the nearest time.txt whose folder contains the file."""
    parent = PurePosixPath(f.path).parent
    for folder in [parent, *parent.parents]:
        entries = tables.get(str(folder))
        if entries:
            found = lookup_time(entries, f.camera, f.pair_index)
            if found:
                return found
    return None


def input_row(f: InputFile, run_id: str) -> dict[str, Any]:
    keep = (
        "path",
        "sha256",
        "size_bytes",
        "mtime_ns",
        "format",
        "camera",
        "camera_source",
        "scene",
        "pair_index",
        "role",
        "make",
        "model",
        "capture_time",
        "status",
    )
    row = {k: getattr(f, k) for k in keep}
    row["run_id"] = run_id
    return row


def _discover(
    root: Location,
    store_root: Location,
    manifests: Manifests,
    known: dict[str, Any],
    cfg: IngestConfig,
    on_file: Callable[[InputFile], None] | None,
) -> tuple[list[InputFile], list[Skipped]]:
    """(described inputs, tree entries that were not read)."""
    max_pixels = int(cfg.raw.max_megapixels * 1e6)
    skipped: list[Skipped] = []
    if root.is_local:
        exclude = [store_root.path] if store_root.is_local else []
        tree = root.path.resolve()
        found = discover(
            tree,
            exclude=exclude,
            known={**known, **_LAST_LOCAL_PLAN.get(tree, {})},
            max_pixels=max_pixels,
            on_file=on_file,
            on_skip=skipped.append,
        )
        _LAST_LOCAL_PLAN[tree] = {f.path: (f.size_bytes, f.mtime_ns, f.sha256) for f in found if f.sha256}
        return found, skipped
    cache = cache_object(manifests.dir, root)
    inputs, entries = discover_objects(
        root, exclude=[store_root], cache=read_cache(cache), max_pixels=max_pixels, on_file=on_file
    )
    write_cache(cache, root, entries)
    return inputs, skipped


def plan_run(
    input_root: str | Path | Location,
    store_root: str | Path | Location,
    cfg: IngestConfig,
    *,
    run_id: str | None = None,
    on_file: Callable[[InputFile], None] | None = None,
) -> RunPlan:
    """Discover inputs and decide which units need work (see module doc)."""
    root = as_location(input_root)
    if root.is_local and not root.path.is_dir():
        raise FileNotFoundError(f"input root {root} is not a directory")
    store_root = as_location(store_root)
    run_id = run_id or new_run_id()
    manifests = Manifests(store_root / "manifests")
    previous = manifests.read("inputs", columns=["path", "sha256", "size_bytes", "mtime_ns"]).to_pylist()
    known = {r["path"]: (r["size_bytes"], r["mtime_ns"], r["sha256"]) for r in previous if r["mtime_ns"] is not None}
    seen_inputs = {(r["path"], r["sha256"]) for r in previous}
    started_at, clock = utcnow(), time.perf_counter()
    inputs, skipped = _discover(root, store_root, manifests, known, cfg, on_file)
    small = [(f.path, f.sha256, f.size_bytes) for f in inputs if f.status == "ok" and f.role in ("time", "calibration")]
    with LocalInputs(root, small) as local_root:  # time.txt and calibration files, read here while planning
        plan = _plan_units(root, local_root, store_root, manifests, inputs, seen_inputs, started_at, clock, cfg, run_id)
    plan.failure_rows.extend(_skipped_rows(manifests, skipped, run_id))
    return plan


def _skipped_rows(manifests: Manifests, skipped: list[Skipped], run_id: str) -> list[dict[str, Any]]:
    """``failures`` rows (stage ``discover``) for tree entries that were not read, once: an entry recorded with the
    same message by an earlier run is not recorded again."""
    earlier = {
        (r["path"], r["message"])
        for r in manifests.read("failures", columns=["path", "stage", "message"]).to_pylist()
        if r["stage"] == "discover"
    }
    return [
        failure_row(s.path, None, "discover", s.error, None, run_id)
        for s in skipped
        if (s.path, str(s.error)) not in earlier
    ]


def _plan_units(
    root: Location,
    local_root: Path,
    store_root: Location,
    manifests: Manifests,
    inputs: list[InputFile],
    seen_inputs: set[tuple[str, str | None]],
    started_at: Any,
    clock: float,
    cfg: IngestConfig,
    run_id: str,
) -> RunPlan:
    done = set(manifests.read("images", columns=["cache_key"]).column("cache_key").to_pylist())
    done |= set(manifests.read("videos", columns=["cache_key"]).column("cache_key").to_pylist())
    old_failures = manifests.read("failures", columns=["path", "sha256", "stage", "cache_key"]).to_pylist()
    failed_keys = {r["cache_key"] for r in old_failures if r["cache_key"]}
    failed_inspect = {(r["path"], r["sha256"]) for r in old_failures if r["stage"] == "inspect"}

    tables, time_failures = _time_tables(inputs, local_root, run_id)
    unreadable_times = {r["path"] for r in time_failures}
    inputs = [dataclasses.replace(f, status="failed") if f.path in unreadable_times else f for f in inputs]
    plan = RunPlan(
        run_id=run_id,
        input_root=root.url,
        store_root=store_root.url,
        config=cfg,
        inputs=inputs,
        groups=[],
        started_at=started_at,
        discover_seconds=time.perf_counter() - clock,
    )
    plan.new_input_rows = [input_row(f, run_id) for f in inputs if (f.path, f.sha256) not in seen_inputs]
    for f in inputs:
        if f.status == "failed" and f.error_type and (f.path, f.sha256) not in failed_inspect:
            plan.failure_rows.append(
                {
                    "path": f.path,
                    "sha256": f.sha256,
                    "stage": "inspect",
                    "error_type": f.error_type,
                    "message": f.error_message,
                    "cache_key": None,
                    "run_id": run_id,
                    "failed_at": utcnow(),
                }
            )
    plan.failure_rows.extend(r for r in time_failures if (r["path"], r["sha256"]) not in failed_inspect)

    by_group: dict[tuple[str, str], list[InputFile]] = {}
    for f in inputs:
        if f.status == "ok" and f.role in UNIT_ROLES:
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
            units.append(
                Unit(
                    primary,
                    companion,
                    key,
                    _time_for(primary, tables),
                    calibration=calib,
                    stereo=zed_recording and primary.role == "video",
                )
            )
        if units:
            plan.groups.append(Group(scene=scene, camera=camera, units=tuple(units)))
    known = {(r["path"], r["sha256"]) for r in manifests.read("calibration", columns=["path", "sha256"]).to_pylist()}
    for f in calibrations:
        if (f.path, f.sha256) in known or (f.path, f.sha256) in failed_inspect:
            continue
        try:
            plan.calibration_rows.extend(calibration_rows(f, local_root, run_id))
        except InputError as exc:  # e.g. a .conf missing a key: named in the message
            plan.failure_rows.append(failure_row(f.path, f.sha256, "inspect", exc, None, run_id))
    aligned = set(manifests.read("alignment", columns=["alignment_key"]).column("alignment_key").to_pylist())
    for scene, keys in sorted(videos_by_scene.items()):
        key = alignment_key(scene, keys, cfg.align)
        if key not in aligned:
            plan.align_jobs.append({"scene": scene, "video_keys": sorted(keys), "key": key})
    return plan
