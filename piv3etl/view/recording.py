"""Log a store's video sets and photo pairs into a Rerun recording (``rerun`` is the optional ``view`` extra).

Shapes: RGB images (H, W, 3) uint8, depth (H, W) uint16 millimetres (0 = none), confidence (H, W) uint8 1–100,
poses (4, 4) camera-to-world in mm, homographies (3, 3) from-pixels → to-pixels (pixel centres at integers).
Images are shrunk to ``max_side`` (area filter) and sent JPEG-encoded; depth is shrunk by nearest neighbour and
never compressed lossily, so every logged depth value is one the store holds.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from piv3etl.store.zarr_store import ArrayStore, read_window
from piv3etl.view import entities as ent
from piv3etl.view.selection import PhotoPair, VideoSet


@dataclass(frozen=True)
class ViewOptions:
    every: int = 1  # log every Nth point of the aligned grid
    max_side: int = 960  # longest image side sent to the viewer, pixels
    jpeg_quality: int = 85

    def __post_init__(self) -> None:
        if self.every < 1 or self.max_side < 16 or not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"view options out of range: {self}")


def scale_for(width: int, height: int, max_side: int) -> float:
    return min(1.0, max_side / max(width, height))


def shown_size(width: int, height: int, scale: float) -> tuple[int, int]:
    """(width, height) of an image scaled by ``scale`` ≤ 1: what ``resized`` makes, and what a pinhole of the
    displayed depth must say."""
    if scale >= 1.0:
        return width, height
    return max(1, round(width * scale)), max(1, round(height * scale))


def resized(image: np.ndarray, scale: float, *, nearest: bool = False) -> np.ndarray:
    """``image`` (H, W[, C]) scaled by ``scale`` ≤ 1; nearest neighbour for measurements (depth, confidence)."""
    if scale >= 1.0:
        return image
    size = shown_size(image.shape[1], image.shape[0], scale)
    return cv2.resize(image, size, interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA)


def fit(image: np.ndarray, max_side: int, *, nearest: bool = False) -> tuple[np.ndarray, float]:
    """``image`` shrunk so its longest side is at most ``max_side``, and the scale used."""
    scale = scale_for(image.shape[1], image.shape[0], max_side)
    return resized(image, scale, nearest=nearest), scale


def pixel_scale(scale: float, scale_y: float | None = None) -> np.ndarray:
    """(3, 3) map from stored pixels to displayed pixels, pixel centres at integers in both."""
    sy = scale if scale_y is None else scale_y
    return np.array([[scale, 0.0, 0.5 * scale - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])


def confidence_colours(confidence: np.ndarray) -> np.ndarray:
    """(H, W) uint8 1–100 → (H, W, 3) RGB, turbo colour map (red = least trustworthy), 0 (no value) black."""
    scaled = (np.clip(confidence.astype(np.uint16), 0, 100) * 255 // 100).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    rgb[confidence == 0] = 0
    return rgb


class ArrayReader:
    """Reads frames and images from the store's Zarr arrays, opening each array once."""

    def __init__(self, store: str | os.PathLike[str] | Any):
        self._arrays = ArrayStore.open(store, create=False)
        self._open: dict[str, Any] = {}

    def _array(self, path: str) -> Any:
        if path not in self._open:
            self._open[path] = self._arrays.open_array(path)
        return self._open[path]

    def read(self, path: str, frame: int | None = None) -> np.ndarray:
        return read_window(self._array(path), frame)

    def frame_size(self, path: str) -> tuple[int, int]:
        """(width, height) of the frames or image of the array at ``path``, from its metadata."""
        height, width = self._array(path).shape[-2:]
        return int(width), int(height)


def _markdown_table(rows: list[dict[str, Any]], columns: list[str]) -> str:
    def cell(value: Any) -> str:
        if isinstance(value, float):
            return f"{value:.3f}"
        if isinstance(value, (list, tuple)):
            return ", ".join(map(str, value)) or "–"
        return "–" if value is None else str(value).replace("|", "\\|")

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(r.get(c)) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


ALIGNMENT_COLUMNS = ["camera", "method", "offset_s", "offset_frames", "confidence", "status", "flags", "message"]


def log_video_set(rec: Any, vs: VideoSet, reader: ArrayReader, opts: ViewOptions) -> dict[str, int]:
    """Every ``opts.every``-th point of the set's aligned grid; returns the number of frames logged per entity."""
    import rerun as rr

    scene = vs.scene
    rec.log(
        ent.alignment_doc(scene),
        rr.TextDocument(
            f"## {scene}: alignment\n\n" + _markdown_table(list(vs.alignment), ALIGNMENT_COLUMNS),
            media_type="text/markdown",
        ),
        static=True,
    )
    counts: dict[str, int] = {}
    by_grid = {camera: {f.aligned_index: f for f in clip.frames} for camera, clip in vs.clips.items()}
    zed = vs.zed
    poses = dict(zed.poses) if zed else {}
    if zed is not None and zed.intrinsics is not None:
        _log_zed_geometry(rec, vs, reader, opts)
    grid = max([vs.grid_frames, *(max(g) + 1 for g in by_grid.values() if g)])
    for i in range(0, grid, opts.every):
        for camera, frames in by_grid.items():
            frame = frames.get(i)
            if frame is None:
                continue
            rec.reset_time()
            rec.set_time(ent.ALIGNED, sequence=i)
            rec.set_time(ent.pts_timeline(camera), duration=frame.pts_s)
            clip = vs.clips[camera]
            logged = _log_frame(rec, vs, camera, clip.array, frame, reader, opts, poses)
            for path in logged:
                counts[path] = counts.get(path, 0) + 1
    rec.reset_time()
    return counts


def _log_frame(
    rec: Any,
    vs: VideoSet,
    camera: str,
    array: str,
    frame: Any,
    reader: ArrayReader,
    opts: ViewOptions,
    poses: dict[int, np.ndarray],
) -> list[str]:
    import rerun as rr

    scene, logged = vs.scene, []

    def image(path: str, pixels: np.ndarray) -> None:
        rec.log(path, rr.Image(fit(pixels, opts.max_side)[0]).compress(jpeg_quality=opts.jpeg_quality))
        logged.append(path)

    target = ent.zed_eye(scene, "left") if camera == "zed" else ent.camera_image(scene, camera)
    image(target, reader.read(array, frame.array_index))
    for axis, value in (("x", frame.motion_x), ("y", frame.motion_y)):
        if value is not None:
            rec.log(ent.motion(scene, camera, axis), rr.Scalars(float(value)))
    if frame.dropped_before or frame.flags:
        text = f"{camera} frame {frame.frame_index} (t = {frame.pts_s:.3f} s)"
        if frame.dropped_before:
            text += f": {frame.dropped_before} frame(s) missing before it"
        if frame.flags:
            text += f"; flags: {', '.join(frame.flags)}"
        rec.log(ent.timing_log(scene), rr.TextLog(text, level="WARN"))
    zed = vs.zed
    if camera != "zed" or zed is None:
        return logged
    if zed.right:
        image(ent.zed_eye(scene, "right"), reader.read(zed.right, frame.array_index))
    if zed.confidence:
        conf, _ = fit(reader.read(zed.confidence, frame.array_index), opts.max_side, nearest=True)
        image(ent.zed_confidence(scene), confidence_colours(conf))
    if zed.depth:
        depth, _ = fit(reader.read(zed.depth, frame.array_index), opts.max_side, nearest=True)
        rec.log(ent.zed_depth(scene), rr.DepthImage(depth, meter=1000.0))
        logged.append(ent.zed_depth(scene))
    pose = poses.get(frame.frame_index)
    if pose is not None:
        rec.log(ent.zed_camera(scene), rr.Transform3D(translation=pose[:3, 3] / 1000.0, mat3x3=pose[:3, :3]))
        logged.append(ent.zed_camera(scene))
    return logged


def _log_zed_geometry(rec: Any, vs: VideoSet, reader: ArrayReader, opts: ViewOptions) -> None:
    """Static: the world's axes, the pinhole of the displayed depth, and the whole camera path (metres)."""
    import rerun as rr

    zed = vs.zed
    assert zed is not None and zed.intrinsics is not None and zed.size is not None and zed.depth is not None
    # The intrinsics belong to the calibration's image size; the depth is stored at its own and displayed smaller.
    width, height = reader.frame_size(zed.depth)
    stored = pixel_scale(width / zed.size[0], height / zed.size[1]) @ zed.intrinsics
    scale = scale_for(width, height, opts.max_side)
    k = pixel_scale(scale) @ stored
    shown = shown_size(width, height, scale)
    rec.log(ent.world(vs.scene), rr.ViewCoordinates.RDF, static=True)
    rec.log(
        ent.zed_camera(vs.scene),
        rr.Pinhole(image_from_camera=k, resolution=list(shown), camera_xyz=rr.ViewCoordinates.RDF),
        static=True,
    )
    if zed.poses:
        path = np.array([pose[:3, 3] for _, pose in zed.poses]) / 1000.0
        rec.log(ent.trajectory(vs.scene), rr.LineStrips3D([path], radii=0.005), static=True)


QUALITY_COLUMNS = ["camera", "flags", "sharpness", "width", "height", "source_path"]
REGISTRATION_COLUMNS = ["camera_from", "camera_to", "status", "reason", "uncertainty_px", "inliers", "overlap"]


def pair_sequence(pairs: list[PhotoPair]) -> list[int]:
    """The ``pair_index`` timeline value of each pair: its number, or its position when not numeric."""
    numeric = all(p.pair_index.isdigit() for p in pairs)
    values = [int(p.pair_index) if numeric else i for i, p in enumerate(pairs)]
    return values if len(set(values)) == len(values) else list(range(len(pairs)))


def log_photo_pairs(rec: Any, pairs: list[PhotoPair], reader: ArrayReader, opts: ViewOptions) -> dict[str, int]:
    """One ``pair_index`` step per pair: each camera's photo, its quality flags, the registrations of the pair
    and, over the target camera's photo, the source photo warped into its pixels."""
    import rerun as rr

    counts: dict[str, int] = {}
    shown_before: set[str] = set()
    for pair, step in zip(pairs, pair_sequence(pairs)):
        rec.reset_time()
        rec.set_time(ent.PAIR, sequence=step)
        shown: set[str] = set()
        displayed: dict[str, tuple[np.ndarray, float]] = {}
        for camera, shot in sorted(pair.shots.items()):
            small, scale = fit(reader.read(shot.array), opts.max_side)
            displayed[camera] = (small, scale)
            rec.log(ent.photo(camera), rr.Image(small).compress(jpeg_quality=opts.jpeg_quality))
            shown.add(ent.photo(camera))
        for reg in pair.registrations:
            source, target = displayed.get(reg["camera_from"]), displayed.get(reg["camera_to"])
            if reg["homography"] is None or source is None or target is None:
                continue
            h = (
                pixel_scale(target[1])
                @ np.asarray(reg["homography"]).reshape(3, 3)
                @ np.linalg.inv(pixel_scale(source[1]))
            )
            path = ent.warped(reg["camera_to"], reg["camera_from"])
            rec.log(path, rr.Image(_warped_layer(source[0], h, target[0].shape), draw_order=10.0))
            shown.add(path)
        rows = [{**vars(s), "flags": s.flags or ("none",)} for _, s in sorted(pair.shots.items())]
        rec.log(
            ent.PHOTO_QUALITY,
            rr.TextDocument(
                f"## scene {pair.scene}, pair {pair.pair_index}\n\n" + _markdown_table(rows, QUALITY_COLUMNS),
                media_type="text/markdown",
            ),
        )
        rec.log(
            ent.PHOTO_REGISTRATION,
            rr.TextDocument(
                _markdown_table(list(pair.registrations), REGISTRATION_COLUMNS)
                if pair.registrations
                else "not registered (run `piv3etl register`)",
                media_type="text/markdown",
            ),
        )
        for path in shown_before - shown:  # a camera or overlay absent from this pair must not linger
            rec.log(path, rr.Clear(recursive=False))
        for path in shown:
            counts[path] = counts.get(path, 0) + 1
        shown_before = shown
    rec.reset_time()
    return counts


def _warped_layer(image: np.ndarray, h: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """(H, W, 4) RGBA: ``image`` mapped by ``h`` into an (H, W) frame, half transparent where it lands and fully
    transparent elsewhere, so the photo under it shows through."""
    size = (shape[1], shape[0])
    rgb = cv2.warpPerspective(image, h, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    mask = cv2.warpPerspective(np.full(image.shape[:2], 128, np.uint8), h, size, flags=cv2.INTER_NEAREST)
    return np.dstack([rgb, mask])
