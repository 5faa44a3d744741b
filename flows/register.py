"""The registration flow: plan pairs from the store → one task per scene × camera pair on Dask → stage + commit.

All work is in ``piv3etl.register``. Tasks only read the store and return rows; this flow, which holds the store
lock, stages each task's rows as it finishes (so a crash loses at most the tasks in flight) and commits them.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import asdict
from pathlib import Path
from typing import Any

from flows._env import configure_prefect_env

configure_prefect_env()  # before the first `import prefect`

# ruff: noqa: E402
from prefect import flow, get_run_logger, task
from prefect.cache_policies import NO_CACHE
from prefect.futures import as_completed

from flows.ingest import retry_on_io, run_on_dask
from piv3etl.config import RegisterConfig
from piv3etl.records import new_run_id
from piv3etl.register.run import RegisterJob, plan_register, register_job, register_summary, stage_result
from piv3etl.store.manifest import Manifests
from piv3etl.store.session import StoreSession
from piv3etl.store.zarr_store import ArrayStore


@task(name="register-plan", retries=2, retry_delay_seconds=2, cache_policy=NO_CACHE, retry_condition_fn=retry_on_io)
def plan_task(store: str, config: dict[str, Any]) -> tuple[list[RegisterJob], int]:
    return plan_register(store, RegisterConfig.from_dict(config))


@task(name="register-group", retries=2, retry_delay_seconds=5, cache_policy=NO_CACHE,
      retry_condition_fn=retry_on_io, task_run_name="register-{camera_from}-{camera_to}-{scene}")
def register_group_task(scene: str, camera_from: str, camera_to: str, jobs: list[dict[str, Any]], store: str,
                        config: dict[str, Any], run_id: str) -> list[tuple[dict[str, Any], dict[str, list[dict]]]]:
    cfg, arrays = RegisterConfig.from_dict(config), ArrayStore(store)
    return [(j, register_job(RegisterJob(**j), arrays, cfg, run_id)) for j in jobs]


@flow(name="piv3etl-register", log_prints=False)
def register_flow(store: str, config: dict[str, Any] | None = None, run_id: str | None = None,
                  wait_for_lock_s: float = 0.0) -> dict[str, Any]:
    """Register every pending camera pair of ``store`` into the ``registration`` table. Returns counts."""
    logger = get_run_logger()
    run_id = run_id or new_run_id()
    config = RegisterConfig.from_dict(config).to_dict()
    manifests = Manifests(Path(store) / "manifests")
    counts: dict[str, int] = defaultdict(int)
    with StoreSession(store, run_id, wait_s=wait_for_lock_s):
        jobs, done = plan_task(store, config)
        groups: dict[tuple[str, str, str], list[dict[str, Any]]] = defaultdict(list)
        for job in jobs:
            groups[(job.scene, job.camera_from, job.camera_to)].append(asdict(job))
        logger.info("%d pairs to register in %d groups (%d already done)", len(jobs), len(groups), done)
        futures = [register_group_task.submit(scene, src, dst, group, store, config, run_id)
                   for (scene, src, dst), group in sorted(groups.items())]
        for future in as_completed(futures):
            for job, rows in future.result():  # pairs record their own failures; a raise here is a bug
                stage_result(manifests, run_id, RegisterJob(**job), rows, counts)
        committed = manifests.commit_pending(run_id)
    return register_summary(run_id, jobs, done, counts, committed)


def run_register_flow(store: str | Path, *, config: RegisterConfig | None = None, workers: int = 2,
                      dask_address: str | None = None, run_id: str | None = None,
                      wait_for_lock_s: float = 0.0) -> dict[str, Any]:
    """Run the registration flow on a Dask cluster (local by default). Blocking; returns the counts."""
    return run_on_dask(register_flow, workers, dask_address, store=str(Path(store).resolve()),
                       config=(config or RegisterConfig()).to_dict(), run_id=run_id or new_run_id(),
                       wait_for_lock_s=wait_for_lock_s)
