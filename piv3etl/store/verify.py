"""``piv3etl verify``: check every manifest row against the arrays it points to, and the store's layout."""

from __future__ import annotations

import hashlib
import json
import os
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import jsonschema
import numpy as np
import pyarrow.compute as pc

from piv3etl.errors import StoreError
from piv3etl.store.checksums import stored_files_sha256, stored_sha256
from piv3etl.store.location import as_location
from piv3etl.store.manifest import PENDING, Manifests
from piv3etl.store.schema import TABLES, layout_schema, replace_key
from piv3etl.store.zarr_store import ArrayStore

IMAGE_ARRAY_COLUMNS = ("array", "mosaic_array", "linear16_array", "companion_array")


@dataclass
class VerifyReport:
    problems: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    checked: Counter[str] = field(default_factory=Counter)

    @property
    def ok(self) -> bool:
        return not self.problems


def _array_description(store: ArrayStore, path: str) -> dict[str, Any]:
    meta = json.loads((store.data / path / "zarr.json").read_bytes())
    attrs = meta.get("attributes", {})
    return {
        "path": path,
        "kind": attrs.get("kind"),
        "dtype": meta.get("data_type"),
        "dimension_names": meta.get("dimension_names"),
        "attributes": attrs,
    }


def _damaged_chunks(store: ArrayStore, path: str) -> list[str]:
    """The chunks of an unreadable array that fail, named as a loader names them (``piv3etl.store.tiles``)."""
    from piv3etl.store.tiles import damaged_chunks

    try:
        return damaged_chunks(store.open_array(path), store.zarr_store(read_only=True), path)
    except Exception:  # noqa: BLE001 - metadata too damaged to walk the chunks: the array's own problem says so
        return []


def _decode_blocks(arr: Any) -> Iterator[np.ndarray]:
    """The array in blocks of whole shards (or chunks) along axis 0, so memory stays at one shard however long
    a video is."""
    if arr.ndim == 0:
        yield np.asarray(arr[...])
        return
    step = max(1, (arr.shards or arr.chunks)[0])
    for start in range(0, arr.shape[0], step):
        yield np.asarray(arr[start : start + step])


def verify_store(
    root: str | os.PathLike[str],
    *,
    checksums: bool = True,
    on_array: Callable[[str], None] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> VerifyReport:
    """Check layout version, schemas, row↔array consistency and (with ``checksums``) every array's sha256.
    ``on_array(path)`` before each array is checked, ``progress(arrays_checked, arrays)`` after."""
    report = VerifyReport()
    root = as_location(root)
    try:
        store = ArrayStore.open(root, create=False)
    except StoreError as exc:
        report.problems.append(str(exc))
        return report
    except FileNotFoundError:
        report.problems.append(f"{root}: not a piv3etl store (no data.zarr/zarr.json)")
        return report
    try:
        manifests = Manifests(root / "manifests")
        for table in TABLES:
            report.problems += manifests.tables.schema_problems(table)
            if not manifests.tables.exists(table) and manifests.layout() is not None:
                report.warnings.append(
                    f"manifest table {table} is not created yet (reads as empty; the next job creates it)"
                )
    except StoreError as exc:  # an old layout (run migrate) or a folder that is not a Delta table
        report.problems.append(str(exc))
        return report
    if report.problems:
        return report
    report.checked["tables"] = len(TABLES)
    _check_replace_keys(manifests, report)
    for run in manifests.pending_runs():
        report.warnings.append(f"rows of interrupted run {run} are pending; the next ingest commits them")

    layout = layout_schema()
    validator = jsonschema.Draft202012Validator(layout)
    arrays = manifests.read("arrays").to_pylist()
    known_paths = Counter(a["path"] for a in arrays)
    for path, n in known_paths.items():
        if n > 1:
            report.problems.append(f"arrays: {path} listed {n} times")
    consolidated = _consolidated_paths(store)
    for n, row in enumerate(arrays):
        if progress:
            progress(n, len(arrays))
        path = row["path"]
        report.checked["arrays"] += 1
        if on_array:
            on_array(path)
        if not (store.data / path / "zarr.json").exists():
            report.problems.append(f"{path}: listed in manifests but missing from data.zarr")
            continue
        description = _array_description(store, path)
        for err in validator.iter_errors(description):
            report.problems.append(f"{path}: does not match zarr_layout.v1 ({err.message})")
        if consolidated is not None and path not in consolidated:
            report.problems.append(f"{path}: missing from the consolidated metadata (readers would not see it)")
        try:
            arr = store.open_array(path)
            if list(arr.shape) != list(row["shape"]) or str(arr.dtype) != row["dtype"]:
                report.problems.append(
                    f"{path}: is {arr.dtype}{list(arr.shape)}, manifest says {row['dtype']}{list(row['shape'])}"
                )
                continue
            if checksums:
                report.checked["checksums"] += 1
                values = _decode_blocks(arr)  # every chunk is decoded either way: a damaged codec stream shows
                checksum_of = row.get("checksum_of")
                if checksum_of in ("stored_files", "stored_bytes"):
                    for _ in values:
                        pass
                    actual = (stored_files_sha256 if checksum_of == "stored_files" else stored_sha256)(
                        store.data / path
                    )
                else:
                    h = hashlib.sha256()
                    for block in values:  # C order, block after block along axis 0 = the whole array's bytes
                        h.update(np.ascontiguousarray(block).data)
                    actual = h.hexdigest()
                if actual != row["sha256"]:
                    report.problems.append(f"{path}: content checksum differs from the manifest (corrupted data)")
        except Exception as exc:  # a damaged chunk can fail in any codec; report it, check the rest
            report.problems.append(f"{path}: unreadable ({type(exc).__name__}: {exc})")
            report.problems += _damaged_chunks(store, path)

    images = manifests.read("images").to_pylist()
    by_path = {a["path"]: a for a in arrays}
    for key, n in Counter(r["cache_key"] for r in images).items():
        if n > 1:
            report.problems.append(f"images: cache key {key[:12]}… appears in {n} rows (duplicate rows)")
    for row in images:
        report.checked["images"] += 1
        for column in IMAGE_ARRAY_COLUMNS:
            path = row.get(column)
            if path and path not in by_path:
                report.problems.append(f"images: {row['source_path']} {column}={path} has no arrays row")
        main = by_path.get(row["array"])
        if main and main["shape"][:2] != [row["height"], row["width"]]:
            report.problems.append(
                f"images: {row['source_path']} says {row['height']}×{row['width']}, array is "
                f"{main['shape'][0]}×{main['shape'][1]}"
            )
    frames_per_video = Counter(r["array"] for r in manifests.read("frames", columns=["array"]).to_pylist())
    for row in manifests.read("videos").to_pylist():
        report.checked["videos"] += 1
        array = by_path.get(row["array"])
        if array is None:
            report.problems.append(f"videos: {row['source_path']} array={row['array']} has no arrays row")
            continue
        if array["shape"][0] != row["frame_count"] or frames_per_video[row["array"]] != row["frame_count"]:
            report.problems.append(
                f"videos: {row['source_path']} says {row['frame_count']} frames; the array has "
                f"{array['shape'][0]}, the frames table {frames_per_video[row['array']]}"
            )
    _check_alignment(manifests, report)
    _check_frames_reference_videos(manifests, report)
    inputs = manifests.read("inputs", columns=["path", "sha256"]).to_pylist()
    for key, n in Counter((r["path"], r["sha256"]) for r in inputs).items():
        if n > 1:
            report.problems.append(f"inputs: {key[0]} recorded {n} times with the same content")
    report.checked["inputs"] = len(inputs)
    report.checked["runs"] = manifests.read("runs", columns=["run_id"]).num_rows

    referenced = {p.rsplit("/", 1)[0] for p in known_paths}
    for group in store.groups():
        if group.path not in referenced:
            state = "array group" if group.complete else "incomplete array group"
            report.warnings.append(
                f"{group.path}: {state} with no manifest rows (left by an interrupted run; "
                "the next run with the same input reuses its path, `piv3etl maintain` removes "
                "it after the grace period)"
            )
    if (root / PENDING).is_dir():
        report.warnings.append("stray pending directory at the store root")
    return report


def _check_alignment(manifests: Manifests, report: VerifyReport) -> None:
    """Alignment rows name stored videos; aligned_index stays on its set's grid, once per grid point."""
    video_keys = set(manifests.read("videos", columns=["cache_key"]).column("cache_key").to_pylist())
    grid = {}
    for row in manifests.read("alignment").to_pylist():
        report.checked["alignment"] += 1
        if row["cache_key"] not in video_keys:
            report.problems.append(f"alignment: {row['scene']}/{row['source_path']} names no stored video")
        grid[row["cache_key"]] = row["grid_frames"] if row["status"] == "ok" else 0
    frames = manifests.read("frames", columns=["cache_key", "aligned_index"]).to_pylist()
    seen = Counter((f["cache_key"], f["aligned_index"]) for f in frames if f["aligned_index"] is not None)
    for (key, index), n in seen.items():
        if n > 1 or not 0 <= index < grid.get(key, 0):
            report.problems.append(
                f"frames: video {key[:12]}… aligned_index {index} is off its grid "
                f"({grid.get(key, 0)} points) or used {n} times"
            )


def _check_replace_keys(manifests: Manifests, report: VerifyReport) -> None:
    """A replace-keyed table's current version holds one live row per key (superseded rows were merged away)."""
    for table in TABLES:
        key = replace_key(table)
        if not key:
            continue
        rows = manifests.read(table, list(key))
        counts = rows.group_by(list(key)).aggregate([([], "count_all")])
        duplicated = counts.filter(pc.greater(counts.column("count_all"), 1)).num_rows
        if duplicated:
            report.problems.append(f"{table}: {duplicated} keys ({', '.join(key)}) have more than one row")


def _check_frames_reference_videos(manifests: Manifests, report: VerifyReport) -> None:
    videos = set(manifests.read("videos", ["cache_key"]).column("cache_key").to_pylist())
    orphans = set(manifests.read("frames", ["cache_key"]).column("cache_key").to_pylist()) - videos
    for key in sorted(orphans):
        report.problems.append(f"frames: rows of video {key[:12]}… but no videos row (an incomplete commit)")


def _consolidated_paths(store: ArrayStore) -> set[str] | None:
    meta = json.loads((store.data / "zarr.json").read_bytes())
    consolidated = meta.get("consolidated_metadata")
    if not consolidated:
        return None
    return {k for k, v in consolidated.get("metadata", {}).items() if v.get("node_type") == "array"}
