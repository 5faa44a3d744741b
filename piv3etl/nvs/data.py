"""RGB-D pair datasets for NVS training: from a piv3etl store (ZED recordings with depth and poses) or from an RGB-D
sequence folder (Open3D/Redwood or TUM style).

An item is a (source, target) pair of frames of one sequence, at most ``max_gap`` frames apart, as tensors:
``src``/``tgt`` (3, S, S) float in [0, 1]; ``depth_src``/``depth_tgt`` (1, S, S) metres (0 = no depth);
``valid_src``/``valid_tgt`` (1, S, S) bool; ``K`` (3, 3) for the crop; ``T_src_to_tgt`` (4, 4), metres
(X_tgt = T·X_src); plus ``sequence``, ``src_index``, ``tgt_index``. Frames are resized (if asked, or when smaller
than the crop) and
cropped to S × S — centre crop, or a random crop when ``random_crop``; the intrinsics follow both. An index
``e·len + i`` is pair i in epoch e: random crops are seeded by (``seed``, e, i), so a sampler streaming indices
over epochs gives reproducible, resumable crops in any worker.

Safe with multi-worker DataLoaders: a dataset holds paths and small tables only and opens Zarr arrays lazily in
each worker process.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from piv3etl.errors import InputError


@dataclass(frozen=True)
class Sequence:
    """Frames of one camera with depth and camera-to-world poses (mm); ``poses[i]`` None = untracked."""

    name: str
    length: int
    frame_shape: tuple[int, int]  # (H, W) of the stored frames
    K: np.ndarray  # (3, 3) of the stored frames
    poses: tuple[np.ndarray | None, ...]
    # (i, window) → (h, w, 3) uint8 / (h, w) uint16 mm (0 = none); window = (y0, y1, x0, x1) or None (whole
    # frame). Zarr-backed sequences read only the chunks a window touches.
    read_rgb: Callable[[int, tuple[int, int, int, int] | None], np.ndarray]
    read_depth_mm: Callable[[int, tuple[int, int, int, int] | None], np.ndarray]


def relative_pose(pose_src: np.ndarray, pose_tgt: np.ndarray) -> np.ndarray:
    """T_src→tgt = P_tgt⁻¹ · P_src for camera-to-world poses (translation units kept)."""
    return np.linalg.inv(pose_tgt) @ pose_src


def crop_window(h: int, w: int, size: int, rng: np.random.Generator | None) -> tuple[int, int]:
    """Top-left (y0, x0) of a size × size window: centred, or uniformly random with ``rng``."""
    if rng is None:
        return (h - size) // 2, (w - size) // 2
    return int(rng.integers(0, h - size + 1)), int(rng.integers(0, w - size + 1))


def view(
    seq: Sequence, i: int, size: int, short_side: int | None, rng: np.random.Generator | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rgb, depth mm, K) of frame i: scaled so the short side is ``short_side`` (and at least ``size``), then a
    size × size crop; K follows (pixel centres). Without scaling only the crop window is read."""
    h, w = seq.frame_shape
    K = seq.K.astype(np.float64).copy()
    if not short_side and min(h, w) >= size:
        y0, x0 = crop_window(h, w, size, rng)
        window = (y0, y0 + size, x0, x0 + size)
        K[0, 2] -= x0
        K[1, 2] -= y0
        return seq.read_rgb(i, window), seq.read_depth_mm(i, window), K
    rgb, depth_mm = seq.read_rgb(i, None), seq.read_depth_mm(i, None)
    scale = max(size, short_side or 0) / min(h, w)
    nw, nh = max(size, round(w * scale)), max(size, round(h * scale))
    sx, sy = nw / w, nh / h
    rgb = cv2.resize(rgb, (nw, nh), interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    depth_mm = cv2.resize(depth_mm, (nw, nh), interpolation=cv2.INTER_NEAREST)  # never blend across edges
    K[0, 0], K[1, 1] = K[0, 0] * sx, K[1, 1] * sy
    K[0, 2], K[1, 2] = (K[0, 2] + 0.5) * sx - 0.5, (K[1, 2] + 0.5) * sy - 0.5
    y0, x0 = crop_window(nh, nw, size, rng)
    K[0, 2] -= x0
    K[1, 2] -= y0
    return rgb[y0 : y0 + size, x0 : x0 + size], depth_mm[y0 : y0 + size, x0 : x0 + size], K


class RGBDPairs(Dataset[dict[str, Any]]):
    """(source, target) pairs within ``max_gap`` frames over a list of sequences (see the module doc).

    ``frames`` keeps, per sequence, only frames with index in it (e.g. a train/held-out split); ``sequences`` is a
    callable returning the sequences, called lazily in each process (arrays are not pickled to workers).
    """

    def __init__(
        self,
        sequences: Callable[[], list[Sequence]],
        *,
        size: int = 256,
        max_gap: int = 3,
        random_crop: bool = False,
        short_side: int | None = None,
        seed: int = 0,
        frames: Callable[[Sequence], set[int]] | None = None,
    ):
        self._factory = sequences
        self._sequences: list[Sequence] | None = None
        self._pid: int | None = None
        self.size, self.max_gap, self.random_crop, self.short_side = size, max_gap, random_crop, short_side
        self.seed = seed
        self.pairs: list[tuple[int, int, int]] = []
        for s, seq in enumerate(self.sequences):
            keep = frames(seq) if frames else set(range(seq.length))
            ok = [i for i in range(seq.length) if seq.poses[i] is not None and i in keep]
            okset = set(ok)
            self.pairs += [(s, i, j) for i in ok for j in range(i - max_gap, i + max_gap + 1) if j != i and j in okset]

    @property
    def sequences(self) -> list[Sequence]:
        if self._sequences is None or self._pid != os.getpid():  # a DataLoader worker: open its own arrays
            self._sequences, self._pid = self._factory(), os.getpid()
        return self._sequences

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_sequences"] = None  # reopened in the worker
        return state

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, index: int) -> dict[str, Any]:
        epoch, pair = divmod(index, len(self.pairs))
        s, i, j = self.pairs[pair]
        seq = self.sequences[s]
        rng = np.random.default_rng([self.seed, epoch, pair]) if self.random_crop else None
        state = rng.bit_generator.state if rng is not None else {}
        views = []
        for k in (i, j):
            if rng is not None:
                rng.bit_generator.state = state  # the same window in both frames
            views.append(view(seq, k, self.size, self.short_side, rng))
        (rgb_s, d_s, K), (rgb_t, d_t, _) = views
        pose_i, pose_j = seq.poses[i], seq.poses[j]
        assert pose_i is not None and pose_j is not None  # untracked frames make no pairs (__init__)
        T = relative_pose(pose_i, pose_j)
        T[:3, 3] /= 1000.0  # mm → m

        def rgb(x: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(x)).permute(2, 0, 1).float() / 255.0

        def depth(x: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(x.astype(np.float32) / 1000.0)[None]

        return {
            "src": rgb(rgb_s),
            "tgt": rgb(rgb_t),
            "depth_src": depth(d_s),
            "depth_tgt": depth(d_t),
            "valid_src": torch.from_numpy(d_s > 0)[None],
            "valid_tgt": torch.from_numpy(d_t > 0)[None],
            "K": torch.from_numpy(K.astype(np.float32)),
            "T_src_to_tgt": torch.from_numpy(T.astype(np.float32)),
            "sequence": seq.name,
            "src_index": i,
            "tgt_index": j,
        }


# -- sources -----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StoreSequence:
    """What a store says about one ZED recording with depth and poses: plain data, read from the manifests once
    (in the main process) and handed to DataLoader workers, which only open its arrays."""

    name: str
    frames: str  # array paths in data.zarr
    depth: str
    length: int
    frame_shape: tuple[int, int]
    K: np.ndarray
    poses: tuple[np.ndarray | None, ...]


def store_sequence_specs(
    store_root: str | os.PathLike[str], versions: dict[str, int] | None = None
) -> list[StoreSequence]:
    """ZED recordings of a store that have per-frame depth and poses (the left, rectified view), from the manifest
    tables at ``versions`` (``{table: Delta version}``; default the current ones). Call it in the main process:
    the Delta reader cannot run in a forked DataLoader worker."""
    from piv3etl.decode.zed_calib import StereoCalibration
    from piv3etl.derive.stereo import rectified_cameras
    from piv3etl.store.manifest import Manifests, require_store
    from piv3etl.store.zarr_store import ArrayStore

    root = require_store(store_root)
    manifests = Manifests(root / "manifests")
    store = ArrayStore(root)
    versions = versions or {}
    depth_rows = {
        r["cache_key"]: r
        for r in manifests.read("depth", version=versions.get("depth")).to_pylist()
        if r["kind"] == "depth_left" and r["index"] is None
    }
    poses: dict[str, dict[int, np.ndarray | None]] = {}
    for r in manifests.read("poses", version=versions.get("poses")).to_pylist():
        poses.setdefault(r["cache_key"], {})[r["frame_index"]] = (
            np.asarray(r["pose"], np.float64).reshape(4, 4) if r["tracked"] else None
        )
    out = []
    videos = manifests.read("videos", version=versions.get("videos")).to_pylist()
    for video in sorted(videos, key=lambda v: (v["scene"], v["source_path"])):
        d = depth_rows.get(video["cache_key"])
        if d is None or video["cache_key"] not in poses:
            continue
        frames, depth = store.open_array(video["array"]), store.open_array(d["array"])
        calib = StereoCalibration.from_dict(json.loads(d["calibration"]))
        K = rectified_cameras(calib, width=int(frames.shape[2]), height=int(frames.shape[1]))[0]
        by_frame = poses[video["cache_key"]]
        out.append(
            StoreSequence(
                name=f"{video['scene']}/{Path(video['source_path']).stem}",
                frames=video["array"],
                depth=d["array"],
                length=min(frames.shape[0], depth.shape[0]),
                frame_shape=(int(frames.shape[1]), int(frames.shape[2])),
                K=K,
                poses=tuple(by_frame.get(i) for i in range(frames.shape[0])),
            )
        )
    return out


def open_store_sequences(
    store_root: str | os.PathLike[str], specs: list[StoreSequence], cache_bytes: int = 256 << 20
) -> list[Sequence]:
    """The sequences of ``specs`` with their arrays opened in this process (safe in a DataLoader worker), read
    through ``TiledArray`` (only the tiles a window touches; one byte cache of ``cache_bytes`` for them all)."""
    from piv3etl.store.tiles import ByteCache, TiledArray
    from piv3etl.store.zarr_store import ArrayStore

    store = ArrayStore(store_root)
    zstore, cache = store.zarr_store(read_only=True), ByteCache(cache_bytes)

    def reader(path: str) -> Callable[[int, tuple[int, int, int, int] | None], np.ndarray]:
        return TiledArray(store.open_array(path), zstore, path, cache).read

    return [
        Sequence(
            name=s.name,
            length=s.length,
            frame_shape=s.frame_shape,
            K=s.K,
            poses=s.poses,
            read_rgb=reader(s.frames),
            read_depth_mm=reader(s.depth),
        )
        for s in specs
    ]


def store_sequences(store_root: str | os.PathLike[str], versions: dict[str, int] | None = None) -> list[Sequence]:
    """``store_sequence_specs`` opened here. As an ``RGBDPairs`` factory with DataLoader workers, use
    ``functools.partial(open_store_sequences, root, store_sequence_specs(root))`` instead (see there)."""
    return open_store_sequences(store_root, store_sequence_specs(store_root, versions))


def _cut(image: np.ndarray, window: tuple[int, int, int, int] | None) -> np.ndarray:
    return image if window is None else image[window[0] : window[1], window[2] : window[3]]


def read_open3d_log(path: Path) -> list[np.ndarray]:
    """Redwood/Open3D ``.log``: per frame a header line and a 4×4 camera-to-world matrix (metres)."""
    rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
    if len(rows) % 5:
        raise InputError(f"{path}: a .log trajectory has 5 lines per frame, found {len(rows)} lines")
    return [np.asarray(rows[k + 1 : k + 5], np.float64) for k in range(0, len(rows), 5)]


def read_tum_trajectory(path: Path) -> list[np.ndarray]:
    """TUM ``groundtruth.txt``: ``timestamp tx ty tz qx qy qz qw`` per line (camera-to-world, metres)."""
    poses = []
    for line in path.read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        _, tx, ty, tz, qx, qy, qz, qw = map(float, line.split()[:8])
        norm = np.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        x, y, z, w = qx / norm, qy / norm, qz / norm, qw / norm
        R = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, (tx, ty, tz)
        poses.append(T)
    return poses


def _frames_in(folder: Path) -> list[Path]:
    files = [p for p in folder.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg")]
    return sorted(files, key=lambda p: [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.stem)])


def folder_sequence(
    root: str | os.PathLike[str],
    *,
    K: np.ndarray | None = None,
    depth_scale: float = 1000.0,
    trajectory: str | None = None,
) -> Sequence:
    """An RGB-D folder: ``color/`` and ``depth/`` (16-bit, ``depth_scale`` units per metre: 1000 Open3D/Redwood,
    5000 TUM), a trajectory (``odometry.log``/``trajectory.log`` Open3D, or TUM ``groundtruth.txt``; first found
    unless named) and intrinsics ``K`` or ``intrinsics.json`` ({"fx", "fy", "cx", "cy"})."""
    root = Path(root)
    colour, depth = _frames_in(root / "color"), _frames_in(root / "depth")
    if not colour or len(colour) != len(depth):
        raise InputError(
            f"{root}: need color/ and depth/ with the same number of frames ({len(colour)} and {len(depth)})"
        )
    names = [trajectory] if trajectory else ["odometry.log", "trajectory.log", "groundtruth.txt"]
    path = next((root / n for n in names if (root / n).is_file()), None)
    if path is None:
        raise InputError(f"{root}: no trajectory ({', '.join(names)})")
    poses = read_tum_trajectory(path) if path.suffix == ".txt" else read_open3d_log(path)
    if len(poses) < len(colour):
        raise InputError(f"{path}: {len(poses)} poses for {len(colour)} frames")
    if K is None:
        meta = root / "intrinsics.json"
        if not meta.is_file():
            raise InputError(f"{root}: pass K or write intrinsics.json with fx, fy, cx, cy")
        k = json.loads(meta.read_text())
        K = np.array([[k["fx"], 0, k["cx"]], [0, k["fy"], k["cy"]], [0, 0, 1.0]])
    mm = [p.copy() for p in poses[: len(colour)]]
    for p in mm:
        p[:3, 3] *= 1000.0  # metres → mm, as the store's poses

    def read_depth(i: int, window: tuple[int, int, int, int] | None = None) -> np.ndarray:
        raw = cv2.imread(str(depth[i]), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.dtype != np.uint16:
            raise InputError(f"{depth[i]}: not a 16-bit depth PNG")
        raw = _cut(raw, window)
        return (
            raw if depth_scale == 1000.0 else np.clip(np.rint(raw * (1000.0 / depth_scale)), 0, 65535).astype(np.uint16)
        )

    def read_rgb(i: int, window: tuple[int, int, int, int] | None = None) -> np.ndarray:
        bgr = cv2.imread(str(colour[i]), cv2.IMREAD_COLOR)
        if bgr is None:
            raise InputError(f"{colour[i]}: unreadable image")
        return cv2.cvtColor(_cut(bgr, window), cv2.COLOR_BGR2RGB)

    first = cv2.imread(str(colour[0]), cv2.IMREAD_COLOR)
    if first is None:
        raise InputError(f"{colour[0]}: unreadable image")
    return Sequence(
        name=root.name,
        length=len(colour),
        frame_shape=first.shape[:2],
        K=np.asarray(K, np.float64),
        poses=tuple(mm),
        read_rgb=read_rgb,
        read_depth_mm=read_depth,
    )


def folder_sequences(roots: list[str | os.PathLike[str]], **kwargs: Any) -> list[Sequence]:
    """``folder_sequence`` of each root (a picklable factory for ``RGBDPairs`` with ``functools.partial``)."""
    return [folder_sequence(r, **kwargs) for r in roots]


def split_frames(fraction_held_out: float, part: str) -> Callable[[Sequence], set[int]]:
    """A frame filter: the first (1 − f) of each sequence for "train", the rest for "test" (held out)."""
    if part not in ("train", "test", "all"):
        raise ValueError(f"part must be train, test or all, got {part!r}")

    def keep(seq: Sequence) -> set[int]:
        cut = seq.length - max(1, int(round(seq.length * fraction_held_out)))
        if part == "all":
            return set(range(seq.length))
        return set(range(cut)) if part == "train" else set(range(cut, seq.length))

    return keep
