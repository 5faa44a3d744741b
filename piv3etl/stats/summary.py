"""Summary tables (``STORE/stats/<table>.parquet``, schemas in ``schemas/stats/``), rebuilt from the partials.

Only partials of current units count (keys from the plan), so statistics of superseded arrays or of other
parameters never leak in. Tables are small (bins × cameras, scenes, classes): built in memory, written whole.
"""

from __future__ import annotations

import os
from collections import Counter, defaultdict
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from piv3etl.config import StatsConfig
from piv3etl.stats.partials import COLOUR_STATISTICS, bin_edges
from piv3etl.store.durable import write_parquet_atomic
from piv3etl.store.manifest import Manifests, newest_per_source
from piv3etl.store.schema import SUMMARY_TABLES, empty_table, to_table

MEDIA = ("image", "video")


def _rows_with_keys(manifests: Manifests, table: str, keys: set[str]) -> list[dict[str, Any]]:
    rows = manifests.read(table)
    if rows.num_rows == 0 or not keys:
        return []
    return rows.filter(pc.is_in(rows.column("stats_key"), value_set=pa.array(sorted(keys)))).to_pylist()


def scene_times(images: list[dict[str, Any]], videos: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Earliest capture time per scene (camera clock); scenes without any time get None."""
    out = []
    for media, rows, column in (("image", images, "capture_time"), ("video", videos, "recorded_at")):
        by_scene: dict[str, list[Any]] = defaultdict(list)
        for r in rows:
            by_scene[r["scene"]].append(r.get(column))
        for scene in sorted(by_scene):
            times = [t for t in by_scene[scene] if t is not None]
            out.append({"media": media, "scene": scene, "time": min(times) if times else None})
    return out


def time_of_day(times: list[dict[str, Any]]) -> list[dict[str, Any]]:
    counts = Counter((r["media"], r["time"].hour) for r in times if r["time"] is not None)
    return [{"media": m, "hour": h, "scenes": counts.get((m, h), 0)} for m in MEDIA for h in range(24)]


def _summed(rows: list[dict[str, Any]]) -> dict[tuple[str, str, str], np.ndarray]:
    sums: dict[tuple[str, str, str], np.ndarray] = {}
    for r in rows:
        key = (r["camera"], r["media"], r["statistic"])
        counts = np.asarray(r["counts"], np.int64)
        sums[key] = sums[key] + counts if key in sums else counts
    return sums


def colour_and_depth(
    hist_rows: list[dict[str, Any]], cfg: StatsConfig
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    colour, depth = [], []
    for (camera, media, statistic), counts in sorted(_summed(hist_rows).items()):
        edges = bin_edges(statistic, cfg)
        total = int(counts.sum())
        if statistic in COLOUR_STATISTICS:
            colour += [
                {
                    "camera": camera,
                    "media": media,
                    "statistic": statistic,
                    "bin": i,
                    "lo": float(edges[i]),
                    "hi": float(edges[i + 1]),
                    "count": int(c),
                    "fraction": c / total if total else 0.0,
                }
                for i, c in enumerate(counts)
            ]
        else:
            depth += [
                {
                    "camera": camera,
                    "media": media,
                    "bin": i,
                    "lo_mm": int(edges[i]),
                    "hi_mm": int(edges[i + 1]),
                    "count": int(c),
                    "fraction": c / total if total else 0.0,
                }
                for i, c in enumerate(counts)
            ]
    return colour, depth


def density_per_scene(density: list[dict[str, Any]]) -> list[dict[str, Any]]:
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in density:
        groups[(r["scene"], r["camera"], r["media"])].append(r)
    out = []
    for (scene, camera, media), rows in sorted(groups.items()):
        valid, total = sum(r["valid_pixels"] for r in rows), sum(r["total_pixels"] for r in rows)
        fractions = [r["valid_fraction"] for r in rows]
        out.append(
            {
                "scene": scene,
                "camera": camera,
                "media": media,
                "maps": len(rows),
                "valid_fraction": valid / total if total else 0.0,
                "min_valid_fraction": min(fractions),
                "max_valid_fraction": max(fractions),
            }
        )
    return out


def flag_counts(images: list[dict[str, Any]], frames: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for source, rows in (("images", images), ("frames", frames)):
        totals = Counter(r["camera"] for r in rows)
        flags = Counter((r["camera"], f) for r in rows for f in set(r["flags"] or ()))
        out += [
            {"source": source, "camera": cam, "flag": flag, "count": n, "total": totals[cam]}
            for (cam, flag), n in sorted(flags.items())
        ]
    return out


def objects(
    units: list[dict[str, Any]],
    detections: list[dict[str, Any]],
    top_k: int,
    model_message: str | None,
    scenes: dict[str, set[str]],
) -> tuple[list[dict[str, Any]], list[dict[str, Any]], list[dict[str, Any]]]:
    """(objects_per_scene, class_counts, summary)."""
    analysed = Counter((u["media"], u["scene"]) for u in units for _ in range(u["frames_analysed"]))
    found = Counter((d["media"], d["scene"]) for d in detections)
    per_scene = [
        {
            "media": m,
            "scene": s,
            "images_analysed": n,
            "instances": found.get((m, s), 0),
            "instances_per_image": found.get((m, s), 0) / n,
        }
        for (m, s), n in sorted(analysed.items())
    ]
    classes = []
    for media in MEDIA:
        counts = Counter(d["class"] for d in detections if d["media"] == media)
        total = sum(counts.values())
        ranked = sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))
        classes += [
            {"media": media, "class": c, "instances": n, "fraction": n / total, "rank": i + 1, "top": i < top_k}
            for i, (c, n) in enumerate(ranked)
        ]
    model = next(iter(u for u in units if u["model"]), None)
    summary = []
    for media in MEDIA:
        analysed_scenes = {s for (m, s) in analysed if m == media}
        instances = sum(n for (m, _), n in found.items() if m == media)
        summary.append(
            {
                "media": media,
                "scenes": len(scenes[media]),
                "images_analysed": sum(n for (m, _), n in analysed.items() if m == media),
                "instances": instances,
                "instances_per_scene": instances / len(analysed_scenes)
                if analysed_scenes and not model_message
                else None,
                "model": model["model"] if model and not model_message else None,
                "model_sha256": model["model_sha256"] if model and not model_message else None,
            }
        )
    return per_scene, classes, summary


def current_density(manifests: Manifests, keys: dict[str, set[str]]) -> list[dict[str, Any]]:
    """depth_density rows of the current units (one per analysed depth map)."""
    return _rows_with_keys(manifests, "depth_density", keys["measure"])


def build_summaries(
    manifests: Manifests, keys: dict[str, set[str]], cfg: StatsConfig, model_message: str | None = None
) -> dict[str, pa.Table]:
    images, videos = newest_per_source(manifests, "images"), newest_per_source(manifests, "videos")
    video_keys = {v["cache_key"] for v in videos}
    frames = [
        r
        for r in manifests.read("frames", columns=["camera", "flags", "cache_key"]).to_pylist()
        if r["cache_key"] in video_keys
    ]
    times = scene_times(images, videos)
    colour, depth = colour_and_depth(_rows_with_keys(manifests, "stats_histograms", keys["measure"]), cfg)
    units = _rows_with_keys(manifests, "stats_units", keys["detect"])
    detections = _rows_with_keys(manifests, "detections", keys["detect"])
    scenes = {"image": {r["scene"] for r in images}, "video": {r["scene"] for r in videos}}
    per_scene, classes, summary = objects(units, detections, cfg.top_k, model_message, scenes)
    rows = {
        "summary": summary,
        "time_of_day": time_of_day(times),
        "scene_times": times,
        "colour": colour,
        "depth_histogram": depth,
        "depth_density_scene": density_per_scene(current_density(manifests, keys)),
        "flag_counts": flag_counts(images, frames),
        "objects_per_scene": per_scene,
        "class_counts": classes,
    }
    assert set(rows) == set(SUMMARY_TABLES)
    return {name: to_table(name, r) if r else empty_table(name) for name, r in rows.items()}


def write_summaries(tables: dict[str, pa.Table], out_dir: Any) -> None:
    """Each summary as one whole Parquet object under ``out_dir`` (a local path or a store ``Location``)."""
    for name, table in tables.items():
        write_parquet_atomic(table, out_dir / f"{name}.parquet")


def read_summary(store_root: str | os.PathLike[str], table: str) -> pa.Table:
    """A summary table of the last statistics run (empty, with its schema, before the first)."""
    from piv3etl.store.location import as_location

    path = as_location(store_root) / "stats" / f"{table}.parquet"
    try:
        return pq.read_table(pa.BufferReader(path.read_bytes()))
    except FileNotFoundError:
        return empty_table(table)
