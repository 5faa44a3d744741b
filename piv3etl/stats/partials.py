"""Mergeable partial statistics: integer counts over fixed bins, so partials of any split of the data add up to
the statistic of the whole (histograms are monoids under ``+``). Pure functions over numpy blocks."""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import cv2
import numpy as np

from piv3etl.config import StatsConfig

COLOUR_STATISTICS = ("red", "green", "blue", "hue", "saturation", "value")
Partial = dict[str, np.ndarray]  # statistic → int64 counts per bin


def bin_edges(statistic: str, cfg: StatsConfig) -> np.ndarray:
    """Bin edges of ``statistic`` (len = bins + 1): 8-bit values, hue degrees, 0–1, or depth mm."""
    if statistic in ("red", "green", "blue"):
        return np.arange(257, dtype=np.float64)
    if statistic == "hue":
        return np.linspace(0.0, 360.0, cfg.hue_bins + 1)
    if statistic == "saturation":
        return np.linspace(0.0, 1.0, cfg.saturation_bins + 1)
    if statistic == "value":
        return np.linspace(0.0, 1.0, cfg.value_bins + 1)
    if statistic == "depth_mm":
        return np.arange(cfg.depth_min_mm, cfg.depth_max_mm + 1, cfg.depth_bin_mm, dtype=np.float64)
    raise ValueError(f"unknown statistic {statistic!r}")


def _bin_unit(values: np.ndarray, bins: int) -> np.ndarray:
    """Counts of 0–1 values in ``bins`` equal bins [lo, hi); 1.0 falls in the last bin.

    The small epsilon puts values that are on an edge in exact arithmetic (60° yellow, S = 0.5) but a float32
    rounding below it into the upper bin, as [lo, hi) says; 8-bit inputs never lie that close below an edge.
    """
    index = np.minimum((values.astype(np.float64) * bins + 1e-5).astype(np.intp), bins - 1)
    return np.bincount(index, minlength=bins).astype(np.int64)


def colour_partial(rgb: np.ndarray, cfg: StatsConfig) -> Partial:
    """Counts of one (H, W, 3) or (N, H, W, 3) uint8 RGB block (any block of an image or of frames)."""
    if rgb.dtype != np.uint8 or rgb.shape[-1] != 3:
        raise ValueError(f"colour statistics need uint8 RGB (…, 3), got {rgb.dtype} {rgb.shape}")
    flat = rgb.reshape(-1, 3)
    out = {
        name: np.bincount(flat[:, c], minlength=256).astype(np.int64) for c, name in enumerate(("red", "green", "blue"))
    }
    # Float HSV (H in degrees 0–360, S and V 0–1): OpenCV's 8-bit HSV quantises hue to 1.4° or 2° steps.
    scaled = flat.reshape(1, -1, 3).astype(np.float32) * np.float32(1 / 255)
    hsv = cv2.cvtColor(scaled, cv2.COLOR_RGB2HSV).reshape(-1, 3)
    out["saturation"] = _bin_unit(hsv[:, 1], cfg.saturation_bins)
    out["value"] = _bin_unit(hsv[:, 2], cfg.value_bins)
    coloured = (hsv[:, 1] > cfg.hue_min_saturation) & (hsv[:, 2] > cfg.hue_min_value)
    out["hue"] = _bin_unit(hsv[coloured, 0] / 360.0, cfg.hue_bins)
    return out


def depth_partial(depth_mm: np.ndarray, cfg: StatsConfig) -> tuple[Partial, int, int]:
    """(histogram of valid depth, valid pixels, pixels) of a uint16 mm block; 0 = invalid, as ingest writes it.

    Valid depth outside [depth_min_mm, depth_max_mm) (possible only with other stereo limits) is counted as
    valid but falls outside the histogram, so the histogram's total can be below ``valid``.
    """
    if depth_mm.dtype != np.uint16:
        raise ValueError(f"depth statistics need uint16 millimetres, got {depth_mm.dtype}")
    flat = depth_mm.ravel()
    valid = flat[flat > 0]
    inside = valid[(valid >= cfg.depth_min_mm) & (valid < cfg.depth_max_mm)]
    bins = (cfg.depth_max_mm - cfg.depth_min_mm) // cfg.depth_bin_mm
    hist = np.bincount((inside.astype(np.int64) - cfg.depth_min_mm) // cfg.depth_bin_mm, minlength=bins)
    return {"depth_mm": hist.astype(np.int64)}, int(valid.size), int(flat.size)


def merge(parts: Iterable[Mapping[str, np.ndarray]]) -> Partial:
    """Bin-wise sum of partials (statistics missing from some partials count as zeros there)."""
    out: Partial = {}
    for part in parts:
        for name, counts in part.items():
            counts = np.asarray(counts, np.int64)
            if name in out:
                if out[name].shape != counts.shape:
                    raise ValueError(
                        f"cannot merge {name!r} histograms of {out[name].size} and {counts.size} bins "
                        "(computed with different bin settings)"
                    )
                out[name] = out[name] + counts
            else:
                out[name] = counts.copy()
    return out
