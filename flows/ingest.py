"""The ingest flow: plan → one task per scene×camera group on Dask → one alignment task per video set → commit.

All real work is in ``piv3etl.pipeline``; this module only schedules it. Caching is ours (content-hash cache keys
in the manifests), so Prefect's own input hashing is switched off (``NO_CACHE``): big inputs are never hashed twice.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from flows._env import configure_prefect_env, dask_worker_config

configure_prefect_env()  # before the first `import prefect`

# ruff: noqa: E402  (the imports below must follow configure_prefect_env)
import dask
from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact
from prefect.cache_policies import NO_CACHE
from prefect.futures import as_completed
from prefect_dask import DaskTaskRunner

from flows._server import prefect_api
from piv3etl.config import IngestConfig
from piv3etl.pipeline import RunPlan, align_scene, finish_run, group_failure_rows, ingest_group, plan_run
from piv3etl.records import Group, new_run_id
from piv3etl.store.manifest import PENDING
from piv3etl.store.session import StoreSession

PLAN_FILE = ".plan.json"


def retry_on_io(task, task_run, state) -> bool:
    """Retry only what a retry can fix (file system / network hiccups), never a bug or a bad input."""
    try:
        state.result()
    except OSError:
        return True
    except Exception:
        return False
    return False


@task(name="plan", retries=2, retry_delay_seconds=2, cache_policy=NO_CACHE, retry_condition_fn=retry_on_io)
def plan_task(input_root: str, store: str, config: dict[str, Any], run_id: str) -> RunPlan:
    plan = plan_run(input_root, store, IngestConfig.from_dict(config), run_id=run_id)
    progress = Path(store) / "manifests" / PENDING / run_id / PLAN_FILE
    progress.parent.mkdir(parents=True, exist_ok=True)
    progress.write_text(json.dumps({"groups": len(plan.groups), "inputs": len(plan.inputs)}))
    return plan


@task(name="ingest-group", retries=2, retry_delay_seconds=5, cache_policy=NO_CACHE, retry_condition_fn=retry_on_io,
      task_run_name="ingest-{group[camera]}-{group[scene]}")
def ingest_group_task(group: dict[str, Any], input_root: str, store: str, config: dict[str, Any],
                      run_id: str) -> dict[str, int]:
    return ingest_group(Group.from_dict(group), input_root, store, IngestConfig.from_dict(config), run_id)


@task(name="align-set", retries=2, retry_delay_seconds=5, cache_policy=NO_CACHE, retry_condition_fn=retry_on_io,
      task_run_name="align-{job[scene]}")
def align_set_task(job: dict[str, Any], input_root: str, store: str, config: dict[str, Any],
                   run_id: str) -> dict[str, Any]:
    return align_scene(job, input_root, store, IngestConfig.from_dict(config), run_id)


@task(name="commit", retries=2, retry_delay_seconds=2, cache_policy=NO_CACHE, retry_condition_fn=retry_on_io)
def commit_task(plan: RunPlan, counts: list[dict[str, int]], workers: int | None, dask_address: str | None,
                failed: list[dict[str, Any]], aligned: list[dict[str, Any]]) -> dict[str, Any]:
    return finish_run(plan, counts, workers=workers, dask_address=dask_address, extra_failures=failed,
                      align_counts=aligned)


def _summary_markdown(summary: dict[str, Any]) -> str:
    lines = [f"# piv3etl ingest {summary['run_id']}", "", f"status: **{summary['status']}**", "",
             "| count | value |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in summary["counts"].items()]
    return "\n".join(lines)


@flow(name="piv3etl-ingest", log_prints=False)
def ingest_flow(input_root: str, store: str, config: dict[str, Any] | None = None, run_id: str | None = None,
                workers: int | None = None, dask_address: str | None = None,
                wait_for_lock_s: float = 0.0) -> dict[str, Any]:
    """Ingest every capture file under ``input_root`` into ``store``. Returns the run summary."""
    logger = get_run_logger()
    run_id = run_id or new_run_id()
    config = IngestConfig.from_dict(config).to_dict()
    with StoreSession(store, run_id, wait_s=wait_for_lock_s) as session:
        recovered = session.recovered
        if recovered:
            logger.warning("committed rows left pending by interrupted runs %s", recovered)
        plan = plan_task(input_root, store, config, run_id)
        logger.info("%d inputs, %d groups to ingest (%d units already done)", len(plan.inputs), len(plan.groups),
                    plan.skipped_done)
        futures = {ingest_group_task.submit(g.to_dict(), plan.input_root, plan.store_root, config, run_id): g
                   for g in plan.groups}
        counts, failed = [], []
        for future in as_completed(list(futures)):
            try:
                counts.append(future.result())
            except Exception as exc:  # a bad group must not stop the run: record it, carry on
                logger.error("group %s failed: %s: %s", futures[future].name, type(exc).__name__, exc)
                failed.extend(group_failure_rows(futures[future], exc, run_id))
        # After every group: a set's alignment reads the frames rows of all its videos.
        jobs = {align_set_task.submit(job, plan.input_root, plan.store_root, config, run_id): job
                for job in plan.align_jobs}
        aligned = []
        for future in as_completed(list(jobs)):
            try:
                aligned.append(future.result())
            except Exception as exc:  # the set stays unaligned (its frames are committed); the next run retries
                logger.error("alignment of set %s failed: %s: %s", jobs[future]["scene"], type(exc).__name__, exc)
        summary = commit_task(plan, counts, workers, dask_address, failed, aligned)
    create_markdown_artifact(markdown=_summary_markdown(summary), key="ingest-summary",
                             description=f"piv3etl ingest {run_id}")
    return summary


def task_runner(workers: int = 2, dask_address: str | None = None) -> DaskTaskRunner:
    """A Dask runner: join ``dask_address`` if given, else a LocalCluster of ``workers`` single-threaded processes."""
    if dask_address:
        return DaskTaskRunner(address=dask_address)
    # The LocalCluster is created later, when the flow starts; its nannies read this process's Dask config then.
    dask.config.update(dask.config.config, dask_worker_config(), priority="new")
    return DaskTaskRunner(cluster_kwargs={"n_workers": workers, "threads_per_worker": 1, "processes": True,
                                          "host": "127.0.0.1", "dashboard_address": None})


def run_on_dask(flow_fn, workers: int, dask_address: str | None, /, **params: Any) -> Any:
    """Call a flow with a Dask task runner (``task_runner``) against the configured Prefect API. Blocking.
    (Positional-only: a flow may take ``workers``/``dask_address`` parameters of its own.)"""
    with prefect_api():
        return flow_fn.with_options(task_runner=task_runner(workers, dask_address))(**params)


def run_ingest(input_root: str | Path, store: str | Path, *, config: IngestConfig | None = None,
               workers: int = 2, dask_address: str | None = None, run_id: str | None = None,
               wait_for_lock_s: float = 0.0) -> dict[str, Any]:
    """Run the ingest flow on a Dask cluster (local by default). Blocking; returns the summary."""
    return run_on_dask(
        ingest_flow, workers, dask_address, input_root=str(Path(input_root).resolve()),
        store=str(Path(store).resolve()), config=(config or IngestConfig()).to_dict(), run_id=run_id or new_run_id(),
        workers=None if dask_address else workers, dask_address=dask_address, wait_for_lock_s=wait_for_lock_s)


@flow(name="piv3etl-ingest-job")
def ingest_job(input_root: str, store: str, workers: int = 2, dask_address: str | None = None,
               config: dict[str, Any] | None = None, wait_for_lock_s: float = 600.0) -> dict[str, Any]:
    """Deployable entry point: runs ``ingest_flow`` as a subflow on its own Dask runner.

    Deployments load flows from their file in a fresh process, so the Dask runner cannot be attached from
    outside; this wrapper builds it from the parameters. A scheduled run waits for a store held by another run.
    """
    return run_ingest(input_root, store, config=IngestConfig.from_dict(config), workers=workers,
                      dask_address=dask_address, wait_for_lock_s=wait_for_lock_s)
