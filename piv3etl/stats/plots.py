"""PNG figures of the summary tables, in the spirit of the PIV3CAMS paper's figures (matplotlib, Agg backend)."""

from __future__ import annotations

import io
from collections import defaultdict
from typing import Any

import matplotlib

matplotlib.use("Agg")  # no display here, and none on workers
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pyarrow as pa  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

CHANNEL_COLOURS = {"red": "#d62728", "green": "#2ca02c", "blue": "#1f77b4"}
CAMERA_ORDER = ("canon", "p20", "zed", "unknown")


def _save(fig: Figure, path: Any) -> str:
    """Write the figure as one whole PNG object at ``path`` (a local path or a store ``Location``)."""
    from piv3etl.store.location import as_location

    sink = io.BytesIO()
    fig.savefig(sink, format="png", dpi=100)  # no bbox_inches="tight": it draws the figure twice
    plt.close(fig)
    target = as_location(path)
    target.write_bytes(sink.getvalue())
    return target.url


def _empty(ax: Axes, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="0.4")
    ax.set_xticks([])
    ax.set_yticks([])


def time_of_day_figure(table: pa.Table) -> Figure:
    rows = table.to_pylist()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.2), sharey=True, layout="constrained")
    for ax, media in zip(axes, ("image", "video")):
        counts = np.zeros(24, int)
        for r in rows:
            if r["media"] == media:
                counts[r["hour"]] = r["scenes"]
        ax.bar(np.arange(24), counts, width=0.85, color="#4c72b0")
        ax.set_title(f"{media} scenes per hour of day")
        ax.set_xlabel("hour (camera clock)")
        ax.set_xticks(range(0, 24, 3))
        if not counts.any():
            ax.text(0.5, 0.5, "no capture times", ha="center", va="center", transform=ax.transAxes, color="0.4")
    axes[0].set_ylabel("scenes")
    return fig


def colour_figure(table: pa.Table) -> Figure:
    """Per camera (rows): RGB channel histograms and the hue, saturation and value distributions (columns)."""
    groups: dict[tuple[str, str], dict[str, list[dict[str, Any]]]] = defaultdict(lambda: defaultdict(list))
    for r in table.to_pylist():
        groups[(r["camera"], r["media"])][r["statistic"]].append(r)
    keys = sorted(groups, key=lambda k: (CAMERA_ORDER.index(k[0]) if k[0] in CAMERA_ORDER else 9, k[1]))
    fig, axes = plt.subplots(
        max(len(keys), 1), 4, figsize=(14, 2.4 * max(len(keys), 1)), squeeze=False, layout="constrained"
    )
    if not keys:
        for ax in axes[0]:
            _empty(ax, "no colour statistics")
    for row, key in enumerate(keys):
        stats = groups[key]
        ax = axes[row, 0]
        for channel, colour in CHANNEL_COLOURS.items():
            bins = sorted(stats.get(channel, []), key=lambda r: r["bin"])
            ax.plot([b["lo"] for b in bins], [b["fraction"] for b in bins], color=colour, lw=1)
        ax.set_title(f"{key[0]} {key[1]}s: RGB")
        for col, statistic in enumerate(("hue", "saturation", "value"), start=1):
            ax = axes[row, col]
            bins = sorted(stats.get(statistic, []), key=lambda r: r["bin"])
            if not bins:
                _empty(ax, "no data")
                continue
            lo = np.array([b["lo"] for b in bins])
            width = bins[0]["hi"] - bins[0]["lo"]
            colours: Any
            if statistic == "hue":
                colours = matplotlib.colors.hsv_to_rgb(
                    np.stack([(lo + width / 2) / 360, np.ones(len(lo)), np.ones(len(lo))], axis=1)
                )
            else:
                colours = "0.45"
            ax.bar(lo, [b["fraction"] for b in bins], width=width, align="edge", color=colours)
            ax.set_title(f"{key[0]} {key[1]}s: {statistic}")
    return fig


def depth_figure(density: list[dict[str, Any]], histogram: pa.Table) -> Figure:
    """Left: histogram of the valid-pixel fraction of every analysed depth map; right: depth histogram."""
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.2), layout="constrained")
    fractions = defaultdict(list)
    for r in density:
        fractions[f"{r['camera']} {r['media']}s"].append(r["valid_fraction"])
    if fractions:
        left.hist(list(fractions.values()), bins=np.linspace(0, 1, 21), label=list(fractions), stacked=True)
        left.legend(fontsize=8)
    else:
        _empty(left, "no depth maps")
    left.set_title("depth-map density")
    left.set_ylabel("depth maps")
    left.set_xlabel("valid fraction")
    by = defaultdict(list)
    for r in histogram.to_pylist():
        by[f"{r['camera']} {r['media']}"].append(r)
    for label, bins in by.items():
        bins.sort(key=lambda r: r["bin"])
        right.plot([(b["lo_mm"] + b["hi_mm"]) / 2000 for b in bins], [b["fraction"] for b in bins], label=label)
    if by:
        right.legend(fontsize=8)
    else:
        _empty(right, "no depth maps")
    right.set_title("depth histogram")
    right.set_xlabel("depth (m)")
    return fig


MIN_CLASS_SLOTS = 10


def classes_figure(table: pa.Table, media: str) -> Figure:
    rows = [r for r in table.to_pylist() if r["media"] == media and r["top"]]
    rows.sort(key=lambda r: r["rank"])
    fig, ax = plt.subplots(figsize=(10, 3.4), layout="constrained")
    if rows:
        ax.bar(range(len(rows)), [r["instances"] for r in rows], width=0.8, color="#55a868")
        ax.set_xticks(range(len(rows)), [r["class"] for r in rows], rotation=60, ha="right", fontsize=8)
        # Room for MIN_CLASS_SLOTS bars whatever the count: one class is one narrow bar, not a full-width block.
        ax.set_xlim(-0.6, max(len(rows), MIN_CLASS_SLOTS) - 0.4)
        ax.set_ylabel("instances")
    else:
        _empty(ax, "no detections")
    ax.set_title(f"top {len(rows)} object classes in {media}s")
    return fig


def write_plots(tables: dict[str, pa.Table], density: list[dict[str, Any]], out_dir: Any) -> list[str]:
    """Write every figure as PNG into ``out_dir`` (``density``: depth_density rows); returns the paths."""
    return [
        _save(time_of_day_figure(tables["time_of_day"]), out_dir / "time_of_day.png"),
        _save(colour_figure(tables["colour"]), out_dir / "colour.png"),
        _save(depth_figure(density, tables["depth_histogram"]), out_dir / "depth.png"),
        _save(classes_figure(tables["class_counts"], "image"), out_dir / "classes_images.png"),
        _save(classes_figure(tables["class_counts"], "video"), out_dir / "classes_videos.png"),
    ]
