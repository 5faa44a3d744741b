"""The lifecycle's executor on a cluster: each unit of a job is one Prefect task on a Dask worker.

``piv3etl.lifecycle.execute`` drives every job (ingest, statistics, registration) the same way; this module only
says where units run. Caching is ours (content-hash keys in the manifests), so Prefect's input hashing is off
(``NO_CACHE``): big inputs are never hashed twice. Tasks retry only on IO errors.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any

from flows._env import configure_prefect_env, local_worker_env

configure_prefect_env()  # before the first `import prefect`

# ruff: noqa: E402  (the imports below must follow configure_prefect_env)
from prefect import task
from prefect.cache_policies import NO_CACHE
from prefect.futures import as_completed
from prefect_dask import DaskTaskRunner

from flows._prefect_context import install as reuse_prefect_settings
from flows._server import prefect_api_starting
from piv3etl.lifecycle import Job, UnitResult, WorkUnit

# In the flow's process and in every worker (each imports this module to unpickle a unit task): Prefect's
# per-task settings dump and rebuild, once per run's settings (flows._prefect_context says why and what it saves).
reuse_prefect_settings()


def retry_on_io(task, task_run, state) -> bool:
    """Retry only what a retry can fix (file system / network hiccups), never a bug or a bad input."""
    try:
        state.result()
    except OSError:
        return True
    except Exception:
        return False
    return False


@task(name="unit", retries=2, retry_delay_seconds=5, cache_policy=NO_CACHE, retry_condition_fn=retry_on_io)
def unit_task(job: Job, phase: str, unit: WorkUnit) -> UnitResult:
    return job.run_unit(phase, unit)


@task(name="step", retries=2, retry_delay_seconds=2, cache_policy=NO_CACHE, retry_condition_fn=retry_on_io)
def step_task(fn: Callable[..., Any], *args: Any) -> Any:
    return fn(*args)


class PrefectDaskExecutor:
    """Steps (plan, finish) run as tasks in the flow's process; units are submitted to the flow's Dask runner
    and come back as they finish. A unit's task run is named after the unit (``ingest-canon-000001``)."""

    def step(self, name: str, fn: Callable[..., Any], *args: Any) -> Any:
        return step_task.with_options(name=name)(fn, *args)

    def map(self, job: Job, phase: str, units: list[WorkUnit]) -> Iterator[tuple[WorkUnit, UnitResult | BaseException]]:
        named = unit_task.with_options(name=f"{job.kind}-{phase}")
        futures = {named.with_options(task_run_name=unit.name).submit(job, phase, unit): unit for unit in units}
        for future in as_completed(list(futures)):
            try:
                yield futures[future], future.result()
            except Exception as exc:  # the job decides: rows for a bad unit, or re-raise
                yield futures[future], exc


def task_runner(workers: int = 2, dask_address: str | None = None) -> DaskTaskRunner:
    """A Dask runner that joins ``dask_address`` (a scheduler, or the cluster ``local_cluster`` started)."""
    return (
        DaskTaskRunner(address=dask_address)
        if dask_address
        else DaskTaskRunner(
            cluster_kwargs={
                "n_workers": workers,
                "threads_per_worker": 1,
                "processes": True,
                "host": "127.0.0.1",
                "dashboard_address": None,
            }
        )
    )


@contextlib.contextmanager
def local_cluster(
    workers: int, on_dashboard: Callable[[str], None] | None = None, preload: tuple[str, ...] = ()
) -> Iterator[str]:
    """A LocalCluster of ``workers`` single-threaded processes with its dashboard on (a free loopback port);
    ``on_dashboard`` receives the dashboard's address. Each worker imports the modules in ``preload`` as it starts,
    before it joins the cluster. Yields the scheduler address."""
    from distributed import LocalCluster

    with (
        local_worker_env(workers),  # read by the nannies at spawn
        LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address="127.0.0.1:0",
            preload=list(preload),
        ) as cluster,
    ):
        if on_dashboard and cluster.dashboard_link:
            on_dashboard(cluster.dashboard_link)
        try:
            yield cluster.scheduler_address
        finally:
            _retire_workers(cluster)


def modules_a_worker_needs(flow_fn) -> tuple[str, ...]:
    """What a worker imports to run the flow's units: this module (it unpickles ``unit_task``) and the flow's own
    module, which imports its job's. Imported as the worker starts, they cost the first unit nothing (~0.9 s of
    imports for the ingest here) and load while the rest of the run starts."""
    module = getattr(getattr(flow_fn, "fn", flow_fn), "__module__", None)
    importable = module and module != "__main__" and not module.startswith("__mp_")
    return (__name__, module) if importable and module != __name__ else (__name__,)


def _retire_workers(cluster) -> None:
    """Close the workers before the scheduler: a scheduler that goes first leaves live workers printing heartbeat
    tracebacks (CommClosedError) on the user's terminal at the end of a successful run."""
    from distributed import Client

    with contextlib.suppress(Exception), Client(cluster, set_as_default=False, timeout=10) as client:
        client.retire_workers(close_workers=True, remove=True)


def run_on_dask(flow_fn, workers: int, dask_address: str | None, /, on_dashboard=None, **params: Any) -> Any:
    """Call a flow with a Dask task runner against the configured Prefect API. Blocking. Without
    ``dask_address`` a local cluster of ``workers`` is started here, dashboard on (``on_dashboard(url)``), while a
    temporary Prefect server (when no API is configured) starts: the flow begins once both are up.
    (Positional-only: a flow may take ``workers``/``dask_address`` parameters of its own.)"""
    cluster = (
        contextlib.nullcontext(dask_address)
        if dask_address
        else local_cluster(workers, on_dashboard, preload=modules_a_worker_needs(flow_fn))
    )
    with prefect_api_starting() as api_ready, cluster as address:
        api_ready()
        return flow_fn.with_options(task_runner=task_runner(workers, address))(**params)
