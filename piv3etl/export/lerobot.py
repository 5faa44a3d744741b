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
import shutil
import uuid
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any, cast

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from piv3etl.errors import ExportSelectionError
from piv3etl.export import feature_stats
from piv3etl.export.folders import ExportReport, claim_output, write_lineage, write_text_atomic
from piv3etl.export.job import run_export
from piv3etl.export.nerfstudio import scaled_size
from piv3etl.export.selection import StoreSelection, VideoSet, ZedRecording, fingerprint, frames_in_order
from piv3etl.lifecycle import Executor, Planned, UnitResult, WorkUnit
from piv3etl.store.location import Location
from piv3etl.store.zarr_store import ArrayStore

CODEBASE_VERSION = "v3.0"
CHUNK_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
CAMERAS = ("canon", "p20", "zed")
VIDEO_KEYS = {
    "observation.images.canon": ("canon", "frames"),
    "observation.images.p20": ("p20", "frames"),
    "observation.images.zed_left": ("zed", "frames"),
    "observation.images.zed_right": ("zed", "right"),
}
DEPTH_KEY = "observation.depth.zed_left"
VIDEO_CODECS = {"h264": "libx264", "av1": "libsvtav1"}
ROW_GROUP = 64


@dataclass(frozen=True)
class LeRobotOptions:
    video_codec: str = "h264"
    # H.264 crf 15: PSNR ≥ 40 dB even on the sample capture's noisy synthetic texture at 256×144 (crf 18 gave
    # 39.5 dB there; tests/export/test_training_exports.py), far above on natural 1080p frames.
    crf: int = 15
    gop: int = 2
    max_side: int | None = None

    def __post_init__(self) -> None:
        if self.video_codec not in VIDEO_CODECS:
            raise ValueError(f"video_codec={self.video_codec!r}: choose {' or '.join(VIDEO_CODECS)}")
        if self.gop < 1 or (self.max_side is not None and self.max_side < 2):
            raise ValueError(f"gop={self.gop}, max_side={self.max_side}: gop ≥ 1, max_side ≥ 2")


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation → unit quaternion (qx, qy, qz, qw) with qw ≥ 0 (Shepperd's method: stable for any angle)."""
    m = np.asarray(R, np.float64)
    trace = np.trace(m)
    options = [trace, m[0, 0], m[1, 1], m[2, 2]]
    k = int(np.argmax(options))
    if k == 0:
        s = np.sqrt(1.0 + trace) * 2
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
    else:
        i, j, n = k - 1, k % 3, (k + 1) % 3  # the largest diagonal axis and the two after it, cyclically
        s = np.sqrt(1.0 + m[i, i] - m[j, j] - m[n, n]) * 2
        q = [0.0, 0.0, 0.0, (m[n, j] - m[j, n]) / s]
        q[i], q[j], q[n] = s / 4, (m[j, i] + m[i, j]) / s, (m[n, i] + m[i, n]) / s
    out = np.asarray(q)
    return (out if out[3] >= 0 else -out) / np.linalg.norm(out)


def _even_size(width: int, height: int, max_side: int | None) -> tuple[int, int]:
    w, h = scaled_size(width, height, max_side)
    return w - w % 2, h - h % 2  # yuv420p needs even sides


@dataclass
class _Episode:
    scene: str
    video_set: VideoSet
    recording: ZedRecording
    fingerprint: str


def _state_rows(ep: _Episode) -> tuple[np.ndarray, np.ndarray]:
    """(grid_frames, 7) poses as x y z [m] qx qy qz qw, world = first tracked grid frame; and which were tracked."""
    rows = ep.video_set.tracks["zed"].rows()
    poses = [ep.recording.poses.get(r["frame_index"]) for r in rows]
    first = next((p for p in poses if p is not None), None)
    if first is None:
        raise ExportSelectionError(f"set {ep.scene}: no ZED frame on the aligned grid has a tracked pose")
    origin = np.linalg.inv(first)
    state, tracked, last = np.zeros((len(rows), 7)), np.zeros(len(rows), dtype=bool), origin @ first
    for i, pose in enumerate(poses):
        if pose is not None:
            last, tracked[i] = origin @ pose, True
        state[i, :3] = last[:3, 3] / 1000.0
        state[i, 3:] = rotation_to_quaternion(last[:3, :3])
    return state, tracked


def _frames(store: ArrayStore, ep: _Episode, camera: str, array_name: str) -> Iterator[np.ndarray]:
    track = ep.video_set.tracks[camera]
    path = track.array if array_name == "frames" else f"{track.array.rsplit('/', 1)[0]}/{array_name}"
    array = store.open_array(path)
    for _, frame in frames_in_order(array, [r["array_index"] for r in track.rows()]):
        yield frame


def _encode_video(
    path: Path,
    frames: Iterator[np.ndarray],
    size: tuple[int, int],
    fps: int,
    options: LeRobotOptions,
    length: int,
    on_frame: Callable[[], None],
) -> dict[str, np.ndarray]:
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    stats = feature_stats.ImageStats(3, np.dtype(np.uint8))
    sample = feature_stats.sampled_frames(length)
    with av.open(str(path), "w", format="mp4") as container:
        stream = cast("av.VideoStream", container.add_stream(VIDEO_CODECS[options.video_codec], rate=fps))
        stream.width, stream.height = size
        stream.pix_fmt = "yuv420p"
        stream.time_base = Fraction(1, fps)
        stream.options = {"crf": str(options.crf), "g": str(options.gop)}
        for i, rgb in enumerate(frames):
            if rgb.shape[1::-1] != size:
                rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
            if i in sample:
                stats.add(rgb)
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
            frame.pts = i
            container.mux(stream.encode(frame))
            on_frame()
        container.mux(stream.encode(None))
    return stats.result()


def _data_schema() -> pa.Schema:
    return pa.schema(
        [
            (DEPTH_KEY, pa.struct([("bytes", pa.binary()), ("path", pa.string())])),
            ("observation.state", pa.list_(pa.float32(), 7)),
            ("source.pts_s", pa.list_(pa.float64(), 3)),
            ("source.frame_index", pa.list_(pa.int64(), 3)),
            ("source.gap_filled", pa.list_(pa.bool_(), 3)),
            ("source.pose_tracked", pa.bool_()),
            ("timestamp", pa.float32()),
            ("frame_index", pa.int64()),
            ("episode_index", pa.int64()),
            ("index", pa.int64()),
            ("task_index", pa.int64()),
        ]
    )


def _write_data(
    path: Path,
    store: ArrayStore,
    ep: _Episode,
    episode_index: int,
    from_index: int,
    fps: int,
    depth_size: tuple[int, int],
    on_frame: Callable[[], None],
) -> dict[str, dict[str, np.ndarray]]:
    tracks = ep.video_set.tracks
    rows = {c: tracks[c].rows() for c in CAMERAS}
    n = len(rows["zed"])
    state, tracked = _state_rows(ep)
    columns: dict[str, np.ndarray] = {
        "observation.state": state.astype(np.float32),
        "source.pts_s": np.array([[rows[c][i]["pts_s"] for c in CAMERAS] for i in range(n)]),
        "source.frame_index": np.array([[rows[c][i]["frame_index"] for c in CAMERAS] for i in range(n)]),
        "source.gap_filled": np.stack([tracks[c].gap_filled for c in CAMERAS], axis=1),
        "source.pose_tracked": tracked,
        "timestamp": (np.arange(n) / fps).astype(np.float32),
        "frame_index": np.arange(n),
        "episode_index": np.full(n, episode_index),
        "index": from_index + np.arange(n),
        "task_index": np.full(n, episode_index),
    }
    depth_stats = feature_stats.ImageStats(1, np.dtype(np.uint16))
    sample = feature_stats.sampled_frames(n)
    schema = _data_schema()
    path.parent.mkdir(parents=True, exist_ok=True)
    depth_frames = _frames(store, ep, "zed", "depth")
    with pq.ParquetWriter(path, schema) as writer:
        for start in range(0, n, ROW_GROUP):
            stop = min(start + ROW_GROUP, n)
            pngs = []
            for i in range(start, stop):
                depth = next(depth_frames)
                if depth.shape[1::-1] != depth_size:
                    depth = cv2.resize(depth, depth_size, interpolation=cv2.INTER_NEAREST)
                if i in sample:
                    depth_stats.add(depth[..., None])
                ok, png = cv2.imencode(".png", depth, [cv2.IMWRITE_PNG_COMPRESSION, 1])
                if not ok:
                    raise OSError(f"could not encode the depth of {ep.scene} frame {i} as PNG")
                pngs.append({"bytes": png.tobytes(), "path": None})
                on_frame()
            batch = {DEPTH_KEY: pngs, **{k: list(v[start:stop]) for k, v in columns.items()}}
            writer.write_table(pa.Table.from_pydict(batch, schema=schema))
    stats = {k: feature_stats.vector_stats(v) for k, v in columns.items()}
    return {DEPTH_KEY: depth_stats.result(), **stats}


def _reindex_data(old: Path, new: Path, episode_index: int, from_index: int) -> None:
    """An unchanged episode at another position: the same rows with its new episode, task and global indices."""
    table = pq.read_table(old)
    n = table.num_rows
    for name, values in (
        ("episode_index", np.full(n, episode_index)),
        ("task_index", np.full(n, episode_index)),
        ("index", from_index + np.arange(n)),
    ):
        table = table.set_column(table.schema.get_field_index(name), name, pa.array(values, pa.int64()))
    new.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, new)


def _features(
    sizes: dict[str, tuple[int, int]], depth_size: tuple[int, int], fps: int, options: LeRobotOptions
) -> dict[str, Any]:
    image_names = ["height", "width", "channels"]
    features: dict[str, Any] = {}
    for key, (w, h) in sizes.items():
        features[key] = {
            "dtype": "video",
            "shape": [h, w, 3],
            "names": image_names,
            "info": {
                "video.height": h,
                "video.width": w,
                "video.codec": "h264" if options.video_codec == "h264" else "av1",
                "video.pix_fmt": "yuv420p",
                "video.is_depth_map": False,
                "video.fps": fps,
                "video.channels": 3,
                "has_audio": False,
            },
        }
    features[DEPTH_KEY] = {
        "dtype": "image",
        "shape": [depth_size[1], depth_size[0], 1],
        "names": image_names,
        "info": {"is_depth_map": True, "unit": "mm", "no_depth_value": 0, "encoding": "png uint16"},
    }
    features["observation.state"] = {
        "dtype": "float32",
        "shape": [7],
        "names": ["x", "y", "z", "qx", "qy", "qz", "qw"],
    }
    for key, dtype in (("source.pts_s", "float64"), ("source.frame_index", "int64"), ("source.gap_filled", "bool")):
        features[key] = {"dtype": dtype, "shape": [3], "names": list(CAMERAS)}
    features["source.pose_tracked"] = {"dtype": "bool", "shape": [1], "names": None}
    for key in ("timestamp",):
        features[key] = {"dtype": "float32", "shape": [1], "names": None}
    for key in ("frame_index", "episode_index", "index", "task_index"):
        features[key] = {"dtype": "int64", "shape": [1], "names": None}
    return features


def _file(template: str, episode_index: int, **kw: str) -> str:
    return template.format(chunk_index=episode_index // CHUNK_SIZE, file_index=episode_index % CHUNK_SIZE, **kw)


def _tasks_table(tasks: list[str]) -> pa.Table:
    """``meta/tasks.parquet`` as pandas writes it (the task string as the index, column ``task_index``), so
    ``pandas.read_parquet`` gives LeRobot the frame it expects; written without pandas."""
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0",
    }
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())})
    return table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)})


def _episodes_to_export(
    selection: StoreSelection, chosen: list[str], named: bool, report: ExportReport
) -> list[_Episode]:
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
        episodes.append(_Episode(scene, video_set, recording, ""))
    if not episodes:
        raise ExportSelectionError(
            f"no set of {selection.root} can be a LeRobot episode: "
            + "; ".join(f"{s}: {w}" for s, w in report.skipped_sets.items())
        )
    return episodes


def _episode_row(entry: dict[str, Any], video_keys: list[str], fps: int) -> dict[str, Any]:
    e, n = entry["episode_index"], entry["length"]
    row: dict[str, Any] = {
        "episode_index": e,
        "tasks": [entry["set"]],
        "length": n,
        "data/chunk_index": e // CHUNK_SIZE,
        "data/file_index": e % CHUNK_SIZE,
        "dataset_from_index": entry["from_index"],
        "dataset_to_index": entry["from_index"] + n,
    }
    for key in video_keys:
        row[f"videos/{key}/chunk_index"] = e // CHUNK_SIZE
        row[f"videos/{key}/file_index"] = e % CHUNK_SIZE
        row[f"videos/{key}/from_timestamp"] = 0.0
        row[f"videos/{key}/to_timestamp"] = n / fps
    row["meta/episodes/chunk_index"] = 0
    row["meta/episodes/file_index"] = 0
    for feature, stats in entry["stats"].items():
        for name, value in stats.items():
            row[f"stats/{feature}/{name}"] = value
    return row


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


def _parquet_bytes(table: pa.Table) -> bytes:
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    return bytes(sink.getvalue().to_pybytes())


@dataclass(frozen=True)
class _Encode:
    """One unit: an episode to encode (its videos and data file, into the staging folder)."""

    episode: _Episode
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
            self.sizes[key] = _even_size(int(shape[2]), int(shape[1]), self.options.max_side)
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
                self._entries[-1]["stats"] = old["stats"]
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
        stats: dict[str, Any] = {}
        for key, (camera, name) in VIDEO_KEYS.items():
            stats[key] = _encode_video(
                files / _file(VIDEO_PATH, e, video_key=key),
                _frames(store, job.episode, camera, name),
                self.sizes[key],
                self.fps,
                self.options,
                n,
                self.report.file_written,
            )
        data = files / _file(DATA_PATH, e)
        depth_size = self.sizes["observation.images.zed_left"]
        stats.update(
            _write_data(data, store, job.episode, e, job.from_index, self.fps, depth_size, self.report.file_written)
        )
        return UnitResult(counts={"episode": e, "stats": {k: feature_stats.to_json(v) for k, v in stats.items()}})

    def finish_export(self, planned: Planned, results: list[UnitResult]) -> ExportReport:
        files = self.staging / "files"
        for r in results:
            entry = self._entries[r.counts["episode"]]
            entry["stats"] = r.counts["stats"]
            self.report.written[entry["set"]] = len(self.sizes) + 1
        for old, new, from_index in self._reindex:
            _reindex_data(self.out / _file(DATA_PATH, old), files / _file(DATA_PATH, new), new, from_index)
            self._moves += [
                (_file(VIDEO_PATH, old, video_key=k), _file(VIDEO_PATH, new, video_key=k)) for k in self.sizes
            ]
        entries, video_keys = self._entries, list(self.sizes)
        expected = {_file(DATA_PATH, e) for e in range(len(entries))} | {
            _file(VIDEO_PATH, e, video_key=k) for e in range(len(entries)) for k in video_keys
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
            "features": _features(self.sizes, self.sizes["observation.images.zed_left"], self.fps, self.options),
        }
        meta = {
            EPISODES_PATH: _parquet_bytes(
                pa.Table.from_pylist([_episode_row(x, video_keys, self.fps) for x in entries])
            ),
            "meta/tasks.parquet": _parquet_bytes(_tasks_table([x["set"] for x in entries])),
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
