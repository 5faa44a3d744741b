"""The statistics flow: plan units from the store → one task per scene×camera on Dask → commit + summaries.

All work is in ``piv3etl.stats``; partials are mergeable, so tasks never talk to each other and a rerun only
computes units whose key is new (``stats_units``).
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

from flows._env import configure_prefect_env

configure_prefect_env()  # before the first `import prefect`

# ruff: noqa: E402
from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact
from prefect.cache_policies import NO_CACHE
from prefect.futures import as_completed

from flows.ingest import retry_on_io, run_on_dask
from piv3etl.config import StatsConfig
from piv3etl.records import new_run_id
from piv3etl.stats.run import ModelInfo, StatsJob, StatsPlan, finish_stats, plan_stats, run_stats_job
from piv3etl.store.session import StoreSession


@task(name="stats-plan", retries=2, retry_delay_seconds=2, cache_policy=NO_CACHE, retry_condition_fn=retry_on_io)
def plan_task(store: str, config: dict[str, Any], run_id: str) -> StatsPlan:
    return plan_stats(store, StatsConfig.from_dict(config), run_id=run_id)


@task(name="stats-group", retries=2, retry_delay_seconds=5, cache_policy=NO_CACHE, retry_condition_fn=retry_on_io,
      task_run_name="stats-{camera}-{scene}")
def stats_group_task(scene: str, camera: str, jobs: list[dict[str, Any]], store: str, config: dict[str, Any],
                     run_id: str, model: ModelInfo | None) -> list[dict[str, Any]]:
    cfg = StatsConfig.from_dict(config)
    return [run_stats_job(StatsJob.from_dict(j), store, cfg, run_id, model) for j in jobs]


@task(name="stats-commit", retries=2, retry_delay_seconds=2, cache_policy=NO_CACHE, retry_condition_fn=retry_on_io)
def commit_task(plan: StatsPlan, results: list[dict[str, Any]]) -> dict[str, Any]:
    return finish_stats(plan, results)


def _markdown(summary: dict[str, Any]) -> str:
    lines = [f"# piv3etl statistics {summary['run_id']}", "",
             f"detector: {summary['model'] or 'skipped — ' + str(summary['objects_skipped'])}", "",
             "| count | value |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in summary["counts"].items()]
    return "\n".join(lines)


@flow(name="piv3etl-stats", log_prints=False)
def stats_flow(store: str, config: dict[str, Any] | None = None, run_id: str | None = None,
               wait_for_lock_s: float = 0.0) -> dict[str, Any]:
    """Compute the dataset statistics of ``store`` (reads the store only). Returns the run summary."""
    logger = get_run_logger()
    run_id = run_id or new_run_id()
    config = StatsConfig.from_dict(config).to_dict()
    with StoreSession(store, run_id, wait_s=wait_for_lock_s):
        plan = plan_task(store, config, run_id)
        if plan.model_message:
            logger.warning("objects skipped: %s", plan.model_message)
        groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
        for job in plan.jobs:
            groups[(job.scene, job.camera)].append(job.to_dict())
        logger.info("%d statistics units in %d groups (%d already done)", len(plan.jobs), len(groups),
                    plan.skipped_done)
        futures = [stats_group_task.submit(scene, camera, jobs, plan.store_root, config, run_id, plan.model)
                   for (scene, camera), jobs in sorted(groups.items())]
        results: list[dict[str, Any]] = []
        for future in as_completed(futures):
            results.extend(future.result())  # units record their own failures; a raise here is a bug
        summary = commit_task(plan, results)
    create_markdown_artifact(markdown=_markdown(summary), key="stats-summary",
                             description=f"piv3etl statistics {run_id}")
    return summary


def run_stats(store: str | Path, *, config: StatsConfig | None = None, workers: int = 2,
              dask_address: str | None = None, run_id: str | None = None,
              wait_for_lock_s: float = 0.0) -> dict[str, Any]:
    """Run the statistics flow on a Dask cluster (local by default). Blocking; returns the summary."""
    return run_on_dask(stats_flow, workers, dask_address, store=str(Path(store).resolve()),
                       config=(config or StatsConfig()).to_dict(), run_id=run_id or new_run_id(),
                       wait_for_lock_s=wait_for_lock_s)


@flow(name="piv3etl-stats-job")
def stats_job(store: str, workers: int = 2, dask_address: str | None = None,
              config: dict[str, Any] | None = None, wait_for_lock_s: float = 1800.0) -> dict[str, Any]:
    """Deployable entry point (see ``flows.ingest.ingest_job``): waits for a store an ingest is writing."""
    return run_stats(store, config=StatsConfig.from_dict(config), workers=workers, dask_address=dask_address,
                     wait_for_lock_s=wait_for_lock_s)
