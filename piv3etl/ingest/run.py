"""The ingest job: plan a capture → ingest each scene×camera group → align each video set → commit.

``IngestJob`` is the lifecycle's job (``piv3etl.lifecycle``): ``ingest_in_process`` runs it here, one unit after
another; ``flows.ingest.ingest_on_dask`` runs the same job as Prefect tasks on a Dask cluster.
"""

from __future__ import annotations

import logging
import socket
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from piv3etl.config import IngestConfig
from piv3etl.errors import InputReadError, StoreError, parser_boundary
from piv3etl.ingest.alignment import align_scene, align_unit_name
from piv3etl.ingest.images import ingest_unit
from piv3etl.ingest.inputs import LocalInputs, unit_files
from piv3etl.ingest.plan import UNIT_ROLES, RunPlan, plan_run
from piv3etl.ingest.units import Group
from piv3etl.lifecycle import Commit, Planned, SerialExecutor, UnitResult, WorkUnit, execute
from piv3etl.records import failure_row, new_run_id
from piv3etl.store.location import Location, as_location
from piv3etl.store.manifest import Manifests
from piv3etl.store.schema import TABLES
from piv3etl.store.session import StoreSession
from piv3etl.store.zarr_store import ArrayStore

log = logging.getLogger(__name__)
GROUPS, ALIGN = "ingest", "align"


def _decode_stage(unit: Any) -> str:
    return {"raw": "decode_raw", "video": "decode_video", "zed_video": "decode_video"}.get(
        unit.primary.role, "decode_image"
    )


def group_failure_rows(group: Group, exc: BaseException, run_id: str) -> list[dict[str, Any]]:
    """Failure rows for every unit of a group whose task failed outright (e.g. its worker process died inside a
    decoder). No cache key: the next run retries them."""
    reason = f"{type(exc).__name__}: {exc}".strip()[:500]
    rows = []
    for unit in group.units:
        stage = _decode_stage(unit)
        message = (
            f"{unit.primary.path}: the task ingesting group {group.name} failed ({reason}); nothing of "
            "this group was committed and the next run retries it"
        )
        rows.append(
            {**failure_row(unit.primary.path, unit.primary.sha256, stage, exc, None, run_id), "message": message}
        )
    return rows


def ingest_group(
    group: Group, input_root: str | Path | Location, store_root: str | Path | Location, cfg: IngestConfig, run_id: str
) -> UnitResult:
    """Ingest every unit of a group: its arrays are written, its rows returned (to be staged). Inputs on object
    storage are streamed to this worker one unit at a time (``ingest.inputs``)."""
    input_root = as_location(input_root)
    store = ArrayStore(store_root)
    rows: dict[str, list[dict[str, Any]]] = {
        "images": [],
        "videos": [],
        "frames": [],
        "depth": [],
        "poses": [],
        "cameras": [],
        "arrays": [],
        "failures": [],
    }
    started = time.perf_counter()
    for unit in group.units:
        try:
            with LocalInputs(input_root, unit_files(unit)) as local_root:
                got_rows = ingest_unit(unit, group, local_root, store, cfg, run_id)
                if not input_root.is_local:
                    got_rows = _rebased(got_rows, str(local_root), input_root.url)
        except InputReadError as exc:  # the object vanished, was truncated or replaced since planning
            got_rows = {
                "failures": [failure_row(unit.primary.path, unit.primary.sha256, "discover", exc, unit.key, run_id)]
            }
        except (OSError, MemoryError, StoreError):
            raise  # the store, the disk or the machine: the task fails and is retried
        except Exception as exc:  # noqa: BLE001 - this input's bytes broke a decoder: the file is bad, not the task
            # A failures row with the unit's key: not retried until the file changes (or --retry-failed), and the
            # group's other units are still committed.
            log.warning("%s: %s: %s", unit.primary.path, type(exc).__name__, exc)
            error = parser_boundary(unit.primary.path, "decoder", exc)
            got_rows = {
                "failures": [
                    failure_row(unit.primary.path, unit.primary.sha256, _decode_stage(unit), error, unit.key, run_id)
                ]
            }
        for table, got in got_rows.items():
            rows[table].extend(got)
    return UnitResult(
        rows=rows,
        counts={
            "units": len(group.units),
            "images": len(rows["images"]),
            "videos": len(rows["videos"]),
            "depth_maps": sum(r["kind"].startswith("depth") for r in rows["depth"]),
            "frames": len(rows["frames"]),
            "failures": len(rows["failures"]),
            "arrays": len(rows["arrays"]),
            "seconds": time.perf_counter() - started,
        },
    )


def _rebased(rows: dict[str, list[dict[str, Any]]], local: str, url: str) -> dict[str, list[dict[str, Any]]]:
    """Rows with the worker's temporary copy of the inputs (in messages, a calibration's ``source``) named by
    their object URL instead: no worker-local path is recorded."""

    def fix(value: Any) -> Any:
        return value.replace(local, url) if isinstance(value, str) and local in value else value

    return {table: [{k: fix(v) for k, v in row.items()} for row in got] for table, got in rows.items()}


def group_unit_name(group: Group) -> str:
    return f"ingest-{group.name}"


def _align_work(plan: RunPlan) -> list[WorkUnit]:
    """One unit per alignment job, each told the units of this run that may stage its set's rows: the groups
    holding its videos, and its own (a retried alignment finds what its first attempt staged)."""
    group_of = {u.key: group_unit_name(g) for g in plan.groups for u in g.units}
    work = []
    for job in plan.align_jobs:
        name = align_unit_name(job["scene"])
        groups = sorted({group_of[k] for k in job["video_keys"] if k in group_of})
        work.append(WorkUnit(name, {**job, "units": [*groups, name]}))
    return work


@dataclass
class IngestJob:
    """Ingest every capture file under ``input_root`` into the store (see module doc)."""

    input_root: Location
    store_root: Location
    config: IngestConfig = field(default_factory=IngestConfig)
    run_id: str = field(default_factory=new_run_id)
    workers: int | None = 1
    dask_address: str | None = None
    kind: str = "ingest"

    def __post_init__(self) -> None:  # workers may run elsewhere: absolute paths or URLs (with their options)
        self.input_root, self.store_root = as_location(self.input_root), as_location(self.store_root)

    def plan(self, store_root: Location) -> Planned:
        plan = plan_run(self.input_root, store_root, self.config, run_id=self.run_id)
        return Planned(
            phases=[
                (GROUPS, [WorkUnit(group_unit_name(g), g) for g in plan.groups]),
                (ALIGN, _align_work(plan)),
            ],
            state=plan,
        )

    def run_unit(self, phase: str, unit: WorkUnit) -> UnitResult:
        if phase == GROUPS:
            return ingest_group(unit.payload, self.input_root, self.store_root, self.config, self.run_id)
        # After every group: a set's alignment reads the (staged) frames rows of all its videos.
        return align_scene(unit.payload, self.input_root, self.store_root, self.config, self.run_id)

    def unit_failed(self, phase: str, unit: WorkUnit, exc: BaseException) -> UnitResult | None:
        if phase == GROUPS:  # a bad group must not stop the run: record it, carry on
            return UnitResult(
                rows={"failures": group_failure_rows(unit.payload, exc, self.run_id)}, counts={"failed_group": 1}
            )
        # The set stays unaligned (its frames are committed); the next run retries it.
        log.error("alignment of set %s failed: %s: %s", unit.payload["scene"], type(exc).__name__, exc)
        return None

    def params(self) -> str:
        return self.config.to_json()

    def finish(self, planned: Planned, results: dict[str, list[UnitResult]]) -> Commit:
        plan: RunPlan = planned.state
        group_counts = [r.counts for r in results.get(GROUPS, []) if "failed_group" not in r.counts]
        align_counts = [r.counts for r in results.get(ALIGN, [])]
        extra_failures = sum(
            len(r.rows.get("failures", [])) for r in results.get(GROUPS, []) if "failed_group" in r.counts
        )
        failed_now = sum(c["failures"] for c in group_counts) + len(plan.failure_rows) + extra_failures
        failed_inputs = sum(1 for f in plan.inputs if f.status == "failed")
        counts = {
            "inputs": len(plan.inputs),
            "new_inputs": len(plan.new_input_rows),
            "ignored_inputs": sum(1 for f in plan.inputs if f.status == "ignored"),
            "groups": len(plan.groups),
            "units": sum(len(g.units) for g in plan.groups),
            "images_written": sum(c["images"] for c in group_counts),
            "videos_written": sum(c.get("videos", 0) for c in group_counts),
            "frames_written": sum(c.get("frames", 0) for c in group_counts),
            "depth_maps_written": sum(c.get("depth_maps", 0) for c in group_counts),
            "arrays_written": sum(c["arrays"] for c in group_counts),
            "sets_aligned": len(align_counts),
            "videos_not_aligned": sum(c["not_ok"] for c in align_counts),
            "failures_new": failed_now,
            "failed_inputs_inspect": failed_inputs,
            "skipped_done": plan.skipped_done,
            "skipped_failed_before": plan.skipped_failed,
            "discover_seconds": round(plan.discover_seconds, 3),
            "group_seconds": round(sum(c.get("seconds", 0.0) for c in group_counts), 3),
        }
        status = "completed_with_failures" if (failed_now or failed_inputs or plan.skipped_failed) else "completed"
        if status == "completed" and counts["videos_not_aligned"]:
            status = "completed_with_warnings"
        return Commit(
            counts=counts,
            status=status,
            run_fields={
                "input_root": plan.input_root,
                "store": plan.store_root,
                "workers": self.workers,
                "dask_address": self.dask_address,
            },
            extra={"inputs": plan.new_input_rows, "calibration": plan.calibration_rows, "failures": plan.failure_rows},
        )

    def summary(
        self, session: StoreSession, planned: Planned, commit: Commit, committed: dict[str, int]
    ) -> dict[str, Any]:
        return {
            "run_id": self.run_id,
            "status": commit.status,
            "counts": commit.counts,
            "committed_rows": committed,
            "host": socket.gethostname(),
        }


def ingest_in_process(
    input_root: str | Path | Location,
    store_root: str | Path | Location,
    cfg: IngestConfig | None = None,
    *,
    run_id: str | None = None,
    wait_for_lock_s: float = 0.0,
) -> dict[str, Any]:
    """The whole ingest in this process, one group after another (``flows.ingest`` spreads it over Dask)."""
    job = IngestJob(as_location(input_root), as_location(store_root), cfg or IngestConfig(), run_id or new_run_id())
    with StoreSession(job.store_root, job.run_id, wait_s=wait_for_lock_s) as session:
        return execute(job, session, SerialExecutor())


def ingest_unless_work_due(
    input_root: str | Path | Location,
    store_root: str | Path | Location,
    cfg: IngestConfig | None = None,
    *,
    run_id: str,
    wait_for_lock_s: float = 0.0,
) -> dict[str, Any] | None:
    """The run, in this process, when it has nothing to decode or align: planned once under the store's lease,
    then recorded and committed as ``ingest_in_process`` would. ``None`` when a unit is due (nothing written, the
    lease released): the caller starts a cluster for it. An unchanged rerun thus needs no Prefect server, no
    Dask cluster and no second plan."""
    job = IngestJob(as_location(input_root), as_location(store_root), cfg or IngestConfig(), run_id)
    with StoreSession(job.store_root, job.run_id, wait_s=wait_for_lock_s) as session:
        planned = job.plan(session.store_root)
        if any(units for _, units in planned.phases):
            return None
        return execute(job, session, SerialExecutor(), planned=planned)


def store_status(
    store_root: str | Path | Location,
    input_root: str | Path | Location | None = None,
    cfg: IngestConfig | None = None,
) -> dict[str, Any]:
    """What the store holds, and — given an input root — what a run would do now (writes nothing).

    ``pending`` counts units a run would ingest; ``done`` units already in the store; ``failed`` units and files
    that failed before with the same content and parameters (retried only with ``retry_failed``).
    """
    root = as_location(store_root)
    manifests = Manifests(root / "manifests")
    status: dict[str, Any] = {
        "store": root.url,
        "rows": {t: manifests.read(t).num_rows for t in TABLES},
        "interrupted_runs": [r for r in manifests.pending_runs()],
        "table_versions": manifests.versions(),
    }
    if input_root is not None:
        plan = plan_run(input_root, root, cfg or IngestConfig(), run_id="status-dry-run")
        pending = [u.primary.path for g in plan.groups for u in g.units]
        by_status = Counter(f.status for f in plan.inputs)
        in_units = sum(1 for f in plan.inputs if f.status == "ok" and f.role in UNIT_ROLES)
        status.update(
            {
                "input_root": plan.input_root,
                "files": len(plan.inputs),
                "new_files": len(plan.new_input_rows),
                "pending": len(pending),
                "done": plan.skipped_done,
                "failed": plan.skipped_failed + by_status["failed"],
                "ignored": by_status["ignored"],
                # How the files add up: a unit is one or more files (a raw and its JPEG, a ZED pair), and
                # calibration and timestamp files belong to units without being one.
                "files_by_kind": {
                    "in units": in_units,
                    "sidecars": by_status["ok"] - in_units,
                    "failed": by_status["failed"],
                    "ignored": by_status["ignored"],
                },
                "pending_paths": pending[:50],
            }
        )
    return status
