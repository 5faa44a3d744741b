"""Export the video sets as one LeRobot v3.0 dataset (written with pyarrow and PyAV; lerobot is never imported):

    OUT/meta/info.json                          codebase_version v3.0, fps, features, path templates
    OUT/meta/tasks.parquet                      one task per set: the set's name
    OUT/meta/episodes/chunk-000/file-000.parquet  one row per episode: length, file indices, per-feature stats
    OUT/meta/stats.json                         per-feature statistics over all episodes
    OUT/data/chunk-CCC/file-FFF.parquet         one file per episode: the per-frame columns below
    OUT/videos/observation.images.<camera>/chunk-CCC/file-FFF.mp4   one MP4 per camera per episode
    OUT/piv3etl.json                            lineage: store, table versions, runs, each episode's fingerprint

**Episodes.** One per video set whose three cameras are aligned and whose ZED recording has depth and poses,
in set order. Frame ``i`` of an episode is grid point ``i`` of the set's common overlap (selection.py), at
``timestamp = i / fps``. LeRobot needs an integer ``fps``: the grid's rate rounded (29.97 → 30), so LeRobot's
timestamps are nominal; the true time of each camera's frame on the capture's clock is ``source.pts_s``.

**Features.** ``observation.images.{canon,p20,zed_left,zed_right}`` (video: H.264 or AV1, yuv420p, a key frame every
``gop`` frames as LeRobot's own encoder does, for random access), ``observation.depth.zed_left`` (a depth map:
``dtype: image``, 16-bit PNG in mm, 0 = no depth, lossless; ``info.is_depth_map`` as LeRobot ≥ 0.6 declares depth),
``observation.state`` (the ZED left camera's pose: x, y, z in m and the unit quaternion qx, qy, qz, qw; our axes,
x right, y down, z forward; world = the episode's first tracked frame; an untracked frame holds the last tracked
pose and has ``source.pose_tracked`` false), ``source.pts_s`` / ``source.frame_index`` / ``source.gap_filled``
(per camera canon, p20, zed: each frame's time in its clip, its frame index, whether the grid point had no frame
of its own and shows the nearest), and LeRobot's ``timestamp``, ``frame_index``, ``episode_index``, ``index``,
``task_index``.

**Writing.** New or changed episodes are encoded into a hidden staging folder; the commit then removes
``meta/info.json`` first (so no reader sees metadata naming files that are not there), moves the episode files
into place, writes the metadata and ``info.json`` last. An export killed in the commit has no ``info.json``: the
next run rewrites everything. A rerun re-encodes only episodes whose rows or options changed; an unchanged episode
whose position moved (a set before it changed length) is re-indexed (its data file rewritten, its videos renamed).
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa

from piv3etl.data.selection import StoreSelection, fingerprint
from piv3etl.errors import ExportSelectionError
from piv3etl.export import feature_stats
from piv3etl.export.folders import ExportReport, claim_output, write_lineage, write_text_atomic
from piv3etl.export.job import run_export
from piv3etl.export.lerobot_format import (
    CAMERAS,
    CHUNK_SIZE,
    CODEBASE_VERSION,
    DATA_PATH,
    EPISODES_PATH,
    VIDEO_CODECS,
    VIDEO_KEYS,
    VIDEO_PATH,
    Episode,
    LeRobotOptions,
    encode_video,
    episode_row,
    even_size,
    features_of,
    frames_of,
    parquet_bytes,
    path_of,
    reindex_data,
    rotation_to_quaternion,
    tasks_table,
    write_data,
)
from piv3etl.lifecycle import Executor, Planned, UnitResult, WorkUnit
from piv3etl.store.location import Location
from piv3etl.store.zarr_store import ArrayStore

# Re-exported: what the tests and users import from the module that names the layout.
__all__ = ["VIDEO_CODECS", "VIDEO_KEYS", "LeRobotExport", "LeRobotOptions", "export_lerobot", "rotation_to_quaternion"]


def _episodes_to_export(
    selection: StoreSelection, chosen: list[str], named: bool, report: ExportReport
) -> list[Episode]:
    episodes = []
    for scene in chosen:
        video_set = selection.video_set(scene)
        why, recording = None, None
        missing = [c for c in CAMERAS if c not in video_set.tracks]
        if missing:
            why = "not every camera is aligned: " + "; ".join(
                f"{c} {video_set.not_aligned.get(c, 'has no clip')}" for c in missing
            )
        else:
            try:
                recording = selection.zed_recording(scene)
            except ExportSelectionError as exc:
                why = str(exc)
            if recording is not None and recording.right is None:
                why, recording = f"set {scene}: the ZED recording has no rectified right view", None
        if why is not None or recording is None:
            if named:
                raise ExportSelectionError(why if (why or "").startswith("set ") else f"set {scene}: {why}")
            report.skipped_sets[scene] = str(why)
            continue
        episodes.append(Episode(scene, video_set, recording, ""))
    if not episodes:
        raise ExportSelectionError(
            f"no set of {selection.root} can be a LeRobot episode: "
            + "; ".join(f"{s}: {w}" for s, w in report.skipped_sets.items())
        )
    return episodes


def _commit(
    out: Path,
    staging: Path,
    expected: set[str],
    moves: list[tuple[str, str]],
    meta: dict[str, bytes],
    info_json: dict[str, Any],
) -> None:
    """Make the files under ``out`` exactly ``expected`` (staged files moved in, ``moves`` renamed), then write
    the metadata, ``meta/info.json`` last; ``info.json`` is absent for the whole of it."""
    info = out / "meta" / "info.json"
    if info.exists():
        info.rename(staging / "previous-info.json")
    moved = staging / "moved"
    for old, new in moves:  # aside first: an episode can move to where another one was
        (moved / new).parent.mkdir(parents=True, exist_ok=True)
        (out / old).rename(moved / new)
    for root in (staging / "files", moved):
        for path in sorted(p for p in root.rglob("*") if p.is_file()) if root.exists() else ():
            final = out / path.relative_to(root)
            final.parent.mkdir(parents=True, exist_ok=True)
            path.replace(final)
    for top in ("data", "videos"):
        for path in (out / top).rglob("*") if (out / top).exists() else ():
            if path.is_file() and path.relative_to(out).as_posix() not in expected:
                path.unlink()
    for rel, content in meta.items():
        path = out / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.partial")
        tmp.write_bytes(content)
        tmp.replace(path)
    write_text_atomic(info, json.dumps(info_json, indent=1) + "\n")


def _canonical(stats: dict[str, Any]) -> dict[str, Any]:
    """Statistics with their keys in one order, whether just computed or read back from the lineage (written with
    sorted keys): the metadata files are then byte-identical when nothing changed, so a publish skips them."""
    return dict(json.loads(json.dumps(stats, sort_keys=True)))


@dataclass(frozen=True)
class _Encode:
    """One unit: an episode to encode (its videos and data file, into the staging folder)."""

    episode: Episode
    episode_index: int
    from_index: int


class LeRobotExport:
    """The export as a job (export/job.py): one unit per episode to encode; the commit (re-indexing moved
    episodes, the metadata, ``info.json`` last) is ``finish_export``, in the calling process."""

    kind = "export"

    def __init__(
        self,
        store_root: str | Path | Location,
        out: str | Path,
        *,
        sets: list[str] | None = None,
        options: LeRobotOptions | None = None,
        overwrite: bool = False,
        on_files: Callable[[int], None] | None = None,
    ):
        self.store_root, self.out, self.sets, self.overwrite = store_root, Path(out), sets, overwrite
        self.options = options or LeRobotOptions()
        self.report = ExportReport(out=str(self.out.resolve()), on_files=on_files)
        self.run_id = f"lerobot-{self.out.name}"
        self.staging = self.out / f".lerobot.{uuid.uuid4().hex}.partial"
        self.fps = 0
        self.sizes: dict[str, tuple[int, int]] = {}
        self._entries: list[dict[str, Any]] = []
        self._moves: list[tuple[str, str]] = []
        self._reindex: list[tuple[int, int, int]] = []  # (old episode index, new, new from_index)
        self._lineage: dict[str, Any] = {}

    def __getstate__(self) -> dict[str, Any]:  # to a worker: no progress callback, no plan state
        state = dict(self.__dict__)
        state.update(report=ExportReport(out=self.report.out), _entries=[], _lineage={})
        return state

    def plan_export(self) -> Planned:
        selection = StoreSelection(self.store_root)
        self._root = selection.root
        episodes = _episodes_to_export(selection, selection.check_sets(self.sets), bool(self.sets), self.report)
        self.fps = round(episodes[0].video_set.grid_fps)
        for ep in list(episodes):
            if round(ep.video_set.grid_fps) != self.fps:
                episodes.remove(ep)
                self.report.skipped_sets[ep.scene] = (
                    f"its grid is {ep.video_set.grid_fps:g} fps, the dataset's {self.fps}"
                )
        for key, (camera, name) in VIDEO_KEYS.items():
            array = episodes[0].video_set.tracks[camera].array
            shape = selection.store.open_array(array if name == "frames" else f"{array.rsplit('/', 1)[0]}/{name}").shape
            self.sizes[key] = even_size(int(shape[2]), int(shape[1]), self.options.max_side)
        previous = claim_output(self.out, "lerobot", self.overwrite)
        # An export killed in its commit has no info.json: nothing of it is reused, everything is written again.
        complete = (self.out / "meta" / "info.json").is_file()
        before = {e["set"]: e for e in previous.get("episodes", [])} if complete else {}
        self.staging.mkdir()
        units, from_index = [], 0
        for e, ep in enumerate(episodes):
            ep.fingerprint = fingerprint(
                [t.fingerprint_parts() for t in ep.video_set.tracks.values()],
                ep.recording.fingerprint_parts(),
                asdict(self.options),
                self.sizes,
                self.fps,
            )
            old = before.get(ep.scene)
            n = ep.video_set.grid_frames
            entry = {"set": ep.scene, "fingerprint": ep.fingerprint, "episode_index": e, "from_index": from_index}
            self._entries.append({**entry, "length": n})
            if old and old["fingerprint"] == ep.fingerprint:
                self._entries[-1]["stats"] = _canonical(old["stats"])
                if old["episode_index"] != e or old["from_index"] != from_index:
                    self._reindex.append((old["episode_index"], e, from_index))
                    self.report.written[f"{ep.scene} (re-indexed)"] = 1
                else:
                    self.report.skipped_existing.append(ep.scene)
            else:
                units.append(WorkUnit(f"lerobot-{ep.scene}", _Encode(ep, e, from_index)))
            from_index += n
        self._lineage = selection.lineage("lerobot", options=asdict(self.options), fps=self.fps, sizes=self.sizes)
        return Planned([("encode", units)])

    def run_unit(self, phase: str, unit: WorkUnit) -> UnitResult:
        job: _Encode = unit.payload
        store, e, files = ArrayStore(self._root), job.episode_index, self.staging / "files"
        n = job.episode.video_set.grid_frames

        def encode(key: str) -> dict[str, Any]:
            camera, name = VIDEO_KEYS[key]
            return encode_video(
                files / path_of(VIDEO_PATH, e, video_key=key),
                frames_of(store, job.episode, camera, name),
                self.sizes[key],
                self.fps,
                self.options,
                n,
                self.report.file_written,
            )

        # The four MP4s side by side, one encoder thread each (lerobot_format.encode_video): PyAV releases the GIL,
        # so reading and decoding one camera's frames overlaps the others' encoding.
        with ThreadPoolExecutor(max_workers=min(len(VIDEO_KEYS), os.cpu_count() or 1)) as pool:
            stats: dict[str, Any] = dict(zip(VIDEO_KEYS, pool.map(encode, VIDEO_KEYS)))
        data = files / path_of(DATA_PATH, e)
        depth_size = self.sizes["observation.images.zed_left"]
        stats.update(
            write_data(data, store, job.episode, e, job.from_index, self.fps, depth_size, self.report.file_written)
        )
        return UnitResult(counts={"episode": e, "stats": {k: feature_stats.to_json(v) for k, v in stats.items()}})

    def finish_export(self, planned: Planned, results: list[UnitResult]) -> ExportReport:
        files = self.staging / "files"
        for r in results:
            entry = self._entries[r.counts["episode"]]
            entry["stats"] = _canonical(r.counts["stats"])
            self.report.written[entry["set"]] = len(self.sizes) + 1
        for old, new, from_index in self._reindex:
            reindex_data(self.out / path_of(DATA_PATH, old), files / path_of(DATA_PATH, new), new, from_index)
            self._moves += [
                (path_of(VIDEO_PATH, old, video_key=k), path_of(VIDEO_PATH, new, video_key=k)) for k in self.sizes
            ]
        entries, video_keys = self._entries, list(self.sizes)
        expected = {path_of(DATA_PATH, e) for e in range(len(entries))} | {
            path_of(VIDEO_PATH, e, video_key=k) for e in range(len(entries)) for k in video_keys
        }
        aggregated = {
            f: feature_stats.to_json(feature_stats.aggregate([feature_stats.from_json(x["stats"][f]) for x in entries]))
            for f in entries[0]["stats"]
        }
        total = sum(x["length"] for x in entries)
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": "piv3cams_rig",
            "total_episodes": len(entries),
            "total_frames": total,
            "total_tasks": len(entries),
            "chunks_size": CHUNK_SIZE,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
            "fps": self.fps,
            "splits": {"train": f"0:{len(entries)}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH,
            "features": features_of(self.sizes, self.sizes["observation.images.zed_left"], self.fps, self.options),
        }
        meta = {
            EPISODES_PATH: parquet_bytes(pa.Table.from_pylist([episode_row(x, video_keys, self.fps) for x in entries])),
            "meta/tasks.parquet": parquet_bytes(tasks_table([x["set"] for x in entries])),
            "meta/stats.json": (json.dumps(aggregated, indent=1) + "\n").encode(),
        }
        _commit(self.out, self.staging, expected, self._moves, meta, info)
        shutil.rmtree(self.staging, ignore_errors=True)
        write_lineage(self.out, {**self._lineage, "episodes": entries})
        return self.report

    def abort(self) -> None:
        shutil.rmtree(self.staging, ignore_errors=True)


def export_lerobot(
    store_root: str | Path | Location,
    out: str | Path,
    *,
    sets: list[str] | None = None,
    options: LeRobotOptions | None = None,
    overwrite: bool = False,
    on_files: Callable[[int], None] | None = None,
    executor: Executor | None = None,
) -> ExportReport:
    """Write the video sets of ``store_root`` as a LeRobot v3.0 dataset at ``out`` (see the module doc).
    ``on_files(n)`` is called as the n-th frame (of any feature) is written; ``executor``: where the episodes are
    encoded (default here, one after another)."""
    job = LeRobotExport(store_root, out, sets=sets, options=options, overwrite=overwrite, on_files=on_files)
    return run_export(job, executor)
