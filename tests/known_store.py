"""Build a store whose content is known exactly (colours, capture times, depth validity, flags), written through
the same ArrayStore/Manifests write path ingest uses, so statistics can be checked to the pixel; and a store of
two photo pairs with a known homography (one pair mismatched) for registration."""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path

import cv2
import numpy as np

from piv3etl.config import StoreConfig
from piv3etl.records import new_run_id
from piv3etl.sample.views import photo
from piv3etl.store.manifest import Manifests
from piv3etl.store.zarr_store import ArrayStore


@dataclass
class KnownImage:
    scene: str
    camera: str
    rgb: np.ndarray
    capture_time: datetime | None = None
    flags: tuple[str, ...] = ()
    depth: tuple[np.ndarray, np.ndarray] | None = None  # (left, right) uint16 mm, a ZED pair


@dataclass
class KnownVideo:
    scene: str
    camera: str
    frames: np.ndarray  # (T, H, W, 3) uint8
    recorded_at: datetime | None = None
    frame_flags: list[tuple[str, ...]] = field(default_factory=list)
    depth: np.ndarray | None = None  # (T, H, W) uint16 mm


def _key(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def _array_row(info, key: str, run_id: str) -> dict:
    return {**asdict(info), "source_sha256": key, "cache_key": key, "run_id": run_id}


def _depth_row(
    scene: str, camera: str, kind: str, path: str, valid_fraction: float, source: str, key: str, run_id: str
) -> dict:
    return {
        "scene": scene,
        "camera": camera,
        "index": None,
        "kind": kind,
        "array": path,
        "valid_fraction": valid_fraction,
        "median_depth_mm": None,
        "source_left": source,
        "source_right": source,
        "calibration_path": "calib.txt",
        "calibration_sha256": "0" * 64,
        "calibration": "{}",
        "resolution": "test",
        "focal_px": 100.0,
        "baseline_mm": 120.0,
        "num_disparities": 64,
        "inputs_rectified": True,
        "stereo_params": "{}",
        "cache_key": key,
        "run_id": run_id,
    }


def build_store(
    root: Path,
    images: list[KnownImage],
    videos: list[KnownVideo] = (),
    *,
    tag: str = "",
    cfg: StoreConfig | None = None,
) -> str:
    """Write ``images`` and ``videos`` into the store at ``root`` (created if needed) as one run; returns its id.
    ``tag`` makes keys distinct when called again on the same store (a second "ingest")."""
    cfg = cfg or StoreConfig(fsync=False)
    store = ArrayStore.open(root)
    manifests = Manifests(root / "manifests")
    run_id = new_run_id()
    rows: dict[str, list[dict]] = {"arrays": [], "images": [], "videos": [], "frames": [], "depth": []}
    for i, im in enumerate(images):
        key = _key(f"{tag}image{i}{im.scene}{im.camera}")
        source = f"IMAGE_DATA/{im.camera}/{im.scene}_{i}{tag}.png"
        path = f"images/{im.camera}/{im.scene}/img{i}{tag}-{key[:10]}"
        with store.stage(path, {"scene": im.scene}, cfg) as staged:
            infos = [staged.write("image", im.rgb, kind="image", dims=("y", "x", "c"))]
            if im.depth is not None:
                for name, d in zip(("depth_left", "depth_right"), im.depth):
                    infos.append(staged.write(name, d, kind="depth", dims=("y", "x"), attributes={"units": "mm"}))
                    rows["depth"].append(
                        _depth_row(
                            im.scene, im.camera, name, f"{path}/{name}", float((d > 0).mean()), source, key, run_id
                        )
                    )
            staged.commit()
        rows["arrays"] += [_array_row(info, key, run_id) for info in infos]
        rows["images"].append(
            {
                "scene": im.scene,
                "camera": im.camera,
                "pair_index": im.scene,
                "source_path": source,
                "source_sha256": key,
                "source_format": "png",
                "array": f"{path}/image",
                "height": im.rgb.shape[0],
                "width": im.rgb.shape[1],
                "capture_time": im.capture_time,
                "capture_time_source": "exif" if im.capture_time else "none",
                "flags": list(im.flags),
                "sharpness": 100.0,
                "clipped_fraction": 0.0,
                "color_cast": 0.0,
                "mean_luma": 0.5,
                "cache_key": key,
                "run_id": run_id,
            }
        )
    for i, v in enumerate(videos):
        key = _key(f"{tag}video{i}{v.scene}{v.camera}")
        source = f"VIDEO_DATA/RAW/{v.scene}/{v.camera}_{i}{tag}.mp4"
        path = f"videos/{v.camera}/{v.scene}/vid{i}{tag}-{key[:10]}"
        t, h, w, _ = v.frames.shape
        with store.stage(path, {"scene": v.scene}, cfg) as staged:
            streams = [
                staged.stream(
                    "frames",
                    (h, w, 3),
                    kind="frames",
                    dims=("t", "y", "x", "c"),
                    frames_per_shard=8,
                    attributes={},
                    writer=None,
                )
            ]
            if v.depth is not None:
                streams.append(
                    staged.stream(
                        "depth",
                        (h, w),
                        kind="depth",
                        dims=("t", "y", "x"),
                        frames_per_shard=8,
                        attributes={"units": "mm"},
                        writer=None,
                        dtype=np.uint16,
                    )
                )
            valid = 0
            for k in range(t):  # frame by frame: `frames`/`depth` may be made on demand
                streams[0].append(v.frames[k])
                if v.depth is not None:
                    d = v.depth[k]
                    valid += int((d > 0).sum())
                    streams[1].append(d)
            infos = [s.close() for s in streams]
            staged.commit()
        rows["arrays"] += [_array_row(info, key, run_id) for info in infos]
        if v.depth is not None:
            rows["depth"].append(
                _depth_row(v.scene, v.camera, "depth_left", f"{path}/depth", valid / (t * h * w), source, key, run_id)
            )
        rows["videos"].append(
            {
                "scene": v.scene,
                "camera": v.camera,
                "source_path": source,
                "source_sha256": key,
                "codec": "h264",
                "width": w,
                "height": h,
                "source_width": w,
                "source_height": h,
                "rotation": 0.0,
                "fps": 30.0,
                "duration_s": t / 30,
                "frame_count": t,
                "has_audio": False,
                "array": f"{path}/frames",
                "decoder_warnings": [],
                "recorded_at": v.recorded_at,
                "recorded_at_source": "container" if v.recorded_at else None,
                "cache_key": key,
                "run_id": run_id,
            }
        )
        flags = v.frame_flags or [()] * t
        rows["frames"] += [
            {
                "scene": v.scene,
                "camera": v.camera,
                "source_path": source,
                "frame_index": k,
                "pts_s": k / 30,
                "array": f"{path}/frames",
                "array_index": k,
                "aligned_index": None,
                "flags": list(flags[k]),
                "dropped_before": 0,
                "checksum": f"{k:08X}",
                "cache_key": key,
                "run_id": run_id,
            }
            for k in range(t)
        ]
    manifests.stage_unit(run_id, "known", rows)
    store.consolidate()
    manifests.commit_pending(run_id)
    return run_id


def registration_store(root: Path) -> tuple[np.ndarray, np.ndarray]:
    """A 'canon' photo and a 'zed' view of it at half the resolution, shifted and slightly rotated."""
    high = cv2.resize(photo("astronaut"), (1024, 1024), interpolation=cv2.INTER_CUBIC)
    A = cv2.getRotationMatrix2D((512, 512), 2.0, 0.5)  # canon → zed pixels
    A[:, 2] += (180 - 512 + 7, 180 - 512 - 5)  # the canon centre lands near the zed centre
    H_to_zed = np.vstack([A, [0, 0, 1]])
    low = cv2.warpPerspective(high, H_to_zed, (360, 360), flags=cv2.INTER_AREA)
    low = np.clip(low * np.array([0.8, 1.0, 1.1]) + np.array([10, 0, -5]), 0, 255).astype(np.uint8)  # its colours
    build_store(
        root,
        [
            KnownImage("000001", "canon", high, datetime(2019, 7, 12, 10)),
            KnownImage("000001", "zed", low, datetime(2019, 7, 12, 10)),
            KnownImage("000002", "canon", photo("coffee"), datetime(2019, 7, 12, 11)),
            KnownImage("000002", "zed", photo("chelsea"), datetime(2019, 7, 12, 11)),
        ],
    )  # mismatched
    return np.linalg.inv(H_to_zed), high
