"""Scheduled deployments, served by a long-running process (``piv3etl serve``): no work pool needed.

A Prefect server must be reachable through ``PREFECT_API_URL`` (schedules live there). Served: the nightly
ingest and, two hours later, the statistics of the same store (it waits for the store lock if an ingest still
runs). ``nvs_eval_deployment`` schedules the evaluation of trained NVS runs (served with ``prefect.serve`` like
the others, or from ``infra/prefect.yaml``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from flows.ingest import ingest_job
from flows.stats import stats_job
from piv3etl.store.location import as_location

DEFAULT_CRON = "0 2 * * *"  # nightly at 02:00 (server time zone: UTC unless configured)
DEFAULT_STATS_CRON = "0 4 * * *"
DEFAULT_NVS_CRON = "0 6 * * 0"  # weekly, Sunday 06:00


def ingest_deployment(
    input_root: str | Path,
    store: str | Path,
    *,
    cron: str = DEFAULT_CRON,
    workers: int = 2,
    dask_address: str | None = None,
    config: dict[str, Any] | None = None,
    name: str = "nightly",
) -> Any:
    return ingest_job.to_deployment(
        name=name,
        cron=cron,
        tags=["piv3etl", "ingest"],
        description=f"Ingest {input_root} into {store}",
        parameters={
            "input_root": as_location(input_root).url,
            "store": as_location(store).url,
            "workers": workers,
            "dask_address": dask_address,
            "config": config or {},
        },
    )


def stats_deployment(
    store: str | Path,
    *,
    cron: str = DEFAULT_STATS_CRON,
    workers: int = 2,
    dask_address: str | None = None,
    config: dict[str, Any] | None = None,
    name: str = "nightly-stats",
) -> Any:
    return stats_job.to_deployment(
        name=name,
        cron=cron,
        tags=["piv3etl", "stats"],
        description=f"Statistics of {store}",
        parameters={
            "store": as_location(store).url,
            "workers": workers,
            "dask_address": dask_address,
            "config": config or {},
        },
    )


def nvs_eval_deployment(
    runs: list[str | Path],
    out_dir: str | Path,
    source: dict[str, Any] | None = None,
    *,
    cron: str = DEFAULT_NVS_CRON,
    name: str = "weekly-nvs-eval",
) -> Any:
    """Re-evaluate trained NVS runs on a schedule (e.g. on a store that grows): a variant × dataset table."""
    from flows.nvs import nvs_eval_flow

    return nvs_eval_flow.to_deployment(
        name=name,
        cron=cron,
        tags=["piv3etl", "nvs"],
        description=f"NVS evaluation into {out_dir}",
        parameters={
            "runs": [str(Path(r).resolve()) for r in runs],
            "out_dir": str(Path(out_dir).resolve()),
            "source": source,
        },
    )


def serve_ingest(
    input_root: str | Path,
    store: str | Path,
    *,
    stats_cron: str | None = DEFAULT_STATS_CRON,
    nvs_runs: list[str | Path] = (),
    nvs_out: str | Path | None = None,
    nvs_cron: str = DEFAULT_NVS_CRON,
    **kwargs: Any,
) -> None:
    """Register the deployments with their schedules and run scheduled and triggered runs until stopped.
    ``stats_cron=None`` serves the ingest alone; ``nvs_runs`` adds the evaluation of those NVS runs on the store."""
    from prefect import serve

    name = kwargs.get("name", "nightly")
    deployments = [ingest_deployment(input_root, store, **kwargs)]
    if stats_cron:
        deployments.append(
            stats_deployment(
                store,
                cron=stats_cron,
                workers=kwargs.get("workers", 2),
                dask_address=kwargs.get("dask_address"),
                name=f"{name}-stats",
            )
        )
    if nvs_runs:
        where = as_location(store)  # evaluation results stay on local disk: beside a local store, else here
        default_out = (where.path if where.is_local else Path.cwd()) / "nvs-eval"
        deployments.append(
            nvs_eval_deployment(
                nvs_runs, nvs_out or default_out, {"store": where.url}, cron=nvs_cron, name=f"{name}-nvs-eval"
            )
        )
    serve(*deployments, print_starting_message=False)
