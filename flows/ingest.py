"""The ingest flow: ``piv3etl.ingest.run.IngestJob`` with each scene×camera group and each video set's alignment
as a Prefect task on Dask (``flows.executor``). All real work is in ``piv3etl.ingest``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger
from prefect.artifacts import create_markdown_artifact

from flows.executor import PrefectDaskExecutor, run_on_dask
from piv3etl.config import IngestConfig
from piv3etl.ingest.run import GROUPS, IngestJob, ingest_unless_work_due
from piv3etl.lifecycle import Planned, execute
from piv3etl.records import new_run_id
from piv3etl.store.location import as_location
from piv3etl.store.session import StoreSession


def _summary_markdown(summary: dict[str, Any]) -> str:
    lines = [
        f"# piv3etl ingest {summary['run_id']}",
        "",
        f"status: **{summary['status']}**",
        "",
        "| count | value |",
        "|---|---|",
    ]
    lines += [f"| {k} | {v} |" for k, v in summary["counts"].items()]
    return "\n".join(lines)


@flow(name="piv3etl-ingest", log_prints=False)
def ingest_flow(
    input_root: str,
    store: str,
    config: dict[str, Any] | None = None,
    run_id: str | None = None,
    workers: int | None = None,
    dask_address: str | None = None,
    wait_for_lock_s: float = 0.0,
) -> dict[str, Any]:
    """Ingest every capture file under ``input_root`` into ``store``. Returns the run summary."""
    logger = get_run_logger()
    job = IngestJob(
        input_root,
        store,
        IngestConfig.from_dict(config),
        run_id or new_run_id(),
        workers=workers,
        dask_address=dask_address,
    )

    def planned(plan: Planned) -> None:
        state = plan.state
        logger.info(
            "%d inputs, %d groups to ingest (%d units already done)",
            len(state.inputs),
            len(dict(plan.phases)[GROUPS]),
            state.skipped_done,
        )

    with StoreSession(store, job.run_id, wait_s=wait_for_lock_s) as session:
        summary = execute(job, session, PrefectDaskExecutor(), on_plan=planned)
    create_markdown_artifact(
        markdown=_summary_markdown(summary), key="ingest-summary", description=f"piv3etl ingest {job.run_id}"
    )
    return summary


def ingest_on_dask(
    input_root: str | Path,
    store: str | Path,
    *,
    config: IngestConfig | None = None,
    workers: int = 2,
    dask_address: str | None = None,
    run_id: str | None = None,
    wait_for_lock_s: float = 0.0,
    on_dashboard=None,
    plan_first: bool = True,
) -> dict[str, Any]:
    """Run the ingest flow on a Dask cluster (local by default; ``on_dashboard(url)`` gets its dashboard).
    Blocking; returns the summary. A run with nothing to decode or align runs in this process instead
    (``plan_first=False``: the caller has just checked that work is due)."""
    config = config or IngestConfig()
    run_id = run_id or new_run_id()
    if plan_first:
        # Planned first: a rerun with nothing to do is planned, recorded and committed here, through the same
        # store session, without a Prefect server and a Dask cluster (their start-up is most of a 30 s rerun).
        done = ingest_unless_work_due(input_root, store, config, run_id=run_id, wait_for_lock_s=wait_for_lock_s)
        if done is not None:
            return done
    return run_on_dask(
        ingest_flow,
        workers,
        dask_address,
        on_dashboard=on_dashboard,
        input_root=as_location(input_root).url,
        store=as_location(store).url,
        config=config.to_dict(),
        run_id=run_id,
        workers=None if dask_address else workers,
        dask_address=dask_address,
        wait_for_lock_s=wait_for_lock_s,
    )


@flow(name="piv3etl-ingest-job")
def ingest_job(
    input_root: str,
    store: str,
    workers: int = 2,
    dask_address: str | None = None,
    config: dict[str, Any] | None = None,
    wait_for_lock_s: float = 600.0,
) -> dict[str, Any]:
    """Deployable entry point: runs ``ingest_flow`` as a subflow on its own Dask runner.

    Deployments load flows from their file in a fresh process, so the Dask runner cannot be attached from
    outside; this wrapper builds it from the parameters. A scheduled run waits for a store held by another run.
    """
    return ingest_on_dask(
        input_root,
        store,
        config=IngestConfig.from_dict(config),
        workers=workers,
        dask_address=dask_address,
        wait_for_lock_s=wait_for_lock_s,
    )
