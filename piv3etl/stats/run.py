"""The statistics run: plan units from the store's manifests → compute each pending unit → commit → summaries.

It reads the store only (never the raw inputs). A unit is one stored image, ZED pair or recording and one
``part``: ``measure`` (colour + depth partials) or ``detect`` (objects). Its key hashes the array's content
checksum, the parameters of that part and (detect) the model file's sha256, so a rerun computes only new or changed
units, and changing a colour bin count does not re-run the detector.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import os
import time
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from piv3etl import PIPELINE_VERSION
from piv3etl.config import DetectConfig, StatsConfig
from piv3etl.detect.base import Detector
from piv3etl.detect.opencv_dnn import ModelFiles, load_detector, resolve_model
from piv3etl.errors import ModelNotFoundError
from piv3etl.hashing import sha256_file, stable_json
from piv3etl.lifecycle import Commit, Planned, SerialExecutor, UnitResult, WorkUnit, execute
from piv3etl.records import failure_row, new_run_id, safe_name, utcnow
from piv3etl.stats import measure
from piv3etl.stats.partials import merge
from piv3etl.store.location import Location, as_location
from piv3etl.store.manifest import Manifests, newest_per_source, require_store
from piv3etl.store.session import StoreSession
from piv3etl.store.zarr_store import ArrayStore

log = logging.getLogger(__name__)

STATS_VERSION = "stats-1"
PARTS = ("measure", "detect")


@dataclass(frozen=True)
class StatsUnit:
    part: str
    media: str  # image | video
    scene: str
    camera: str
    source_path: str
    array: str
    array_sha256: str
    frames_total: int
    # measure: the unit's depth maps as (kind, array path): a pair's depth_left/depth_right, a recording's depth_left.
    depth: tuple[tuple[str, str], ...]
    stats_key: str

    @property
    def unit_name(self) -> str:
        return f"{self.part}-{self.stats_key[:20]}"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> StatsUnit:
        return cls(**{**d, "depth": tuple(tuple(x) for x in d["depth"])})


@dataclass(frozen=True)
class ModelInfo:
    name: str
    sha256: str
    files: ModelFiles


@dataclass
class StatsPlan:
    run_id: str
    store_root: str
    config: StatsConfig
    jobs: list[StatsUnit]
    keys: dict[str, set[str]]  # part → keys of every current unit (done or pending): the summaries use these
    skipped_done: int
    model: ModelInfo | None
    model_message: str | None  # why objects are skipped
    started_at: Any = field(default_factory=utcnow)


@functools.lru_cache(maxsize=8)
def _file_sha256(path: str, size: int, mtime_ns: int) -> str:
    return sha256_file(path)


def model_info(cfg: DetectConfig) -> tuple[ModelInfo | None, str | None]:
    """The detector's identity (name, file sha256), or ``None`` with the reason objects will be skipped."""
    if not cfg.enabled:
        return None, "object detection is switched off (stats.detect.enabled = false)"
    try:
        files = resolve_model(cfg)
    except ModelNotFoundError as exc:
        return None, str(exc)
    st = os.stat(files.path)
    return ModelInfo(files.name, _file_sha256(str(files.path), st.st_size, st.st_mtime_ns), files), None


def _key(part: str, array_sha: str, extra: dict[str, Any]) -> str:
    payload = stable_json(
        {"part": part, "array": array_sha, **extra, "version": STATS_VERSION, "pipeline": PIPELINE_VERSION}
    )
    return hashlib.sha256(payload.encode()).hexdigest()


def plan_stats(
    store_root: str | Path | Location, cfg: StatsConfig | None = None, *, run_id: str | None = None
) -> StatsPlan:
    cfg = cfg or StatsConfig()
    root = require_store(store_root)
    manifests = Manifests(root / "manifests")
    sha = {r["path"]: r["sha256"] for r in manifests.read("arrays", columns=["path", "sha256"]).to_pylist()}
    depth_by_key: dict[str, list[tuple[str, str]]] = {}
    for r in manifests.read("depth", columns=["kind", "array", "cache_key"]).to_pylist():
        if r["kind"] in ("depth_left", "depth_right") and r["array"] in sha:
            depth_by_key.setdefault(r["cache_key"], []).append((r["kind"], r["array"]))
    model, message = model_info(cfg.detect)
    detect_params = {
        k: v
        for k, v in asdict(cfg.detect).items()
        if k in ("input_size", "score_threshold", "nms_iou", "max_detections", "labels_path")
    }
    measure_params = cfg.measure_params()
    candidates: list[StatsUnit] = []
    for media, table in (("image", "images"), ("video", "videos")):
        for r in newest_per_source(manifests, table):
            if r["array"] not in sha:
                continue  # e.g. a recording that decoded no frames
            depth = tuple(sorted(depth_by_key.get(r["cache_key"], [])))
            common = dict(
                media=media,
                scene=r["scene"],
                camera=r["camera"],
                source_path=r["source_path"],
                array=r["array"],
                array_sha256=sha[r["array"]],
                frames_total=r["frame_count"] if media == "video" else 1,
            )
            depth_shas = [sha[p] for _, p in depth]
            candidates.append(
                StatsUnit(
                    part="measure",
                    depth=depth,
                    **common,
                    stats_key=_key("measure", sha[r["array"]], {"depth": depth_shas, "params": measure_params}),
                )
            )
            if model is not None:
                candidates.append(
                    StatsUnit(
                        part="detect",
                        depth=(),
                        **common,
                        stats_key=_key(
                            "detect",
                            sha[r["array"]],
                            {
                                "model": model.sha256,
                                "params": detect_params,
                                "every": cfg.video_every if media == "video" else 1,
                            },
                        ),
                    )
                )
    done = set(manifests.read("stats_units", columns=["stats_key"]).column("stats_key").to_pylist())
    jobs = [j for j in candidates if j.stats_key not in done]
    keys = {part: {j.stats_key for j in candidates if j.part == part} for part in PARTS}
    return StatsPlan(
        run_id=run_id or new_run_id(),
        store_root=root.url,
        config=cfg,
        jobs=jobs,
        keys=keys,
        skipped_done=len(candidates) - len(jobs),
        model=model,
        model_message=message,
    )


@functools.lru_cache(maxsize=2)
def cached_detector(cfg: DetectConfig) -> Detector:
    """One loaded network per worker process and configuration."""
    return load_detector(cfg)


def _measure_rows(job: StatsUnit, store: ArrayStore, cfg: StatsConfig, run_id: str) -> tuple[dict[str, Any], int]:
    common = {"stats_key": job.stats_key, "scene": job.scene, "camera": job.camera, "media": job.media}
    arr = store.open_array(job.array)
    if job.media == "video":
        colour, analysed = measure.colour_of_frames(arr, cfg)
    else:
        colour, analysed = measure.colour_of_image(arr, cfg), 1
    depth_hists, density = [], []
    for kind, path in job.depth:
        darr = store.open_array(path)
        if darr.ndim == 3:
            hist, per_frame = measure.depth_of_frames(darr, cfg)
        else:
            hist, valid, total = measure.depth_of_map(darr, cfg)
            per_frame = [(0, valid, total)]
        depth_hists.append(hist)
        density += [
            {
                **common,
                "source_path": job.source_path,
                "array": path,
                "kind": kind,
                "index": t,
                "valid_pixels": v,
                "total_pixels": n,
                "valid_fraction": v / n if n else 0.0,
                "run_id": run_id,
            }
            for t, v, n in per_frame
        ]
    merged = {**colour, **merge(depth_hists)} if depth_hists else colour
    hist_rows = [
        {**common, "statistic": name, "counts": counts.tolist(), "samples": int(counts.sum()), "run_id": run_id}
        for name, counts in merged.items()
    ]
    return {"stats_histograms": hist_rows, "depth_density": density}, analysed


def _detect_rows(
    job: StatsUnit, store: ArrayStore, cfg: StatsConfig, run_id: str, model: ModelInfo
) -> tuple[dict[str, Any], int]:
    detector = cached_detector(cfg.detect)
    arr = store.open_array(job.array)
    if job.media == "video":
        found, analysed = measure.detect_frames(arr, detector, cfg.video_every)
    else:
        found, analysed = [(0, d) for d in detector.detect(np.asarray(arr[...]))], 1
    rows = [
        {
            "stats_key": job.stats_key,
            "scene": job.scene,
            "camera": job.camera,
            "media": job.media,
            "source_path": job.source_path,
            "array": job.array,
            "index": t,
            "class": d.label,
            "class_id": d.class_id,
            "score": d.score,
            "x0": d.x0,
            "y0": d.y0,
            "x1": d.x1,
            "y1": d.y1,
            "model": model.name,
            "model_sha256": model.sha256,
            "run_id": run_id,
        }
        for t, d in found
    ]
    return {"detections": rows}, analysed


def stats_unit_rows(
    job: StatsUnit, store: ArrayStore, cfg: StatsConfig, run_id: str, model: ModelInfo | None
) -> tuple[dict[str, list[dict[str, Any]]], dict[str, Any]]:
    """Compute one unit: its rows and counts. A bad array becomes a failures row."""
    t0 = time.perf_counter()
    try:
        if job.part == "measure":
            rows, analysed = _measure_rows(job, store, cfg, run_id)
        else:
            if model is None:
                raise ModelNotFoundError("a detect unit was planned without a model")
            rows, analysed = _detect_rows(job, store, cfg, run_id, model)
    except (OSError, ValueError, RuntimeError) as exc:  # a damaged chunk, an unreadable model: record, go on
        log.error("statistics of %s (%s) failed: %s: %s", job.array, job.part, type(exc).__name__, exc)
        return {
            "failures": [failure_row(job.array, job.array_sha256, f"stats_{job.part}", exc, job.stats_key, run_id)]
        }, {"part": job.part, "failures": 1, "seconds": time.perf_counter() - t0}
    params = cfg.measure_params() if job.part == "measure" else asdict(cfg.detect)
    rows["stats_units"] = [
        {
            "stats_key": job.stats_key,
            "part": job.part,
            "scene": job.scene,
            "camera": job.camera,
            "media": job.media,
            "source_path": job.source_path,
            "array": job.array,
            "array_sha256": job.array_sha256,
            "frames_total": job.frames_total,
            "frames_analysed": analysed,
            "model": model.name if job.part == "detect" and model else None,
            "model_sha256": model.sha256 if job.part == "detect" and model else None,
            "params": stable_json(params),
            "run_id": run_id,
            "computed_at": utcnow(),
        }
    ]
    return rows, {
        "part": job.part,
        "failures": 0,
        "detections": len(rows.get("detections", [])),
        "seconds": time.perf_counter() - t0,
    }


@dataclass
class StatsJob:
    """The statistics run as a lifecycle job (``piv3etl.lifecycle``): one unit per scene × camera, holding that
    group's measure and detect units."""

    store_root: Location
    config: StatsConfig = field(default_factory=StatsConfig)
    run_id: str = field(default_factory=new_run_id)
    kind: str = "stats"

    def __post_init__(self) -> None:
        self.store_root = as_location(self.store_root)

    def plan(self, store_root: Location) -> Planned:
        plan = plan_stats(store_root, self.config, run_id=self.run_id)
        if plan.model_message:
            log.warning("objects skipped: %s", plan.model_message)
        groups: dict[tuple[str, str], list[StatsUnit]] = defaultdict(list)
        for unit in plan.jobs:
            groups[(unit.scene, unit.camera)].append(unit)
        units = [
            WorkUnit(safe_name(f"stats-{camera}-{scene}"), (group, plan.model))
            for (scene, camera), group in sorted(groups.items())
        ]
        return Planned(phases=[("stats", units)], state=plan)

    def run_unit(self, phase: str, unit: WorkUnit) -> UnitResult:
        group, model = unit.payload
        store = ArrayStore(self.store_root)
        result = UnitResult(counts={"results": []})
        for job in group:
            rows, counts = stats_unit_rows(job, store, self.config, self.run_id, model)
            for table, got in rows.items():
                result.rows.setdefault(table, []).extend(got)
            result.counts["results"].append(counts)
        return result

    def unit_failed(self, phase: str, unit: WorkUnit, exc: BaseException) -> UnitResult | None:
        raise exc  # units record their own failures; a raise here is a bug

    def params(self) -> str:
        return stable_json(asdict(self.config))

    def finish(self, planned: Planned, results: dict[str, list[UnitResult]]) -> Commit:
        plan: StatsPlan = planned.state
        done = [c for r in results.get("stats", []) for c in r.counts["results"]]
        counts = {
            "units_planned": len(plan.jobs),
            "units_skipped_done": plan.skipped_done,
            "measure_units": sum(1 for r in done if r["part"] == "measure" and not r["failures"]),
            "detect_units": sum(1 for r in done if r["part"] == "detect" and not r["failures"]),
            "detections": sum(r.get("detections", 0) for r in done),
            "failures": sum(r["failures"] for r in done),
            "seconds": round(sum(r["seconds"] for r in done), 3),
        }
        return Commit(
            counts=counts,
            status="completed_with_failures" if counts["failures"] else "completed",
            run_fields={"store": plan.store_root},
        )

    def summary(
        self, session: StoreSession, planned: Planned, commit: Commit, committed: dict[str, int]
    ) -> dict[str, Any]:
        """Rebuild the summary tables and plots from every current partial (after the commit)."""
        from piv3etl.stats.plots import write_plots
        from piv3etl.stats.summary import build_summaries, current_density, write_summaries

        plan: StatsPlan = planned.state
        tables = build_summaries(session.manifests, plan.keys, plan.config, plan.model_message)
        out_dir = self.store_root / "stats"
        write_summaries(tables, out_dir)
        plots = (
            write_plots(tables, current_density(session.manifests, plan.keys), out_dir / "plots")
            if plan.config.plots
            else []
        )
        return {
            "run_id": plan.run_id,
            "counts": commit.counts,
            "committed_rows": committed,
            "model": plan.model.name if plan.model else None,
            "objects_skipped": plan.model_message,
            "tables": {name: t.num_rows for name, t in tables.items()},
            "plots": [str(p) for p in plots],
        }


def stats_in_process(
    store_root: str | Path | Location,
    cfg: StatsConfig | None = None,
    *,
    run_id: str | None = None,
    wait_for_lock_s: float = 0.0,
    progress: Any = None,
) -> dict[str, Any]:
    """The whole statistics run in this process (``flows.stats`` spreads it over Dask)."""
    root = require_store(store_root)
    job = StatsJob(root, cfg or StatsConfig(), run_id or new_run_id())
    with StoreSession(root, job.run_id, wait_s=wait_for_lock_s) as session:
        return execute(job, session, SerialExecutor(progress))
