"""Per-feature statistics in LeRobot's form (``min``, ``max``, ``mean``, ``std``, ``count``, ``q01`` … ``q99``),
per episode while it is written and aggregated over episodes for ``meta/stats.json``.

Images as LeRobot computes them: per channel, values in [0, 1], shape (C, 1, 1), over a sample of frames
(≤ ``IMAGE_SAMPLE_FRAMES``, evenly spaced; pixels strided to ≤ ~150 px a side), ``count`` = frames sampled.
uint8 and uint16 images are counted in exact histograms, so the quantiles are exact for the sample. Depth maps keep
their unit (mm; 0 = no depth counts as a value, as LeRobot's own computation would count it).
"""

from __future__ import annotations

from typing import Any

import numpy as np

QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
IMAGE_SAMPLE_FRAMES = 100
IMAGE_SAMPLE_SIDE = 150


def sampled_frames(length: int) -> set[int]:
    """Which of ``length`` frames an image feature's statistics look at."""
    if length <= IMAGE_SAMPLE_FRAMES:
        return set(range(length))
    return {int(i) for i in np.linspace(0, length - 1, IMAGE_SAMPLE_FRAMES).round()}


class ImageStats:
    """Streaming per-channel statistics of uint8 (scaled to [0, 1]) or uint16 (kept as is) frames."""

    def __init__(self, channels: int, dtype: np.dtype[Any]):
        self.scale = 255.0 if dtype == np.uint8 else 1.0
        self.bins = 256 if dtype == np.uint8 else 65536
        self.hist = np.zeros((channels, self.bins), dtype=np.int64)
        self.frames = 0

    def add(self, image: np.ndarray) -> None:
        step = max(1, int(np.ceil(max(image.shape[:2]) / IMAGE_SAMPLE_SIDE)))
        sample = image[::step, ::step].reshape(-1, self.hist.shape[0])
        for c in range(self.hist.shape[0]):
            self.hist[c] += np.bincount(sample[:, c], minlength=self.bins)
        self.frames += 1

    def result(self) -> dict[str, np.ndarray]:
        values = np.arange(self.bins, dtype=np.float64) / self.scale
        n = self.hist.sum(axis=1)
        mean = (self.hist * values).sum(axis=1) / n
        var = (self.hist * values**2).sum(axis=1) / n - mean**2
        cdf = np.cumsum(self.hist, axis=1) / n[:, None]
        out = {
            "min": np.array([values[np.flatnonzero(h)[0]] for h in self.hist]),
            "max": np.array([values[np.flatnonzero(h)[-1]] for h in self.hist]),
            "mean": mean,
            "std": np.sqrt(np.maximum(var, 0.0)),
            **{k: np.array([values[np.searchsorted(c, q)] for c in cdf]) for k, q in QUANTILES.items()},
        }
        shaped = {k: v.reshape(-1, 1, 1) for k, v in out.items()}
        return {**shaped, "count": np.array([self.frames])}


def vector_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """Statistics of an (N, D) or (N,) numeric column over its N rows (D per-dimension values)."""
    data = np.asarray(values, dtype=np.float64)
    data = data.reshape(len(data), -1)
    return {
        "min": data.min(axis=0),
        "max": data.max(axis=0),
        "mean": data.mean(axis=0),
        "std": data.std(axis=0),
        **{k: np.quantile(data, q, axis=0) for k, q in QUANTILES.items()},
        "count": np.array([len(data)]),
    }


def aggregate(per_episode: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """One feature's statistics over episodes: min of minima, max of maxima, count-weighted mean and quantiles
    (quantiles cannot be merged exactly from their values; the weighted mean is what LeRobot's aggregation uses),
    the pooled standard deviation."""
    counts = np.array([float(s["count"][0]) for s in per_episode])
    w = counts / counts.sum()

    def weighted(key: str) -> np.ndarray:
        return np.sum([wi * np.asarray(s[key], np.float64) for wi, s in zip(w, per_episode)], axis=0)

    mean = weighted("mean")
    second = np.sum(
        [wi * (np.asarray(s["std"]) ** 2 + np.asarray(s["mean"]) ** 2) for wi, s in zip(w, per_episode)], axis=0
    )
    return {
        "min": np.min([s["min"] for s in per_episode], axis=0),
        "max": np.max([s["max"] for s in per_episode], axis=0),
        "mean": mean,
        "std": np.sqrt(np.maximum(second - mean**2, 0.0)),
        **{k: weighted(k) for k in QUANTILES},
        "count": np.array([int(counts.sum())]),
    }


def to_json(stats: dict[str, np.ndarray]) -> dict[str, Any]:
    return {k: np.asarray(v).tolist() for k, v in stats.items()}


def from_json(stats: dict[str, Any]) -> dict[str, np.ndarray]:
    return {k: np.asarray(v) for k, v in stats.items()}
