"""The registration run over a store: photo pairs with the same pairing index and sampled aligned video frames,
for every configured camera pair; rows go to the ``registration`` table. Reads the store only; a rerun registers
only pairs whose key (both arrays' checksums, frames, parameters, code version) is new."""

from __future__ import annotations

import hashlib
import logging
from collections import defaultdict
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from piv3etl import PIPELINE_VERSION
from piv3etl.config import RegisterConfig
from piv3etl.hashing import stable_json
from piv3etl.lifecycle import Commit, Planned, SerialExecutor, UnitResult, WorkUnit, execute
from piv3etl.records import failure_row, new_run_id, safe_name
from piv3etl.register.homography import Registration, register_pair
from piv3etl.store.location import Location, as_location
from piv3etl.store.manifest import Manifests, newest_per_source, require_store
from piv3etl.store.session import StoreSession
from piv3etl.store.zarr_store import ArrayStore, read_window

log = logging.getLogger(__name__)
REGISTER_VERSION = "register-2"  # 2: exact resize matrices, colour-matched ECC, split-half uncertainty


@dataclass(frozen=True)
class RegisterPair:
    scene: str
    index: int
    media: str  # image | video
    camera_from: str
    camera_to: str
    array_from: str
    array_to: str
    frame_from: int | None
    frame_to: int | None
    key: str


def _key(sha: dict[str, str], job: dict[str, Any], cfg: RegisterConfig) -> str:
    payload = stable_json(
        {
            "from": sha[job["array_from"]],
            "to": sha[job["array_to"]],
            "frames": [job["frame_from"], job["frame_to"]],
            "params": cfg.params(),
            "version": REGISTER_VERSION,
            "pipeline": PIPELINE_VERSION,
        }
    )
    return hashlib.sha256(payload.encode()).hexdigest()


def plan_register(store_root: str | Path | Location, cfg: RegisterConfig) -> tuple[list[RegisterPair], int]:
    """(pending jobs, jobs already done)."""
    manifests = Manifests(require_store(store_root) / "manifests")
    sha = {r["path"]: r["sha256"] for r in manifests.read("arrays", columns=["path", "sha256"]).to_pylist()}
    specs: list[dict[str, Any]] = []
    photos = {(r["scene"], r["camera"]): r["array"] for r in newest_per_source(manifests, "images")}
    for (scene, camera), array in sorted(photos.items()):
        for src, dst in cfg.pairs:
            if camera == src and (scene, dst) in photos:
                specs.append(
                    {
                        "scene": scene,
                        "index": 0,
                        "media": "image",
                        "camera_from": src,
                        "camera_to": dst,
                        "array_from": array,
                        "array_to": photos[(scene, dst)],
                        "frame_from": None,
                        "frame_to": None,
                    }
                )
    videos = {v["cache_key"] for v in newest_per_source(manifests, "videos")}
    grid: dict[tuple[str, str], dict[int, tuple[str, int]]] = defaultdict(dict)
    for r in manifests.read(
        "frames", columns=["scene", "camera", "array", "array_index", "aligned_index", "cache_key"]
    ).to_pylist():
        if r["aligned_index"] is not None and r["cache_key"] in videos and r["aligned_index"] % cfg.video_every == 0:
            grid[(r["scene"], r["camera"])][r["aligned_index"]] = (r["array"], r["array_index"])
    for (scene, camera), frames in sorted(grid.items()):
        for src, dst in cfg.pairs:
            other = grid.get((scene, dst))
            if camera != src or other is None:
                continue
            for g in sorted(set(frames) & set(other)):
                specs.append(
                    {
                        "scene": scene,
                        "index": g,
                        "media": "video",
                        "camera_from": src,
                        "camera_to": dst,
                        "array_from": frames[g][0],
                        "array_to": other[g][0],
                        "frame_from": frames[g][1],
                        "frame_to": other[g][1],
                    }
                )
    done = set(manifests.read("registration", columns=["register_key"]).column("register_key").to_pylist())
    jobs = [RegisterPair(**s, key=_key(sha, s, cfg)) for s in specs if s["array_from"] in sha and s["array_to"] in sha]
    pending = [j for j in jobs if j.key not in done]
    return pending, len(jobs) - len(pending)


def registration_row(job: RegisterPair, reg: Registration, a: np.ndarray, b: np.ndarray, run_id: str) -> dict[str, Any]:
    return {
        **{k: v for k, v in asdict(job).items() if k != "key"},
        "width_from": a.shape[1],
        "height_from": a.shape[0],
        "width_to": b.shape[1],
        "height_to": b.shape[0],
        "homography": None if reg.H is None else reg.H.ravel().tolist(),
        "matches": reg.matches,
        "inliers": reg.inliers,
        "reprojection_px": reg.reprojection_px,
        "overlap": reg.overlap,
        "photometric": reg.photometric,
        "scale": reg.scale,
        "parallax_fraction": reg.parallax_fraction,
        "ecc_refined": reg.ecc_refined,
        "status": reg.status,
        "reason": "; ".join(x for x in (reg.reason, *reg.notes) if x) or None,
        "register_key": job.key,
        "run_id": run_id,
        "uncertainty_px": reg.uncertainty_px,
        "feature_uncertainty_px": reg.feature_uncertainty_px,
        "ecc_uncertainty_px": reg.ecc_uncertainty_px,
    }


def register_pair_rows(
    job: RegisterPair, store: ArrayStore, cfg: RegisterConfig, run_id: str
) -> dict[str, list[dict[str, Any]]]:
    """The rows of one pair: its ``registration`` row, or a ``failures`` row when its arrays cannot be read."""
    try:
        a, b = (
            read_window(store.open_array(job.array_from), job.frame_from),
            read_window(store.open_array(job.array_to), job.frame_to),
        )
        return {"registration": [registration_row(job, register_pair(a, b, cfg), a, b, run_id)]}
    except (OSError, ValueError, RuntimeError) as exc:  # a damaged chunk: record it, go on
        log.error("registration of %s → %s failed: %s", job.array_from, job.array_to, exc)
        return {"failures": [failure_row(job.array_from, None, "register", exc, job.key, run_id)]}


@dataclass
class RegisterJob:
    """Registration as a lifecycle job (``piv3etl.lifecycle``): one unit per scene × camera pair, holding that
    group's photo and video-frame pairs. Pairs record their own failures; a unit that raises is a bug."""

    store_root: Location
    config: RegisterConfig = field(default_factory=RegisterConfig)
    run_id: str = field(default_factory=new_run_id)
    kind: str = "register"

    def __post_init__(self) -> None:
        self.store_root = as_location(self.store_root)

    def plan(self, store_root: Location) -> Planned:
        pairs, done = plan_register(store_root, self.config)
        groups: dict[tuple[str, str, str], list[RegisterPair]] = defaultdict(list)
        for pair in pairs:
            groups[(pair.scene, pair.camera_from, pair.camera_to)].append(pair)
        units = [
            WorkUnit(safe_name(f"register-{src}-{dst}-{scene}"), group)
            for (scene, src, dst), group in sorted(groups.items())
        ]
        return Planned(phases=[("register", units)], state=(pairs, done))

    def run_unit(self, phase: str, unit: WorkUnit) -> UnitResult:
        store = ArrayStore(self.store_root)
        result = UnitResult(counts=defaultdict(int))
        for pair in unit.payload:
            for table, got in register_pair_rows(pair, store, self.config, self.run_id).items():
                result.rows.setdefault(table, []).extend(got)
        for row in result.rows.get("registration", []):
            result.counts[row["status"]] += 1
        result.counts["errors"] += len(result.rows.get("failures", []))
        result.counts = dict(result.counts)
        return result

    def unit_failed(self, phase: str, unit: WorkUnit, exc: BaseException) -> UnitResult | None:
        raise exc

    def params(self) -> str:
        return stable_json(self.config.params())

    def finish(self, planned: Planned, results: dict[str, list[UnitResult]]) -> Commit:
        pairs, done = planned.state
        counts: dict[str, int] = defaultdict(int)
        for result in results.get("register", []):
            for key, n in result.counts.items():
                counts[key] += n
        counts = {"pairs": len(pairs), "skipped_done": done, **{k: v for k, v in sorted(counts.items()) if v}}
        return Commit(
            counts=counts,
            status="completed_with_failures" if counts.get("errors") else "completed",
            run_fields={"store": self.store_root.url},
        )

    def summary(
        self, session: StoreSession, planned: Planned, commit: Commit, committed: dict[str, int]
    ) -> dict[str, Any]:
        return {"run_id": self.run_id, **commit.counts, "committed_rows": committed}


def register_in_process(
    store_root: str | Path | Location,
    cfg: RegisterConfig | None = None,
    *,
    run_id: str | None = None,
    wait_for_lock_s: float = 0.0,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Register every pending pair in this process; returns counts per status (``flows.register`` runs the same
    job as one Prefect task per scene × camera pair on Dask). ``progress(units_done, units)``."""
    root = require_store(store_root)
    job = RegisterJob(root, cfg or RegisterConfig(), run_id or new_run_id())
    done: list[WorkUnit] = []
    total: list[int] = [0]

    def count(planned: Planned) -> None:
        total[0] = sum(len(units) for _, units in planned.phases)

    def step(unit: WorkUnit) -> None:
        done.append(unit)
        if progress:
            progress(len(done), total[0])

    with StoreSession(root, job.run_id, wait_s=wait_for_lock_s) as session:
        return execute(job, session, SerialExecutor(step), on_plan=count)
