"""The statistics flow: ``piv3etl.stats.run.StatsJob`` with one Prefect task per scene×camera on Dask
(``flows.executor``), then the summaries. All work is in ``piv3etl.stats``; partials are mergeable, so tasks
never talk to each other and a rerun only computes units whose key is new (``stats_units``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger
from prefect.artifacts import create_markdown_artifact

from flows.executor import PrefectDaskExecutor, run_on_dask
from piv3etl.config import StatsConfig
from piv3etl.lifecycle import Planned, execute
from piv3etl.records import new_run_id
from piv3etl.stats.run import StatsJob
from piv3etl.store.location import as_location
from piv3etl.store.session import StoreSession


def _markdown(summary: dict[str, Any]) -> str:
    lines = [
        f"# piv3etl statistics {summary['run_id']}",
        "",
        f"detector: {summary['model'] or 'skipped — ' + str(summary['objects_skipped'])}",
        "",
        "| count | value |",
        "|---|---|",
    ]
    lines += [f"| {k} | {v} |" for k, v in summary["counts"].items()]
    return "\n".join(lines)


@flow(name="piv3etl-stats", log_prints=False)
def stats_flow(
    store: str, config: dict[str, Any] | None = None, run_id: str | None = None, wait_for_lock_s: float = 0.0
) -> dict[str, Any]:
    """Compute the dataset statistics of ``store`` (reads the store only). Returns the run summary."""
    logger = get_run_logger()
    job = StatsJob(store, StatsConfig.from_dict(config), run_id or new_run_id())

    def planned(plan: Planned) -> None:
        logger.info(
            "%d statistics units in %d groups (%d already done)",
            len(plan.state.jobs),
            len(plan.phases[0][1]),
            plan.state.skipped_done,
        )

    with StoreSession(store, job.run_id, wait_s=wait_for_lock_s) as session:
        summary = execute(job, session, PrefectDaskExecutor(), on_plan=planned)
    create_markdown_artifact(
        markdown=_markdown(summary), key="stats-summary", description=f"piv3etl statistics {job.run_id}"
    )
    return summary


def stats_on_dask(
    store: str | Path,
    *,
    config: StatsConfig | None = None,
    workers: int = 2,
    dask_address: str | None = None,
    run_id: str | None = None,
    wait_for_lock_s: float = 0.0,
    on_dashboard=None,
) -> dict[str, Any]:
    """Run the statistics flow on a Dask cluster (local by default). Blocking; returns the summary."""
    return run_on_dask(
        stats_flow,
        workers,
        dask_address,
        on_dashboard=on_dashboard,
        store=as_location(store).url,
        config=(config or StatsConfig()).to_dict(),
        run_id=run_id or new_run_id(),
        wait_for_lock_s=wait_for_lock_s,
    )


@flow(name="piv3etl-stats-job")
def stats_job(
    store: str,
    workers: int = 2,
    dask_address: str | None = None,
    config: dict[str, Any] | None = None,
    wait_for_lock_s: float = 1800.0,
) -> dict[str, Any]:
    """Deployable entry point (see ``flows.ingest.ingest_job``): waits for a store an ingest is writing."""
    return stats_on_dask(
        store,
        config=StatsConfig.from_dict(config),
        workers=workers,
        dask_address=dask_address,
        wait_for_lock_s=wait_for_lock_s,
    )
