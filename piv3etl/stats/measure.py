"""Statistics of one stored array, streamed chunk by chunk: memory is bounded by a chunk, not by the array.

Images are read in bands of whole chunk rows; recordings one time-chunk at a time, and of those only the sampled
frames (every ``video_every``-th). Depth maps of recordings are all read (density is per frame).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import zarr

from piv3etl.config import StatsConfig
from piv3etl.detect.base import Detection, Detector
from piv3etl.stats.partials import Partial, colour_partial, depth_partial, merge


def image_bands(arr: zarr.Array[Any]) -> Iterator[np.ndarray]:
    """(h, W, …) bands of an (H, W, …) array, each a whole row of (inner) chunks."""
    step = arr.chunks[0]  # inner chunks of a shard are readable on their own
    for y in range(0, arr.shape[0], step):
        yield np.asarray(arr[y : y + step])


def sampled_frames(arr: zarr.Array[Any], every: int) -> Iterator[tuple[int, np.ndarray]]:
    """(index, frame) for every ``every``-th frame of a (T, …) array; each time-chunk is decoded once."""
    step = arr.chunks[0]  # inner chunks of a shard are readable on their own
    for t0 in range(0, arr.shape[0], step):
        t1 = min(t0 + step, arr.shape[0])
        first = -(-t0 // every) * every  # first multiple of `every` at or after t0
        wanted = list(range(first, t1, every))
        if not wanted:
            continue
        block = np.asarray(arr.oindex[np.asarray(wanted)]) if len(wanted) < t1 - t0 else np.asarray(arr[t0:t1])
        for i, t in enumerate(wanted):
            yield t, block[i]


def time_blocks(arr: zarr.Array[Any]) -> Iterator[tuple[int, np.ndarray]]:
    """(t0, block) over a (T, …) array, one time-chunk at a time."""
    step = arr.chunks[0]  # inner chunks of a shard are readable on their own
    for t0 in range(0, arr.shape[0], step):
        yield t0, np.asarray(arr[t0 : t0 + step])


def colour_of_image(arr: zarr.Array[Any], cfg: StatsConfig) -> Partial:
    return merge(colour_partial(band, cfg) for band in image_bands(arr))


def colour_of_frames(arr: zarr.Array[Any], cfg: StatsConfig) -> tuple[Partial, int]:
    """Colour counts of the sampled frames, and how many frames were sampled."""
    parts, n = [], 0
    for _, frame in sampled_frames(arr, cfg.video_every):
        parts.append(colour_partial(frame, cfg))
        n += 1
    return merge(parts), n


def depth_of_map(arr: zarr.Array[Any], cfg: StatsConfig) -> tuple[Partial, int, int]:
    """(histogram, valid, total) of one (H, W) depth map."""
    hist, valid, total = [], 0, 0
    for band in image_bands(arr):
        h, v, t = depth_partial(band, cfg)
        hist.append(h)
        valid, total = valid + v, total + t
    return merge(hist), valid, total


def depth_of_frames(arr: zarr.Array[Any], cfg: StatsConfig) -> tuple[Partial, list[tuple[int, int, int]]]:
    """(histogram over all frames, [(frame, valid, total)]) of a (T, H, W) depth array."""
    hist, per_frame = [], []
    for t0, block in time_blocks(arr):
        for i, frame in enumerate(block):
            h, v, t = depth_partial(frame, cfg)
            hist.append(h)
            per_frame.append((t0 + i, v, t))
    return merge(hist), per_frame


def detect_frames(arr: zarr.Array[Any], detector: Detector, every: int) -> tuple[list[tuple[int, Detection]], int]:
    """Detections in every ``every``-th frame of a (T, H, W, 3) array, and the number of frames run."""
    found: list[tuple[int, Detection]] = []
    n = 0
    for t, frame in sampled_frames(arr, every):
        found.extend((t, d) for d in detector.detect(frame))
        n += 1
    return found, n
