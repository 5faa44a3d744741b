"""How a LeRobot v3.0 dataset's files are laid out and written (the episode-level job is lerobot.py): the path
templates, the features and their ``info``, one episode's MP4s (PyAV) and data file (pyarrow, streamed in row
groups), the per-episode metadata row and ``meta/tasks.parquet``.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any, cast

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from piv3etl.data.selection import VideoSet, ZedRecording, frames_in_order
from piv3etl.errors import ExportSelectionError
from piv3etl.export import feature_stats
from piv3etl.export.nerfstudio import scaled_size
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


def even_size(width: int, height: int, max_side: int | None) -> tuple[int, int]:
    w, h = scaled_size(width, height, max_side)
    return w - w % 2, h - h % 2  # yuv420p needs even sides


@dataclass
class Episode:
    scene: str
    video_set: VideoSet
    recording: ZedRecording
    fingerprint: str


def state_rows(ep: Episode) -> tuple[np.ndarray, np.ndarray]:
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


def frames_of(store: ArrayStore, ep: Episode, camera: str, array_name: str) -> Iterator[np.ndarray]:
    track = ep.video_set.tracks[camera]
    path = track.array if array_name == "frames" else f"{track.array.rsplit('/', 1)[0]}/{array_name}"
    array = store.open_array(path)
    for _, frame in frames_in_order(array, [r["array_index"] for r in track.rows()]):
        yield frame


def encode_video(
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
        # One encoder thread: the episode's cameras are encoded side by side (lerobot.py). libx264's output is not
        # bit-reproducible here either way (the same frames gave different bytes in ~1 % of frames, with one
        # thread too): compare exports by decoded frames, not by MP4 bytes.
        stream.codec_context.thread_count = 1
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


def data_schema() -> pa.Schema:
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


def write_data(
    path: Path,
    store: ArrayStore,
    ep: Episode,
    episode_index: int,
    from_index: int,
    fps: int,
    depth_size: tuple[int, int],
    on_frame: Callable[[], None],
) -> dict[str, dict[str, np.ndarray]]:
    tracks = ep.video_set.tracks
    rows = {c: tracks[c].rows() for c in CAMERAS}
    n = len(rows["zed"])
    state, tracked = state_rows(ep)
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
    schema = data_schema()
    path.parent.mkdir(parents=True, exist_ok=True)
    depth_frames = frames_of(store, ep, "zed", "depth")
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


def reindex_data(old: Path, new: Path, episode_index: int, from_index: int) -> None:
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


def features_of(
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


def path_of(template: str, episode_index: int, **kw: str) -> str:
    return template.format(chunk_index=episode_index // CHUNK_SIZE, file_index=episode_index % CHUNK_SIZE, **kw)


def tasks_table(tasks: list[str]) -> pa.Table:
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


def episode_row(entry: dict[str, Any], video_keys: list[str], fps: int) -> dict[str, Any]:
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


def parquet_bytes(table: pa.Table) -> bytes:
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    return bytes(sink.getvalue().to_pybytes())
